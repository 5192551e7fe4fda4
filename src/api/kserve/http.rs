//! KServe v2 / Open Inference Protocol over HTTP, with the binary tensor data extension. Tensor rules are
//! in [`super`]; predictions go through the one serving path.
//!
//! Binary extension: the request's first `Inference-Header-Content-Length` bytes are the JSON header; the
//! inputs whose parameters hold `binary_data_size` follow as raw little-endian bytes, in input order.
//! Outputs are binary when the requested output says `"binary_data": true`, or when the request's
//! parameters say `"binary_data_output": true` (and the output does not say false); the answer then carries
//! `Inference-Header-Content-Length` and the binary outputs after the JSON, in output order.

use std::time::Instant;

use axum::body::Bytes;
use axum::extract::rejection::BytesRejection;
use axum::extract::{Path, State};
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use serde_json::{Map, Value, json};

use super::http_decode;
use super::{self as kserve, INPUT_NAME, MODEL_VERSION, OutputName, ParamValue, TensorData};
use crate::api::serving::Serving;
use crate::api::status::kserve_http_status;
use crate::error::{Error, Result};
use crate::pipeline::blocking;

pub const HEADER_LENGTH: &str = "inference-header-content-length";

/// The `/v2` routes, for any outer router state (the HTTP router merges them).
pub fn router<S: Clone + Send + Sync + 'static>(serving: Serving, max_body_bytes: usize) -> Router<S> {
    let state = V2State { serving, max_body_bytes };
    Router::new()
        .route("/v2", get(server_metadata))
        .route("/v2/health/live", get(live))
        .route("/v2/health/ready", get(ready))
        .route("/v2/models/{name}", get(model_metadata))
        .route("/v2/models/{name}/versions/{version}", get(model_metadata_version))
        .route("/v2/models/{name}/ready", get(model_ready))
        .route("/v2/models/{name}/versions/{version}/ready", get(model_ready_version))
        .route("/v2/models/{name}/infer", post(infer))
        .route("/v2/models/{name}/versions/{version}/infer", post(infer_version))
        .with_state(state)
}

#[derive(Clone)]
struct V2State {
    serving: Serving,
    max_body_bytes: usize,
}

impl axum::extract::FromRef<V2State> for Serving {
    fn from_ref(s: &V2State) -> Serving {
        s.serving.clone()
    }
}

/// The body, or the reason there is none (over `--max-body-bytes`: 413 with the limit; late: 408).
fn body_of(s: &V2State, body: std::result::Result<Bytes, BytesRejection>) -> Result<Bytes> {
    body.map_err(|e| crate::api::connections::body_error(e, s.max_body_bytes))
}

/// KServe v2 error body: `{"error": "message"}`.
struct V2Error(Error);

impl From<Error> for V2Error {
    fn from(e: Error) -> Self {
        V2Error(e)
    }
}

impl IntoResponse for V2Error {
    fn into_response(self) -> Response {
        (kserve_http_status(&self.0), Json(json!({ "error": self.0.to_string() }))).into_response()
    }
}

async fn server_metadata() -> Json<Value> {
    Json(json!({
        "name": kserve::SERVER_NAME,
        "version": env!("CARGO_PKG_VERSION"),
        "extensions": kserve::EXTENSIONS,
    }))
}

async fn live() -> StatusCode {
    StatusCode::OK
}

async fn ready(State(s): State<Serving>) -> StatusCode {
    if s.is_ready() { StatusCode::OK } else { StatusCode::SERVICE_UNAVAILABLE }
}

async fn model_metadata(State(s): State<Serving>, Path(name): Path<String>) -> Result<Json<Value>, V2Error> {
    metadata(&s, &name, "")
}

async fn model_metadata_version(
    State(s): State<Serving>,
    Path((name, version)): Path<(String, String)>,
) -> Result<Json<Value>, V2Error> {
    metadata(&s, &name, &version)
}

fn metadata(s: &Serving, name: &str, version: &str) -> Result<Json<Value>, V2Error> {
    let pipeline = s.pipeline()?;
    let meta = kserve::model_metadata(&pipeline, name, version)?;
    let tensor = |o: &OutputName| json!({"name": o.as_str(), "datatype": o.datatype(), "shape": o.shape(-1)});
    Ok(Json(json!({
        "name": meta.name,
        "versions": [MODEL_VERSION],
        "platform": meta.platform,
        "inputs": [{"name": INPUT_NAME, "datatype": "FP32", "shape": [-1, 3]}],
        "outputs": meta.outputs.iter().map(tensor).collect::<Vec<_>>(),
    })))
}

async fn model_ready(State(s): State<Serving>, Path(name): Path<String>) -> Result<StatusCode, V2Error> {
    readiness(&s, &name, "")
}

async fn model_ready_version(
    State(s): State<Serving>,
    Path((name, version)): Path<(String, String)>,
) -> Result<StatusCode, V2Error> {
    readiness(&s, &name, &version)
}

fn readiness(s: &Serving, name: &str, version: &str) -> Result<StatusCode, V2Error> {
    match s.pipeline() {
        Ok(p) => kserve::resolve_model(&p, name, version).map(|_| StatusCode::OK).map_err(V2Error),
        Err(_) => Ok(StatusCode::SERVICE_UNAVAILABLE),
    }
}

type Body = std::result::Result<Bytes, BytesRejection>;

async fn infer(State(s): State<V2State>, Path(name): Path<String>, headers: HeaderMap, body: Body) -> Response {
    let result = async { infer_inner(&s.serving, &name, "", &headers, body_of(&s, body)?).await }.await;
    respond(&s.serving, result)
}

async fn infer_version(
    State(s): State<V2State>,
    Path((name, version)): Path<(String, String)>,
    headers: HeaderMap,
    body: Body,
) -> Response {
    let result = async { infer_inner(&s.serving, &name, &version, &headers, body_of(&s, body)?).await }.await;
    respond(&s.serving, result)
}

fn respond(s: &Serving, result: Result<Response>) -> Response {
    s.counted(result).unwrap_or_else(|e| V2Error(e).into_response())
}

fn number_param(v: &Value) -> kserve::NumberParam<'_> {
    match v {
        Value::Number(n) => n.as_i64().map_or(kserve::NumberParam::Other, kserve::NumberParam::Int),
        Value::String(s) => kserve::NumberParam::Text(s),
        _ => kserve::NumberParam::Other,
    }
}

fn flag(params: &Map<String, Value>, key: &str) -> Option<bool> {
    params.get(key).and_then(Value::as_bool)
}

async fn infer_inner(s: &Serving, name: &str, version: &str, headers: &HeaderMap, body: Bytes) -> Result<Response> {
    let t = Instant::now();
    let pipeline = s.pipeline()?;
    let served = kserve::resolve_model(&pipeline, name, version)?;
    let model = served.name().to_string();
    let header_len = http_decode::header_length(headers.get(HEADER_LENGTH).map(|v| v.as_bytes()), body.len())?;
    // Parse JSON and gather the points off the async threads.
    let (request, points) = blocking("decode", move || http_decode::decode(&body, header_len)).await??;

    let orient = kserve::parse_orient(request.parameters.get("orient").map(Value::as_str))?;
    let wanted = kserve::requested_outputs(&served, request.outputs.iter().map(|o| o.name.as_str()), orient)?;
    let rotations = kserve::parse_rotations(request.parameters.get("rotations").map(number_param))?;
    let refine = kserve::parse_refine(request.parameters.get("refine").map(number_param))?;
    let options = kserve::request_options(model.clone(), &wanted, orient, rotations, refine);
    let all_binary = flag(&request.parameters, "binary_data_output").unwrap_or(false);
    let binary: Vec<bool> = wanted
        .iter()
        .map(|o| {
            request
                .outputs
                .iter()
                .find(|r| r.name == o.as_str())
                .and_then(|r| flag(&r.parameters, "binary_data"))
                .unwrap_or(all_binary)
        })
        .collect();

    let prediction = s.predict("http-v2", kserve::predict_request(points, t.elapsed(), options)).await?;
    let tensors = kserve::output_tensors(&prediction, &wanted)?;
    let parameters: Map<String, Value> = kserve::response_parameters(&prediction)
        .into_iter()
        .map(|(k, v)| {
            (
                k,
                match v {
                    ParamValue::Int(i) => json!(i),
                    ParamValue::Double(d) => json!(d),
                },
            )
        })
        .collect();

    blocking("encode", move || {
        let mut blobs: Vec<Vec<u8>> = Vec::new();
        let outputs: Vec<Value> = tensors
            .iter()
            .zip(&binary)
            .map(|(t, &is_binary)| {
                let mut o = json!({"name": t.name.as_str(), "datatype": t.name.datatype(), "shape": t.shape});
                if is_binary {
                    let bytes = t.data.to_bytes();
                    o["parameters"] = json!({"binary_data_size": bytes.len()});
                    blobs.push(bytes);
                } else {
                    o["data"] = match &t.data {
                        TensorData::Fp32(v) => json!(v),
                        TensorData::Bool(v) => json!(v),
                    };
                }
                o
            })
            .collect();
        let mut response =
            json!({"model_name": model, "model_version": MODEL_VERSION, "outputs": outputs, "parameters": parameters});
        if let Some(id) = request.id {
            response["id"] = json!(id);
        }
        let json_bytes = serde_json::to_vec(&response).expect("finite floats serialise");
        if blobs.is_empty() {
            return ([(header::CONTENT_TYPE, HeaderValue::from_static("application/json"))], json_bytes)
                .into_response();
        }
        let header_len = json_bytes.len();
        let mut body = json_bytes;
        for b in blobs {
            body.extend_from_slice(&b);
        }
        (
            [
                (header::CONTENT_TYPE, HeaderValue::from_static("application/octet-stream")),
                (header::HeaderName::from_static(HEADER_LENGTH), HeaderValue::from(header_len)),
            ],
            body,
        )
            .into_response()
    })
    .await
}
