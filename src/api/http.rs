//! HTTP adapter (axum).

use std::time::Instant;

use axum::body::Bytes;
use axum::extract::rejection::BytesRejection;
use axum::extract::{DefaultBodyLimit, Query, State};
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{Html, IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use serde::{Deserialize, Serialize};
use tower_http::catch_panic::CatchPanicLayer;
use tower_http::trace::TraceLayer;
use utoipa::{OpenApi, ToSchema};

use super::auth::ApiKey;
pub use super::http_error::{ApiError, ErrorBody, ErrorDetail};
use super::serving::Serving;
use crate::engine::{ModelCard, Provider};
use crate::error::Error;
use crate::formats::{self, Format};
use crate::geometry::Point;
use crate::pipeline::{
    Input, Orient, Outputs, PredictRequest, Prediction, RefinePasses, RequestOptions, Rotations, Timings, blocking,
};

/// What a file answer cannot carry in its body: the model that answered and the patches it ran.
const MODEL_HEADER: &str = "geoattn-model";
const PATCHES_HEADER: &str = "geoattn-patches";

#[derive(Debug, Clone)]
pub struct HttpConfig {
    pub max_body_bytes: usize,
    /// Needed by every route but the open ones ([`super::auth::OPEN_HTTP_PATHS`]).
    pub api_key: ApiKey,
    /// The one browser origin allowed cross-origin calls; none: no CORS headers.
    pub cors_origin: Option<HeaderValue>,
}

/// Shared by every handler: the serving path of every protocol, and this adapter's own settings.
#[derive(Clone)]
pub struct AppState {
    serving: Serving,
    config: HttpConfig,
}

impl AppState {
    pub fn new(serving: Serving, config: HttpConfig) -> Self {
        Self { serving, config }
    }
}

pub fn router(state: AppState) -> Router {
    let limit = state.config.max_body_bytes;
    let api_key = state.config.api_key.clone();
    let cors = state.config.cors_origin.clone().map(cors);
    let router = Router::new()
        .route("/v1/predict", post(predict))
        .route("/v1/models", get(models))
        .route("/health", get(health))
        .route("/ready", get(ready))
        .route("/metrics", get(metrics))
        .route("/openapi.json", get(openapi))
        .route("/docs", get(docs))
        .merge(super::viewer::router())
        .merge(super::kserve::http::router(state.serving.clone(), limit))
        .layer(DefaultBodyLimit::max(limit))
        .layer(axum::middleware::from_fn_with_state(
            (api_key, state.serving.metrics().clone()),
            super::auth::require_key,
        ))
        // Failures are logged by the handlers with their kind; the trace layer only traces.
        .layer(TraceLayer::new_for_http().on_failure(()))
        .layer(CatchPanicLayer::custom(|_: Box<dyn std::any::Any + Send>| {
            ApiError(Error::Internal("the request handler panicked".into())).into_response()
        }))
        .with_state(state);
    // Outside the key check: browsers send preflight requests without credentials.
    match cors {
        Some(cors) => router.layer(cors),
        None => router,
    }
}

/// CORS for one origin: the methods and headers the API uses, and the KServe binary header readable.
fn cors(origin: HeaderValue) -> tower_http::cors::CorsLayer {
    let inference_header = header::HeaderName::from_static(super::kserve::http::HEADER_LENGTH);
    tower_http::cors::CorsLayer::new()
        // A list, not `exact`: other origins get no allow-origin header at all.
        .allow_origin(tower_http::cors::AllowOrigin::list([origin]))
        .allow_methods([axum::http::Method::GET, axum::http::Method::POST])
        .allow_headers([header::AUTHORIZATION, header::CONTENT_TYPE, header::ACCEPT, inference_header.clone()])
        .expose_headers([
            inference_header,
            header::HeaderName::from_static(MODEL_HEADER),
            header::HeaderName::from_static(PATCHES_HEADER),
            header::HeaderName::from_static("server-timing"),
        ])
}

/// The PLY answer's metadata as headers; the stage timings as a standard `Server-Timing` header (milliseconds),
/// which browsers' developer tools show as they are. As in the JSON answer's `timings_ms`, `inference` sums the
/// batches' run times, which overlap when several sessions run at once.
fn file_answer_headers(prediction: &Prediction, format: Format) -> [(header::HeaderName, HeaderValue); 4] {
    let stages = prediction.timings.stages();
    let timing = stages.iter().map(|(name, ms)| format!("{name};dur={ms:.3}")).collect::<Vec<_>>().join(", ");
    let model = HeaderValue::from_str(&prediction.model).unwrap_or_else(|_| HeaderValue::from_static(""));
    [
        (header::CONTENT_TYPE, HeaderValue::from_static(format.media_type())),
        (header::HeaderName::from_static(MODEL_HEADER), model),
        (header::HeaderName::from_static(PATCHES_HEADER), HeaderValue::from(prediction.patches)),
        (header::HeaderName::from_static("server-timing"), HeaderValue::from_str(&timing).expect("ASCII")),
    ]
}

/// Options for non-JSON bodies (and defaults for JSON ones).
#[derive(Debug, Default, Deserialize, utoipa::IntoParams)]
pub struct PredictQuery {
    /// `ga` (default), `dgcnn` or `pca`.
    model: Option<String>,
    /// Comma-separated: `normals`, `sharp` (default both).
    outputs: Option<String>,
    /// `none` (default), `consistent` or `viewpoint:x,y,z`.
    orient: Option<String>,
    /// Passes over the cloud, each turned by another rotation, whose answers are averaged, 1 to 16 (default: the
    /// server's `--rotations`): more accurate, and as many times the inference.
    rotations: Option<String>,
    /// Passes of the normal filter over a learned model's normals, 0 to 8 (default: the server's `--refine-passes`,
    /// 2); 0 answers the networks' normals as they are.
    refine: Option<String>,
}

/// JSON request body.
#[derive(Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct PredictBody {
    /// The cloud: `[[x, y, z], ...]`.
    #[schema(value_type = Vec<Vec<f32>>)]
    points: formats::json::Points,
    /// `ga` (default), `dgcnn` or `pca`.
    model: Option<String>,
    /// Any of `normals`, `sharp` (default both).
    #[serde(default, deserialize_with = "super::bounded_json::optional_list")]
    outputs: Option<Vec<String>>,
    /// `"none"` (default), `"consistent"` or `{"viewpoint": [x, y, z]}`.
    #[schema(value_type = Option<Object>)]
    #[serde(default, deserialize_with = "super::bounded_json::orient")]
    orient: Option<Orient>,
    /// Passes over the cloud, each turned by another rotation, whose answers are averaged, 1 to 16 (default: the
    /// server's `--rotations`).
    #[schema(value_type = Option<u64>)]
    rotations: Option<serde_json::Number>,
    /// Passes of the normal filter over a learned model's normals, 0 to 8 (default: the server's
    /// `--refine-passes`, 2); 0 answers the networks' normals as they are.
    #[schema(value_type = Option<u64>)]
    refine: Option<serde_json::Number>,
}

#[derive(Serialize, ToSchema)]
pub struct PredictResponse {
    model: String,
    /// Number of points M.
    points: usize,
    /// Patches run: those the cloud was tiled into, over every pass of a rotation ensemble (0 for `pca`).
    patches: usize,
    /// M unit normals (unoriented unless `orient` was given).
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(value_type = Option<Vec<Vec<f32>>>)]
    normals: Option<Vec<Point>>,
    #[serde(skip_serializing_if = "Option::is_none")]
    sharp: Option<Vec<bool>>,
    #[serde(skip_serializing_if = "Option::is_none")]
    sharp_probability: Option<Vec<f32>>,
    /// With `orient`: each normal's confidence in its sign, 0 to 1 (docs/orientation.md).
    #[serde(skip_serializing_if = "Option::is_none")]
    orient_confidence: Option<Vec<f32>>,
    timings_ms: Timings,
}

impl From<Prediction> for PredictResponse {
    fn from(p: Prediction) -> Self {
        PredictResponse {
            model: p.model,
            points: p.points.len(),
            patches: p.patches,
            normals: p.normals,
            sharp: p.sharp,
            sharp_probability: p.sharp_probability,
            orient_confidence: p.orient_confidence,
            timings_ms: p.timings,
        }
    }
}

/// Predict normals and sharp features for a point cloud.
///
/// The body is JSON (`application/json`, with options inside), PLY (`application/x-ply`, ASCII or binary),
/// little-endian f32 x,y,z triples (`application/octet-stream`), `.npy` (`application/x-npy`), xyz text
/// (`text/plain`) or a scanner file (`model/e57`, `application/vnd.las`, `application/vnd.laszip`,
/// `application/x-pcd`); options of non-JSON bodies go in the query string. `Accept` names the answer's file format
/// (any of those but raw f32; `application/x-ply`: a binary PLY with x y z nx ny nz sharp sharp_probability, and
/// orient_confidence with `orient`); a scanner file is answered in its own format unless `Accept` says otherwise.
#[utoipa::path(
    post,
    path = "/v1/predict",
    params(PredictQuery),
    request_body(content = PredictBody, description = "JSON body, or a PLY / raw f32 / npy / xyz body with options in the query", content_type = "application/json"),
    responses(
        (status = 200, description = "Per-point predictions: JSON, or the file format Accept names (PLY, E57, LAS, LAZ, PCD, NPY, xyz)", body = PredictResponse),
        (status = 400, description = "Malformed input, wrong point shape, unknown model or output", body = ErrorBody),
        (status = 413, description = "Body or cloud over the configured limit", body = ErrorBody),
        (status = 415, description = "Unsupported content type", body = ErrorBody),
        (status = 422, description = "Empty cloud, non-finite coordinate, output the model lacks", body = ErrorBody),
        (status = 429, description = "Model queue full", body = ErrorBody),
        (status = 503, description = "Models still loading", body = ErrorBody),
        (status = 504, description = "Request timed out", body = ErrorBody),
    )
)]
async fn predict(
    State(state): State<AppState>,
    headers: HeaderMap,
    query: Result<Query<PredictQuery>, axum::extract::rejection::QueryRejection>,
    body: Result<Bytes, BytesRejection>,
) -> Response {
    let outcome = predict_inner(&state, &headers, query, body).await.map_err(|e| e.0);
    match state.serving.counted(outcome) {
        Ok(response) => response,
        Err(e) => ApiError(e).into_response(),
    }
}

async fn predict_inner(
    state: &AppState,
    headers: &HeaderMap,
    query: Result<Query<PredictQuery>, axum::extract::rejection::QueryRejection>,
    body: Result<Bytes, BytesRejection>,
) -> Result<Response, ApiError> {
    let Query(query) = query.map_err(|e| Error::InvalidParameter { name: "query", message: e.body_text() })?;
    let body = body.map_err(|e| super::connections::body_error(e, state.config.max_body_bytes))?;
    // Not ready yet is the answer whatever the request holds.
    state.serving.pipeline()?;

    let content_type = headers.get(header::CONTENT_TYPE).and_then(|v| v.to_str().ok()).unwrap_or("application/json");
    let format =
        Format::from_content_type(content_type).ok_or_else(|| Error::UnsupportedMediaType(content_type.to_string()))?;

    let mut model = query.model;
    let mut outputs = query.outputs.as_deref().map(|o| Outputs::parse(o.split(','))).transpose()?;
    let mut orient = query.orient.as_deref().map(Orient::parse).transpose()?;
    let mut rotations = query.rotations.as_deref().map(Rotations::parse).transpose()?;
    let mut refine = query.refine.as_deref().map(RefinePasses::parse).transpose()?;
    let input = if format == Format::Json {
        let t = Instant::now();
        let parsed: PredictBody = blocking("decode", move || serde_json::from_slice::<PredictBody>(&body))
            .await?
            .map_err(formats::json::json_error)?;
        let points = parsed.points.into_points()?;
        model = parsed.model.or(model);
        if let Some(list) = parsed.outputs {
            outputs = Some(Outputs::parse(list.iter().map(String::as_str))?);
        }
        orient = parsed.orient.or(orient);
        if let Some(n) = parsed.rotations {
            // Any JSON number reaches here, so that -1 or 2.5 get the same answer as in the query string.
            rotations = Some(Rotations::parse(&n.to_string())?);
        }
        if let Some(n) = parsed.refine {
            refine = Some(RefinePasses::parse(&n.to_string())?);
        }
        Input::Points { points, decode: t.elapsed() }
    } else {
        Input::Encoded { format, bytes: body.to_vec() }
    };
    let options = RequestOptions {
        model: RequestOptions::model_or_default(model.as_deref()),
        outputs: outputs.unwrap_or_default(),
        orient: orient.unwrap_or_default(),
        rotations,
        refine,
    };
    let request = PredictRequest { input, options };
    let prediction = state.serving.predict("http", request).await?;

    let answer = answer_format(headers, format);
    let response = blocking("encode", move || -> Result<Response, Error> {
        Ok(match answer {
            Some(format) => {
                let bytes = formats::encode(format, &prediction.annotated())?;
                (file_answer_headers(&prediction, format), bytes).into_response()
            }
            None => {
                let body = serde_json::to_vec(&PredictResponse::from(prediction)).expect("finite floats serialise");
                ([(header::CONTENT_TYPE, HeaderValue::from_static("application/json"))], body).into_response()
            }
        })
    })
    .await??;
    Ok(response)
}

/// The file format the answer is written in, `None` for JSON: the first of the `Accept` header's types that is a
/// file format geoattn writes (PLY, E57, LAS, LAZ, PCD, NPY, xyz text: what gRPC's `answer_file_type` takes); JSON
/// where it asks for JSON; otherwise, a scanner file is answered in its own format with everything it held,
/// anything else in JSON.
fn answer_format(headers: &HeaderMap, input: Format) -> Option<Format> {
    let accept = headers.get(header::ACCEPT).and_then(|v| v.to_str().ok()).unwrap_or("");
    for media in accept.split(',').map(|m| m.split(';').next().unwrap_or("").trim().to_ascii_lowercase()) {
        match Format::from_content_type(&media) {
            Some(Format::Json) => return None,
            Some(Format::RawF32) | None => {}
            Some(file) => return Some(file),
        }
    }
    input.is_scanner_file().then_some(input)
}

#[derive(Serialize, ToSchema)]
pub struct ModelsResponse {
    /// Execution provider the learned models run on.
    provider: Provider,
    max_batch: usize,
    max_queue_delay_ms: f64,
    queue_capacity: usize,
    max_points: usize,
    models: Vec<ModelInfo>,
    /// Files found in the models directory that are not served, with the reason.
    skipped: Vec<String>,
}

#[derive(Serialize, ToSchema)]
pub struct ModelInfo {
    name: String,
    /// `onnx` for the networks, `classical` for `pca`.
    kind: String,
    outputs: Vec<String>,
    /// Patch size the cloud is tiled into (none for `pca`).
    patch_points: Option<usize>,
    /// Neighbourhood size.
    k: usize,
    /// The ONNX metadata of each network, by task.
    networks: Vec<NetworkInfo>,
}

#[derive(Serialize, ToSchema)]
pub struct NetworkInfo {
    provider: Provider,
    #[serde(flatten)]
    card: ModelCard,
}

/// Served models, their metadata and the execution provider.
#[utoipa::path(get, path = "/v1/models", responses((status = 200, body = ModelsResponse), (status = 503, body = ErrorBody)))]
async fn models(State(state): State<AppState>) -> Result<Json<ModelsResponse>, ApiError> {
    let pipeline = state.serving.pipeline()?;
    let models = pipeline
        .models()
        .iter()
        .map(|m| ModelInfo {
            name: m.name().to_string(),
            kind: if m.is_classical() { "classical" } else { "onnx" }.into(),
            outputs: m.tasks().iter().map(|t| t.as_str().to_string()).collect(),
            patch_points: m.patch_points(),
            k: m.k(),
            networks: m
                .networks()
                .into_iter()
                .map(|(provider, card)| NetworkInfo { provider, card: card.clone() })
                .collect(),
        })
        .collect();
    let engine = pipeline.engine_summary();
    Ok(Json(ModelsResponse {
        provider: engine.provider,
        max_batch: engine.batching.max_batch,
        max_queue_delay_ms: engine.batching.max_delay.as_secs_f64() * 1e3,
        queue_capacity: engine.batching.queue_capacity,
        max_points: pipeline.config().max_points,
        models,
        skipped: engine.skipped.to_vec(),
    }))
}

#[derive(Serialize, ToSchema)]
pub struct StatusBody {
    status: &'static str,
}

/// Liveness: the process answers.
#[utoipa::path(get, path = "/health", responses((status = 200, body = StatusBody)))]
async fn health() -> Json<StatusBody> {
    Json(StatusBody { status: "ok" })
}

/// Readiness: 200 once the models are loaded, 503 before.
#[utoipa::path(get, path = "/ready", responses((status = 200, body = StatusBody), (status = 503, body = StatusBody)))]
async fn ready(State(state): State<AppState>) -> (StatusCode, Json<StatusBody>) {
    if state.serving.is_ready() {
        (StatusCode::OK, Json(StatusBody { status: "ready" }))
    } else {
        (StatusCode::SERVICE_UNAVAILABLE, Json(StatusBody { status: "loading" }))
    }
}

/// Prometheus metrics (text exposition format).
#[utoipa::path(get, path = "/metrics", responses((status = 200, description = "Prometheus text format", content_type = "text/plain")))]
async fn metrics(State(state): State<AppState>) -> impl IntoResponse {
    ([(header::CONTENT_TYPE, "text/plain; version=0.0.4")], state.serving.metrics().render())
}

#[derive(OpenApi)]
#[openapi(
    info(
        title = "geoattn",
        description = "Unit normals and sharp-feature labels for every point of a 3D point cloud."
    ),
    paths(predict, models, health, ready, metrics),
    components(schemas(
        PredictBody,
        PredictResponse,
        Timings,
        ErrorBody,
        ErrorDetail,
        ModelsResponse,
        ModelInfo,
        NetworkInfo,
        StatusBody
    ))
)]
pub struct ApiDoc;

async fn openapi() -> Json<utoipa::openapi::OpenApi> {
    Json(ApiDoc::openapi())
}

async fn docs() -> Html<&'static str> {
    Html(super::docs::PAGE)
}
