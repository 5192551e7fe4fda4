//! The one error type of the pipeline, and its [`ErrorKind`], from which every protocol's status follows.

use std::time::Duration;

pub type Result<T, E = Error> = std::result::Result<T, E>;

/// Longest client-supplied name (model, output, content type, token) an error message repeats.
pub const MAX_ECHOED_CHARS: usize = 64;

/// Longest message of a malformed input or invalid parameter: a backstop for messages that quote what the
/// client sent (a token, a JSON value, a shape) without clipping it.
pub const MAX_MESSAGE_CHARS: usize = 512;

/// `s` cut to [`MAX_ECHOED_CHARS`] characters (marked with `…`), so that an error never echoes an unbounded
/// client string back, into logs or into metrics.
pub fn clip(s: &str) -> std::borrow::Cow<'_, str> {
    clip_to(s, MAX_ECHOED_CHARS)
}

fn clip_message(s: &str) -> std::borrow::Cow<'_, str> {
    clip_to(s, MAX_MESSAGE_CHARS)
}

fn clip_to(s: &str, chars: usize) -> std::borrow::Cow<'_, str> {
    match s.char_indices().nth(chars) {
        None => s.into(),
        Some((end, _)) => format!("{}…", &s[..end]).into(),
    }
}

#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The body could not be read as the declared format (bad JSON, PLY, npy, xyz, raw floats).
    #[error("malformed {format}: {}", clip_message(.message))]
    Malformed { format: &'static str, message: String },
    #[error("point {index} has {found} coordinates, expected 3")]
    WrongShape { index: usize, found: usize },
    #[error("the point cloud is empty")]
    EmptyCloud,
    #[error("point {index} has a non-finite coordinate ({value})")]
    NonFinite { index: usize, value: f32 },
    #[error("the cloud has {count} points, more than the limit of {max}")]
    TooManyPoints { count: usize, max: usize },
    #[error("the scans of this stream would hold {count} points, more than the stream limit of {max}")]
    StreamPointsExceeded { count: usize, max: usize },
    #[error("the request body is larger than the limit of {max} bytes")]
    BodyTooLarge { max: usize },
    #[error(
        "unsupported content type `{}`; use application/json, application/x-ply, application/octet-stream (little-endian f32 x,y,z triples), application/x-npy, text/plain (xyz), model/e57, application/vnd.las, application/vnd.laszip or application/x-pcd",
        clip(.0)
    )]
    UnsupportedMediaType(String),
    #[error("invalid parameter `{name}`: {}", clip_message(.message))]
    InvalidParameter { name: &'static str, message: String },
    #[error(
        "invalid parameter `orient`: `sensor` needs the sensor positions a scanner file carries (an E57's scan poses, a PCD's VIEWPOINT); this cloud came with none"
    )]
    NoSensors,
    #[error("unknown model `{}`; available: {available}", clip(.name))]
    UnknownModel { name: String, available: String },
    #[error("unknown output `{}`; expected `normals` or `sharp`", clip(.0))]
    UnknownOutput(String),
    #[error("model `{model}` cannot produce `{output}`: {reason}")]
    OutputUnavailable { model: String, output: &'static str, reason: String },
    #[error("the server is overloaded: the {queue} queue is full; retry later")]
    Overloaded { queue: String },
    #[error("the request did not finish within {0:?}")]
    Timeout(Duration),
    #[error("the request body did not arrive within {0:?}")]
    BodyTimeout(Duration),
    /// A streaming call's client took none of its answers for this long (it stopped reading).
    #[error("the client took no answer within {0:?}; the stream is ended")]
    ReaderStalled(Duration),
    /// The request went away (its client left, or its timeout fired) and a stage stopped its work: nobody
    /// is left to read this, but a stage has to return something.
    #[error("the request was cancelled")]
    Cancelled,
    #[error("this route needs `Authorization: Bearer <api key>`; the key sent is missing or wrong")]
    Unauthorized,
    #[error("models are still loading")]
    NotReady,
    #[error("inference failed: {0}")]
    Inference(String),
    #[error("internal error: {0}")]
    Internal(String),
}

/// What went wrong, without the details: each protocol's status code follows from it
/// ([`crate::api::status`]), and its name is what error bodies and the `errors_total` metric carry.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ErrorKind {
    MalformedInput,
    WrongShape,
    EmptyCloud,
    NonFinite,
    TooManyPoints,
    BodyTooLarge,
    StreamPointsExceeded,
    UnsupportedMediaType,
    InvalidParameter,
    UnknownModel,
    UnknownOutput,
    OutputUnavailable,
    Overloaded,
    Timeout,
    BodyTimeout,
    ReaderStalled,
    Cancelled,
    Unauthorized,
    NotReady,
    Inference,
    Internal,
}

impl ErrorKind {
    pub const ALL: [ErrorKind; 21] = [
        ErrorKind::MalformedInput,
        ErrorKind::WrongShape,
        ErrorKind::EmptyCloud,
        ErrorKind::NonFinite,
        ErrorKind::TooManyPoints,
        ErrorKind::BodyTooLarge,
        ErrorKind::StreamPointsExceeded,
        ErrorKind::UnsupportedMediaType,
        ErrorKind::InvalidParameter,
        ErrorKind::UnknownModel,
        ErrorKind::UnknownOutput,
        ErrorKind::OutputUnavailable,
        ErrorKind::Overloaded,
        ErrorKind::Timeout,
        ErrorKind::BodyTimeout,
        ErrorKind::ReaderStalled,
        ErrorKind::Cancelled,
        ErrorKind::Unauthorized,
        ErrorKind::NotReady,
        ErrorKind::Inference,
        ErrorKind::Internal,
    ];

    /// Stable machine-readable name, used in error bodies and the `errors_total` metric.
    pub fn as_str(self) -> &'static str {
        match self {
            ErrorKind::MalformedInput => "malformed_input",
            ErrorKind::WrongShape => "wrong_shape",
            ErrorKind::EmptyCloud => "empty_cloud",
            ErrorKind::NonFinite => "non_finite",
            ErrorKind::TooManyPoints => "too_many_points",
            ErrorKind::BodyTooLarge => "body_too_large",
            ErrorKind::StreamPointsExceeded => "stream_points_exceeded",
            ErrorKind::UnsupportedMediaType => "unsupported_media_type",
            ErrorKind::InvalidParameter => "invalid_parameter",
            ErrorKind::UnknownModel => "unknown_model",
            ErrorKind::UnknownOutput => "unknown_output",
            ErrorKind::OutputUnavailable => "output_unavailable",
            ErrorKind::Overloaded => "overloaded",
            ErrorKind::Timeout => "timeout",
            ErrorKind::BodyTimeout => "body_timeout",
            ErrorKind::ReaderStalled => "reader_stalled",
            ErrorKind::Cancelled => "cancelled",
            ErrorKind::Unauthorized => "unauthorized",
            ErrorKind::NotReady => "not_ready",
            ErrorKind::Inference => "inference",
            ErrorKind::Internal => "internal",
        }
    }

    /// A failure of the server rather than a refusal of what the client sent: logged as a warning.
    pub fn is_server_fault(self) -> bool {
        matches!(self, ErrorKind::Inference | ErrorKind::Internal)
    }
}

impl From<crate::cancel::Cancelled> for Error {
    fn from(_: crate::cancel::Cancelled) -> Self {
        Error::Cancelled
    }
}

impl Error {
    pub fn kind(&self) -> ErrorKind {
        match self {
            Error::Malformed { .. } => ErrorKind::MalformedInput,
            Error::WrongShape { .. } => ErrorKind::WrongShape,
            Error::EmptyCloud => ErrorKind::EmptyCloud,
            Error::NonFinite { .. } => ErrorKind::NonFinite,
            Error::TooManyPoints { .. } => ErrorKind::TooManyPoints,
            Error::BodyTooLarge { .. } => ErrorKind::BodyTooLarge,
            Error::StreamPointsExceeded { .. } => ErrorKind::StreamPointsExceeded,
            Error::UnsupportedMediaType(_) => ErrorKind::UnsupportedMediaType,
            Error::InvalidParameter { .. } | Error::NoSensors => ErrorKind::InvalidParameter,
            Error::UnknownModel { .. } => ErrorKind::UnknownModel,
            Error::UnknownOutput(_) => ErrorKind::UnknownOutput,
            Error::OutputUnavailable { .. } => ErrorKind::OutputUnavailable,
            Error::Overloaded { .. } => ErrorKind::Overloaded,
            Error::Timeout(_) => ErrorKind::Timeout,
            Error::BodyTimeout(_) => ErrorKind::BodyTimeout,
            Error::ReaderStalled(_) => ErrorKind::ReaderStalled,
            Error::Cancelled => ErrorKind::Cancelled,
            Error::Unauthorized => ErrorKind::Unauthorized,
            Error::NotReady => ErrorKind::NotReady,
            Error::Inference(_) => ErrorKind::Inference,
            Error::Internal(_) => ErrorKind::Internal,
        }
    }

    pub(crate) fn malformed(format: &'static str, message: impl Into<String>) -> Self {
        Error::Malformed { format, message: message.into() }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn client_strings_are_clipped_in_messages() {
        let long = "m".repeat(1 << 20);
        let errors = [
            Error::UnknownModel { name: long.clone(), available: "pca".into() },
            Error::UnknownOutput(long.clone()),
            Error::UnsupportedMediaType(long.clone()),
        ];
        for e in errors {
            let message = e.to_string();
            assert!(
                message.len() < 400 && message.contains(&format!("{}…", "m".repeat(MAX_ECHOED_CHARS))),
                "{message}"
            );
        }
        // Messages that quote a client's input whole are cut too.
        let quoting = [
            Error::InvalidParameter { name: "orient", message: long.clone() },
            Error::Malformed { format: "xyz text", message: long.clone() },
        ];
        for e in quoting {
            let message = e.to_string();
            assert!(message.len() < 1000 && message.ends_with("m…"), "{} bytes", message.len());
        }
        assert_eq!(clip("ga"), "ga");
        assert_eq!(clip(&"é".repeat(65)), format!("{}…", "é".repeat(64)));
    }
}
