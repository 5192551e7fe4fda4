//! The one mapping from the pipeline's [`Error`] to the status codes of the gRPC APIs (own and KServe v2)
//! and of the KServe v2 HTTP API. (The `/v1` HTTP API keeps its own finer table in `http::status_of`.)

use axum::http::StatusCode;
use tonic::Code;

use crate::error::Error;

/// gRPC code of a pipeline error: what the client did wrong → INVALID_ARGUMENT, unknown model → NOT_FOUND,
/// full queue or oversized message → RESOURCE_EXHAUSTED.
pub fn grpc_code(e: &Error) -> Code {
    match e {
        Error::Malformed { .. }
        | Error::WrongShape { .. }
        | Error::EmptyCloud
        | Error::NonFinite { .. }
        | Error::TooManyPoints { .. }
        | Error::UnsupportedMediaType(_)
        | Error::InvalidParameter { .. }
        | Error::UnknownOutput(_)
        | Error::OutputUnavailable { .. } => Code::InvalidArgument,
        Error::UnknownModel { .. } => Code::NotFound,
        Error::BodyTooLarge { .. } | Error::StreamPointsExceeded { .. } | Error::Overloaded { .. } => {
            Code::ResourceExhausted
        }
        Error::Timeout(_) | Error::BodyTimeout(_) => Code::DeadlineExceeded,
        Error::Unauthorized => Code::Unauthenticated,
        Error::NotReady => Code::Unavailable,
        Error::Inference(_) | Error::Internal(_) => Code::Internal,
    }
}

/// HTTP status of the KServe v2 HTTP API, following the gRPC code (as Triton does).
pub fn http_status(e: &Error) -> StatusCode {
    match grpc_code(e) {
        Code::InvalidArgument => StatusCode::BAD_REQUEST,
        Code::NotFound => StatusCode::NOT_FOUND,
        Code::ResourceExhausted => match e {
            Error::BodyTooLarge { .. } | Error::StreamPointsExceeded { .. } => StatusCode::PAYLOAD_TOO_LARGE,
            _ => StatusCode::TOO_MANY_REQUESTS,
        },
        Code::DeadlineExceeded => match e {
            Error::BodyTimeout(_) => StatusCode::REQUEST_TIMEOUT,
            _ => StatusCode::GATEWAY_TIMEOUT,
        },
        Code::Unauthenticated => StatusCode::UNAUTHORIZED,
        Code::Unavailable => StatusCode::SERVICE_UNAVAILABLE,
        _ => StatusCode::INTERNAL_SERVER_ERROR,
    }
}

/// The gRPC status of an error, with its kind in the `geoattn-error-kind` metadata.
pub fn to_status(e: &Error) -> tonic::Status {
    let mut status = tonic::Status::new(grpc_code(e), e.to_string());
    if let Ok(v) = e.kind().parse() {
        status.metadata_mut().insert("geoattn-error-kind", v);
    }
    status
}

/// Upper-case name of a gRPC code, as in the gRPC spec (`INVALID_ARGUMENT`).
pub fn code_name(code: Code) -> &'static str {
    match code {
        Code::Ok => "OK",
        Code::Cancelled => "CANCELLED",
        Code::Unknown => "UNKNOWN",
        Code::InvalidArgument => "INVALID_ARGUMENT",
        Code::DeadlineExceeded => "DEADLINE_EXCEEDED",
        Code::NotFound => "NOT_FOUND",
        Code::AlreadyExists => "ALREADY_EXISTS",
        Code::PermissionDenied => "PERMISSION_DENIED",
        Code::ResourceExhausted => "RESOURCE_EXHAUSTED",
        Code::FailedPrecondition => "FAILED_PRECONDITION",
        Code::Aborted => "ABORTED",
        Code::OutOfRange => "OUT_OF_RANGE",
        Code::Unimplemented => "UNIMPLEMENTED",
        Code::Internal => "INTERNAL",
        Code::Unavailable => "UNAVAILABLE",
        Code::DataLoss => "DATA_LOSS",
        Code::Unauthenticated => "UNAUTHENTICATED",
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn classes_of_errors() {
        assert_eq!(grpc_code(&Error::NonFinite { index: 0, value: f32::NAN }), Code::InvalidArgument);
        assert_eq!(grpc_code(&Error::Overloaded { queue: "ga".into() }), Code::ResourceExhausted);
        let unknown = Error::UnknownModel { name: "x".into(), available: "pca".into() };
        assert_eq!(grpc_code(&unknown), Code::NotFound);
        assert_eq!(http_status(&unknown), StatusCode::NOT_FOUND);
        assert_eq!(http_status(&Error::EmptyCloud), StatusCode::BAD_REQUEST);
        assert_eq!(http_status(&Error::Overloaded { queue: "ga".into() }), StatusCode::TOO_MANY_REQUESTS);
        assert_eq!(to_status(&Error::EmptyCloud).metadata().get("geoattn-error-kind").unwrap(), "empty_cloud");
    }
}
