//! A tower layer in front of every gRPC service: the API key on every method but the open ones
//! ([`super::auth::OPEN_GRPC_PATHS`]), and the error table's answer instead of tonic's for a request message that
//! does not decode or is over the message limit.
//!
//! tonic's prost codec reports an undecodable message as INTERNAL, the code for a server fault, and one over
//! `--grpc-max-message-bytes` as OUT_OF_RANGE, without the `geoattn-error-kind` every other refusal carries:
//! both faults are the caller's, and answer as the same failures do over HTTP (malformed input, body too
//! large). Unary methods decode before our code runs, so the answer is rewritten here (tonic puts the
//! [`Status`] in the response's extensions); streaming methods see the error as a stream item and map it with
//! [`caller_fault`].

use std::future::Future;
use std::pin::Pin;
use std::task::{Context, Poll};

use tonic::Status;
use tonic::body::Body;

use super::auth::{ApiKey, grpc_path_is_open};
use super::status::to_status;
use crate::error::Error;
use crate::metrics::Metrics;

/// What tonic-prost's decode errors start with (`prost::DecodeError`'s message, prefixed by tonic).
const DECODE_ERROR_PREFIX: &str = "failed to decode Protobuf message";
/// What tonic's refusal of a message over the limit starts with, and where its limit follows.
const TOO_LARGE_PREFIX: &str = "Error, decoded message length too large";
const LIMIT_MARK: &str = "the limit is: ";

/// The caller's fault behind one of tonic's decode statuses, if it is one.
fn decode_fault(status: &Status) -> Option<Error> {
    let message = status.message();
    match status.code() {
        tonic::Code::Internal if message.starts_with(DECODE_ERROR_PREFIX) => {
            Some(Error::Malformed { format: "protobuf", message: message.to_string() })
        }
        tonic::Code::OutOfRange if message.starts_with(TOO_LARGE_PREFIX) => {
            let limit = &message[message.find(LIMIT_MARK)? + LIMIT_MARK.len()..];
            let max = limit.split(' ').next()?.parse().ok()?;
            Some(Error::BodyTooLarge { max })
        }
        _ => None,
    }
}

/// `status`, as the error table answers the caller's fault when it is one of tonic's decode statuses (counted in
/// `metrics`).
pub fn caller_fault(status: Status, metrics: &Metrics) -> Status {
    match decode_fault(&status) {
        Some(e) => {
            metrics.count_error(e.kind());
            to_status(&e)
        }
        None => status,
    }
}

#[derive(Clone)]
pub struct GrpcGateLayer {
    key: ApiKey,
    metrics: Metrics,
}

impl GrpcGateLayer {
    /// Refusals are counted in `metrics` as `errors_total{kind="unauthorized"}`.
    pub fn new(key: ApiKey, metrics: Metrics) -> Self {
        Self { key, metrics }
    }
}

impl<S> tower::Layer<S> for GrpcGateLayer {
    type Service = GrpcGate<S>;

    fn layer(&self, inner: S) -> GrpcGate<S> {
        GrpcGate { inner, key: self.key.clone(), metrics: self.metrics.clone() }
    }
}

#[derive(Clone)]
pub struct GrpcGate<S> {
    inner: S,
    key: ApiKey,
    metrics: Metrics,
}

impl<S> tower::Service<axum::http::Request<Body>> for GrpcGate<S>
where
    S: tower::Service<axum::http::Request<Body>, Response = axum::http::Response<Body>>,
    S::Future: Send + 'static,
    S::Error: Send + 'static,
{
    type Response = axum::http::Response<Body>;
    type Error = S::Error;
    type Future = Pin<Box<dyn Future<Output = Result<Self::Response, Self::Error>> + Send>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, request: axum::http::Request<Body>) -> Self::Future {
        if !grpc_path_is_open(request.uri().path()) && !self.key.permits(request.headers()) {
            self.metrics.count_error(Error::Unauthorized.kind());
            let status = Status::unauthenticated("this method needs `authorization: Bearer <api key>` metadata");
            return Box::pin(std::future::ready(Ok(status.into_http())));
        }
        let answer = self.inner.call(request);
        let metrics = self.metrics.clone();
        Box::pin(async move { answer.await.map(|response| rewrite_decode_fault(response, &metrics)) })
    }
}

fn rewrite_decode_fault(response: axum::http::Response<Body>, metrics: &Metrics) -> axum::http::Response<Body> {
    match response.extensions().get::<Status>() {
        Some(status) if decode_fault(status).is_some() => caller_fault(status.clone(), metrics).into_http(),
        _ => response,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn decode_errors_are_the_callers_fault() {
        let metrics = Metrics::new();
        let decode = caller_fault(Status::internal(format!("{DECODE_ERROR_PREFIX}: invalid wire type")), &metrics);
        assert_eq!(decode.code(), tonic::Code::InvalidArgument);
        assert_eq!(decode.metadata().get("geoattn-error-kind").unwrap(), "malformed_input");
        let server = caller_fault(Status::internal("the batcher dropped a patch"), &metrics);
        assert_eq!(server.code(), tonic::Code::Internal);
        let rewritten =
            rewrite_decode_fault(Status::internal(format!("{DECODE_ERROR_PREFIX}: x")).into_http(), &metrics);
        assert_eq!(rewritten.headers().get("grpc-status").unwrap(), "3");
    }

    #[test]
    fn a_message_over_the_limit_answers_as_a_body_too_large() {
        let metrics = Metrics::new();
        // tonic's own wording (tonic/src/codec/decode.rs).
        let tonic = Status::out_of_range(format!("{TOO_LARGE_PREFIX}: found 300 bytes, the limit is: 200 bytes"));
        let status = caller_fault(tonic, &metrics);
        assert_eq!(status.code(), tonic::Code::ResourceExhausted);
        assert_eq!(status.metadata().get("geoattn-error-kind").unwrap(), "body_too_large");
        assert!(status.message().contains("200 bytes"), "{}", status.message());
        assert!(metrics.render().contains("kind=\"body_too_large\"} 1"), "counted");
        let other = caller_fault(Status::out_of_range("a frame id out of range"), &metrics);
        assert_eq!(other.code(), tonic::Code::OutOfRange);
    }
}
