//! The one error type of the pipeline. Protocol adapters map `kind()` to their status codes.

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
        "unsupported content type `{}`; use application/json, application/x-ply, application/octet-stream (little-endian f32 x,y,z triples), application/x-npy or text/plain (xyz)",
        clip(.0)
    )]
    UnsupportedMediaType(String),
    #[error("invalid parameter `{name}`: {}", clip_message(.message))]
    InvalidParameter { name: &'static str, message: String },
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
    #[error("this route needs `Authorization: Bearer <api key>`; the key sent is missing or wrong")]
    Unauthorized,
    #[error("models are still loading")]
    NotReady,
    #[error("inference failed: {0}")]
    Inference(String),
    #[error("internal error: {0}")]
    Internal(String),
}

impl Error {
    /// Stable machine-readable name, used in error bodies and the `errors_total` metric.
    pub fn kind(&self) -> &'static str {
        match self {
            Error::Malformed { .. } => "malformed_input",
            Error::WrongShape { .. } => "wrong_shape",
            Error::EmptyCloud => "empty_cloud",
            Error::NonFinite { .. } => "non_finite",
            Error::TooManyPoints { .. } => "too_many_points",
            Error::BodyTooLarge { .. } => "body_too_large",
            Error::StreamPointsExceeded { .. } => "stream_points_exceeded",
            Error::UnsupportedMediaType(_) => "unsupported_media_type",
            Error::InvalidParameter { .. } => "invalid_parameter",
            Error::UnknownModel { .. } => "unknown_model",
            Error::UnknownOutput(_) => "unknown_output",
            Error::OutputUnavailable { .. } => "output_unavailable",
            Error::Overloaded { .. } => "overloaded",
            Error::Timeout(_) => "timeout",
            Error::BodyTimeout(_) => "body_timeout",
            Error::Unauthorized => "unauthorized",
            Error::NotReady => "not_ready",
            Error::Inference(_) => "inference",
            Error::Internal(_) => "internal",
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
