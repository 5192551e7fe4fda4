//! Access control: one API key, sent as `Authorization: Bearer <key>` and compared in constant time.
//!
//! What stays open without the key, on purpose: what orchestrators and scrapers poll without credentials —
//! liveness and readiness (`/health`, `/ready`, `/v2/health/live`, `/v2/health/ready`, gRPC
//! `grpc.health.v1.Health`, KServe `ServerLive` / `ServerReady`), `/metrics` (it carries no client data:
//! labels are fixed names), the static API description (`/openapi.json`, `/docs`) and the browser viewer's
//! static files ([`super::viewer::serves`]: the page sends the key its user types with each call it makes).
//! Everything else, every prediction and model listing included, needs the key; a route added later is
//! closed unless listed here.

use std::sync::Arc;

use axum::extract::{Request, State};
use axum::http::{HeaderMap, HeaderValue, header};
use axum::middleware::Next;
use axum::response::{IntoResponse as _, Response};
use subtle::ConstantTimeEq as _;

use super::http_error::ApiError;
use crate::error::Error;
use crate::metrics::Metrics;

/// HTTP paths served without the key.
pub const OPEN_HTTP_PATHS: &[&str] =
    &["/health", "/ready", "/metrics", "/v2/health/live", "/v2/health/ready", "/openapi.json", "/docs"];

/// gRPC methods (`/package.Service/Method`) and services (`/package.Service/`) served without the key.
pub const OPEN_GRPC_PATHS: &[&str] = &[
    "/grpc.health.v1.Health/",
    "/inference.GRPCInferenceService/ServerLive",
    "/inference.GRPCInferenceService/ServerReady",
];

/// The key requests must carry; [`ApiKey::none`] lets every request through.
#[derive(Clone, Default)]
pub struct ApiKey(Option<Arc<[u8]>>);

impl std::fmt::Debug for ApiKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(if self.0.is_some() { "ApiKey(set)" } else { "ApiKey(none)" })
    }
}

impl ApiKey {
    pub fn none() -> Self {
        Self(None)
    }

    /// A key of visible ASCII characters (what an HTTP header can carry unchanged), surrounding whitespace
    /// removed (a Secret mounted from a file usually ends in a newline).
    pub fn new(key: &str) -> Result<Self, String> {
        let key = key.trim();
        if key.is_empty() {
            return Err("the API key is empty".into());
        }
        if !key.bytes().all(|b| b.is_ascii_graphic()) {
            return Err("the API key must be visible ASCII characters (no spaces or control characters)".into());
        }
        Ok(Self(Some(key.as_bytes().into())))
    }

    pub fn is_set(&self) -> bool {
        self.0.is_some()
    }

    /// Whether a request with `headers` may pass. The comparison takes the same time wherever the sent key
    /// differs (only the key's length can be learnt from timing).
    pub fn permits(&self, headers: &HeaderMap) -> bool {
        let Some(key) = &self.0 else { return true };
        let Some(token) = headers.get(header::AUTHORIZATION).and_then(|v| bearer_token(v.as_bytes())) else {
            return false;
        };
        token.ct_eq(key).into()
    }
}

/// The credentials of `Bearer <token>` (the scheme is case-insensitive, RFC 9110).
fn bearer_token(value: &[u8]) -> Option<&[u8]> {
    let (scheme, token) = value.split_at_checked(7)?;
    scheme.eq_ignore_ascii_case(b"bearer ").then(|| token.trim_ascii())
}

/// Whether `path` is a gRPC method served without the key.
pub fn grpc_path_is_open(path: &str) -> bool {
    OPEN_GRPC_PATHS.iter().any(|open| if open.ends_with('/') { path.starts_with(open) } else { path == *open })
}

/// axum middleware: 401 (`{"error": {"kind": "unauthorized", ...}}`) for a request to a closed path
/// without the key, counted in `errors_total` (a climbing count is someone guessing).
pub async fn require_key(State((key, metrics)): State<(ApiKey, Metrics)>, request: Request, next: Next) -> Response {
    let path = request.uri().path();
    if OPEN_HTTP_PATHS.contains(&path) || super::viewer::serves(path) || key.permits(request.headers()) {
        return next.run(request).await;
    }
    metrics.count_error(Error::Unauthorized.kind());
    let mut response = ApiError(Error::Unauthorized).into_response();
    response.headers_mut().insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
    response
}

#[cfg(test)]
mod tests {
    use super::*;

    fn with_auth(value: &str) -> HeaderMap {
        let mut h = HeaderMap::new();
        h.insert(header::AUTHORIZATION, HeaderValue::from_str(value).unwrap());
        h
    }

    #[test]
    fn only_the_right_bearer_token_passes() {
        let key = ApiKey::new("s3cret-key\n").unwrap();
        assert!(key.permits(&with_auth("Bearer s3cret-key")));
        assert!(key.permits(&with_auth("bearer s3cret-key")));
        for wrong in ["Bearer s3cret-kex", "Bearer s3cret-key2", "Bearer ", "Basic s3cret-key", "s3cret-key", "Bearer"]
        {
            assert!(!key.permits(&with_auth(wrong)), "{wrong:?}");
        }
        assert!(!key.permits(&HeaderMap::new()));
        assert!(ApiKey::none().permits(&HeaderMap::new()));
        assert!(ApiKey::new(" \n").is_err() && ApiKey::new("a b").is_err());
        assert_eq!(format!("{key:?}"), "ApiKey(set)", "Debug never shows the key");
    }

    #[test]
    fn open_grpc_paths() {
        assert!(grpc_path_is_open("/grpc.health.v1.Health/Check"));
        assert!(grpc_path_is_open("/inference.GRPCInferenceService/ServerLive"));
        assert!(!grpc_path_is_open("/inference.GRPCInferenceService/ModelInfer"));
        assert!(!grpc_path_is_open("/inference.GRPCInferenceService/ServerLiveX"));
        assert!(!grpc_path_is_open("/geoattn.v1.PointCloudService/Predict"));
    }
}
