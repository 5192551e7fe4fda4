//! A tower layer in front of every gRPC service: the API key on every method but the open ones
//! ([`super::auth::OPEN_GRPC_PATHS`]), and INVALID_ARGUMENT instead of INTERNAL for a request whose protobuf
//! does not decode.
//!
//! tonic's prost codec reports an undecodable message as INTERNAL, the code for a server fault; the fault
//! is the caller's. Unary methods decode before our code runs, so the answer is rewritten here (tonic puts
//! the [`Status`] in the response's extensions); streaming methods see the error as a stream item and map
//! it with [`caller_fault`].

use std::future::Future;
use std::pin::Pin;
use std::task::{Context, Poll};

use tonic::Status;
use tonic::body::Body;

use super::auth::{ApiKey, grpc_path_is_open};
use crate::error::Error;
use crate::metrics::Metrics;

/// What tonic-prost's decode errors start with (`prost::DecodeError`'s message, prefixed by tonic).
const DECODE_ERROR_PREFIX: &str = "failed to decode Protobuf message";

/// `status`, as INVALID_ARGUMENT when it is a protobuf decode error.
pub fn caller_fault(status: Status) -> Status {
    if status.code() == tonic::Code::Internal && status.message().starts_with(DECODE_ERROR_PREFIX) {
        Status::invalid_argument(status.message())
    } else {
        status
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
        Box::pin(async move { answer.await.map(rewrite_decode_error) })
    }
}

fn rewrite_decode_error(response: axum::http::Response<Body>) -> axum::http::Response<Body> {
    match response.extensions().get::<Status>() {
        Some(status) if status.code() == tonic::Code::Internal && status.message().starts_with(DECODE_ERROR_PREFIX) => {
            caller_fault(status.clone()).into_http()
        }
        _ => response,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn decode_errors_are_the_callers_fault() {
        let decode = Status::internal(format!("{DECODE_ERROR_PREFIX}: invalid wire type"));
        assert_eq!(caller_fault(decode).code(), tonic::Code::InvalidArgument);
        assert_eq!(caller_fault(Status::internal("the batcher dropped a patch")).code(), tonic::Code::Internal);
        let rewritten = rewrite_decode_error(Status::internal(format!("{DECODE_ERROR_PREFIX}: x")).into_http());
        assert_eq!(rewritten.headers().get("grpc-status").unwrap(), "3");
    }
}
