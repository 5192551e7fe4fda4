//! The one table from an [`ErrorKind`] to the status each protocol answers with: the gRPC code (own API and
//! KServe v2), the `/v1` HTTP status and the KServe v2 HTTP status. One row per kind, so that the protocols
//! cannot disagree about what a failure is.

use axum::http::StatusCode;
use tonic::Code;

use crate::error::{Error, ErrorKind};

/// The statuses of one error kind.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Statuses {
    pub grpc: Code,
    /// `/v1`: the finer HTTP statuses (422 for a cloud that parsed but cannot be used, 415, 413).
    pub http: StatusCode,
    /// KServe v2 over HTTP follows the gRPC code, as Triton does, but keeps 413 and 408 for the body.
    pub kserve_http: StatusCode,
}

/// The status of a request whose client left before the answer (nginx's 499): logged, never sent.
const CLIENT_CLOSED_REQUEST: StatusCode = match StatusCode::from_u16(499) {
    Ok(s) => s,
    Err(_) => unreachable!(),
};

/// What the client did wrong → INVALID_ARGUMENT, unknown model → NOT_FOUND, full queue or oversized
/// message → RESOURCE_EXHAUSTED.
#[rustfmt::skip]
pub fn statuses(kind: ErrorKind) -> Statuses {
    use ErrorKind as K;
    use StatusCode as H;
    let (grpc, http, kserve_http) = match kind {
        //                          gRPC                     /v1 HTTP                     KServe v2 HTTP
        K::MalformedInput =>       (Code::InvalidArgument,   H::BAD_REQUEST,              H::BAD_REQUEST),
        K::WrongShape =>           (Code::InvalidArgument,   H::BAD_REQUEST,              H::BAD_REQUEST),
        K::InvalidParameter =>     (Code::InvalidArgument,   H::BAD_REQUEST,              H::BAD_REQUEST),
        K::UnknownOutput =>        (Code::InvalidArgument,   H::BAD_REQUEST,              H::BAD_REQUEST),
        K::EmptyCloud =>           (Code::InvalidArgument,   H::UNPROCESSABLE_ENTITY,     H::BAD_REQUEST),
        K::NonFinite =>            (Code::InvalidArgument,   H::UNPROCESSABLE_ENTITY,     H::BAD_REQUEST),
        K::OutputUnavailable =>    (Code::InvalidArgument,   H::UNPROCESSABLE_ENTITY,     H::BAD_REQUEST),
        K::TooManyPoints =>        (Code::InvalidArgument,   H::PAYLOAD_TOO_LARGE,        H::BAD_REQUEST),
        K::UnsupportedMediaType => (Code::InvalidArgument,   H::UNSUPPORTED_MEDIA_TYPE,   H::BAD_REQUEST),
        K::UnknownModel =>         (Code::NotFound,          H::BAD_REQUEST,              H::NOT_FOUND),
        K::BodyTooLarge =>         (Code::ResourceExhausted, H::PAYLOAD_TOO_LARGE,        H::PAYLOAD_TOO_LARGE),
        K::StreamPointsExceeded => (Code::ResourceExhausted, H::PAYLOAD_TOO_LARGE,        H::PAYLOAD_TOO_LARGE),
        K::Overloaded =>           (Code::ResourceExhausted, H::TOO_MANY_REQUESTS,        H::TOO_MANY_REQUESTS),
        K::BodyTimeout =>          (Code::DeadlineExceeded,  H::REQUEST_TIMEOUT,          H::REQUEST_TIMEOUT),
        K::ReaderStalled =>        (Code::DeadlineExceeded,  H::REQUEST_TIMEOUT,          H::REQUEST_TIMEOUT),
        K::Timeout =>              (Code::DeadlineExceeded,  H::GATEWAY_TIMEOUT,          H::GATEWAY_TIMEOUT),
        K::Cancelled =>            (Code::Cancelled,         CLIENT_CLOSED_REQUEST,       CLIENT_CLOSED_REQUEST),
        K::Unauthorized =>         (Code::Unauthenticated,   H::UNAUTHORIZED,             H::UNAUTHORIZED),
        K::NotReady =>             (Code::Unavailable,       H::SERVICE_UNAVAILABLE,      H::SERVICE_UNAVAILABLE),
        K::Inference =>            (Code::Internal,          H::INTERNAL_SERVER_ERROR,    H::INTERNAL_SERVER_ERROR),
        K::Internal =>             (Code::Internal,          H::INTERNAL_SERVER_ERROR,    H::INTERNAL_SERVER_ERROR),
    };
    Statuses { grpc, http, kserve_http }
}

/// gRPC code of a pipeline error.
pub fn grpc_code(e: &Error) -> Code {
    statuses(e.kind()).grpc
}

/// HTTP status of an error on the `/v1` API.
pub fn http_status(e: &Error) -> StatusCode {
    statuses(e.kind()).http
}

/// HTTP status of an error on the KServe v2 HTTP API.
pub fn kserve_http_status(e: &Error) -> StatusCode {
    statuses(e.kind()).kserve_http
}

/// The gRPC status of an error, with its kind in the `geoattn-error-kind` metadata.
pub fn to_status(e: &Error) -> tonic::Status {
    let mut status = tonic::Status::new(grpc_code(e), e.to_string());
    if let Ok(v) = e.kind().as_str().parse() {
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
        assert_eq!(kserve_http_status(&unknown), StatusCode::NOT_FOUND);
        assert_eq!(http_status(&unknown), StatusCode::BAD_REQUEST);
        assert_eq!(kserve_http_status(&Error::EmptyCloud), StatusCode::BAD_REQUEST);
        assert_eq!(http_status(&Error::EmptyCloud), StatusCode::UNPROCESSABLE_ENTITY);
        assert_eq!(kserve_http_status(&Error::Overloaded { queue: "ga".into() }), StatusCode::TOO_MANY_REQUESTS);
        assert_eq!(to_status(&Error::EmptyCloud).metadata().get("geoattn-error-kind").unwrap(), "empty_cloud");
    }

    #[test]
    fn every_protocol_agrees_on_whose_fault_an_error_is() {
        let client_codes = [Code::InvalidArgument, Code::NotFound, Code::ResourceExhausted, Code::Unauthenticated];
        for kind in ErrorKind::ALL {
            let s = statuses(kind);
            assert_eq!(s.http.is_client_error(), s.kserve_http.is_client_error(), "{kind:?}: {s:?}");
            assert!(s.http.is_client_error() || s.http.is_server_error(), "{kind:?}: {s:?}");
            if client_codes.contains(&s.grpc) {
                assert!(s.http.is_client_error(), "{kind:?}: {s:?}");
            }
            if matches!(s.grpc, Code::Internal | Code::Unavailable) {
                assert!(s.http.is_server_error(), "{kind:?}: {s:?}");
            }
            // Only the server's own failures are logged as warnings, whatever the protocol.
            assert_eq!(kind.is_server_fault(), s.http == StatusCode::INTERNAL_SERVER_ERROR, "{kind:?}");
        }
    }
}
