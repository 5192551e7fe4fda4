//! The `/v1` error answer, shared by its handlers and the API key check in front of them.

use axum::Json;
use axum::response::{IntoResponse, Response};
use serde::Serialize;
use utoipa::ToSchema;

use super::status::http_status;
use crate::error::Error;

/// An error as an HTTP answer: `{"error": {"kind": ..., "message": ...}}`.
#[derive(Debug)]
pub struct ApiError(pub Error);

impl From<Error> for ApiError {
    fn from(e: Error) -> Self {
        ApiError(e)
    }
}

#[derive(Serialize, ToSchema)]
pub struct ErrorBody {
    error: ErrorDetail,
}

#[derive(Serialize, ToSchema)]
pub struct ErrorDetail {
    /// Stable machine-readable kind, e.g. `non_finite`, `unknown_model`, `overloaded`.
    kind: String,
    message: String,
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let status = http_status(&self.0);
        let body =
            ErrorBody { error: ErrorDetail { kind: self.0.kind().as_str().to_string(), message: self.0.to_string() } };
        (status, Json(body)).into_response()
    }
}
