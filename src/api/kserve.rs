//! KServe v2 / Open Inference Protocol: the tensor conventions shared by the HTTP (`v2_http`) and gRPC
//! adapters, and the gRPC `inference.GRPCInferenceService`.
//!
//! Input `points` FP32 `[M, 3]` (or `[1, M, 3]`); outputs `normals` FP32 `[M, 3]`, `sharp_probability` FP32 `[M]`,
//! `sharp` BOOL `[M]`. Model names are those of `/v1/models`; the only version is "1".

use std::collections::HashMap;
use std::pin::Pin;
use std::time::{Duration, Instant};

use futures::{Stream, StreamExt as _};
use tonic::{Request, Response, Status, Streaming};

use super::grpc::proto::inference as pb;
use super::serving::Serving;
use super::status::to_status;
use crate::engine::Task;
use crate::error::{Error, Result};
use crate::geometry::Point;
use crate::pipeline::{DEFAULT_MODEL, Input, Orient, Outputs, PCA_MODEL, Pipeline, PredictRequest, Prediction};

pub const INPUT_NAME: &str = "points";
pub const SERVER_NAME: &str = "geoattn";
pub const MODEL_VERSION: &str = "1";
/// Protocol extensions served (`GET /v2`, ServerMetadata).
pub const EXTENSIONS: &[&str] = &["binary_tensor_data"];

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OutputName {
    Normals,
    SharpProbability,
    Sharp,
}

impl OutputName {
    pub const ALL: [OutputName; 3] = [OutputName::Normals, OutputName::SharpProbability, OutputName::Sharp];

    pub fn parse(name: &str) -> Result<Self> {
        match name {
            "normals" => Ok(OutputName::Normals),
            "sharp_probability" => Ok(OutputName::SharpProbability),
            "sharp" => Ok(OutputName::Sharp),
            other => Err(Error::InvalidParameter {
                name: "outputs",
                message: format!("unknown output tensor `{other}`; expected normals, sharp_probability or sharp"),
            }),
        }
    }

    pub fn as_str(self) -> &'static str {
        match self {
            OutputName::Normals => "normals",
            OutputName::SharpProbability => "sharp_probability",
            OutputName::Sharp => "sharp",
        }
    }

    pub fn datatype(self) -> &'static str {
        match self {
            OutputName::Sharp => "BOOL",
            _ => "FP32",
        }
    }

    /// Shape with M = -1 (metadata) or the cloud's size.
    pub fn shape(self, m: i64) -> Vec<i64> {
        match self {
            OutputName::Normals => vec![m, 3],
            _ => vec![m],
        }
    }

    fn task(self) -> Task {
        match self {
            OutputName::Normals => Task::Normals,
            _ => Task::Sharp,
        }
    }
}

fn unknown_model(pipeline: &Pipeline, name: &str) -> Error {
    Error::UnknownModel { name: name.to_string(), available: pipeline.model_names().join(", ") }
}

/// The model's name checked against the served ones (an empty name means the default model) and its
/// version ("" or "1").
pub fn resolve_model(pipeline: &Pipeline, name: &str, version: &str) -> Result<String> {
    let name = if name.is_empty() { DEFAULT_MODEL } else { name };
    if !pipeline.model_names().iter().any(|m| m == name) {
        return Err(unknown_model(pipeline, name));
    }
    if !version.is_empty() && version != MODEL_VERSION {
        return Err(Error::UnknownModel {
            name: format!("{name} version {version}"),
            available: format!("{name} version {MODEL_VERSION}"),
        });
    }
    Ok(name.to_string())
}

/// The output tensors a model can produce, in [`OutputName::ALL`] order.
pub fn model_outputs(pipeline: &Pipeline, name: &str) -> Vec<OutputName> {
    if name == PCA_MODEL {
        return OutputName::ALL.to_vec();
    }
    let Some(model) = pipeline.engine().learned.get(name) else {
        return Vec::new();
    };
    OutputName::ALL.into_iter().filter(|o| model.head(o.task()).is_some()).collect()
}

pub struct ModelMetadata {
    pub name: String,
    pub platform: &'static str,
    pub outputs: Vec<OutputName>,
}

pub fn model_metadata(pipeline: &Pipeline, name: &str, version: &str) -> Result<ModelMetadata> {
    let name = resolve_model(pipeline, name, version)?;
    let platform = if name == PCA_MODEL { "geoattn_classical" } else { "onnxruntime_onnx" };
    Ok(ModelMetadata { outputs: model_outputs(pipeline, &name), name, platform })
}

/// Requested output names (none: all the model has), without duplicates, in the order asked.
pub fn requested_outputs<'a>(
    pipeline: &Pipeline,
    model: &str,
    names: impl IntoIterator<Item = &'a str>,
) -> Result<Vec<OutputName>> {
    let mut out: Vec<OutputName> = Vec::new();
    for name in names {
        let o = OutputName::parse(name)?;
        if !out.contains(&o) {
            out.push(o);
        }
    }
    if out.is_empty() {
        out = model_outputs(pipeline, model);
    }
    Ok(out)
}

/// Check the `points` input's name, datatype and shape against the number of values it carries, and
/// turn the values into points. Finiteness, emptiness and the size limit are the pipeline's checks.
pub fn points_from_tensor(name: &str, datatype: &str, shape: &[i64], values: Vec<f32>) -> Result<Vec<Point>> {
    let bad = |message: String| Error::InvalidParameter { name: "inputs", message };
    if name != INPUT_NAME {
        return Err(bad(format!("unknown input tensor `{name}`; the only input is `{INPUT_NAME}` FP32 [M, 3]")));
    }
    if datatype != "FP32" {
        return Err(bad(format!("input `{INPUT_NAME}` has datatype {datatype}; expected FP32")));
    }
    let m = match shape {
        [m, 3] | [1, m, 3] if *m >= 0 => *m,
        _ => {
            return Err(bad(format!("input `{INPUT_NAME}` has shape {shape:?}; expected [M, 3] or [1, M, 3]")));
        }
    };
    // The client's M: checked, since a product that wraps would match a short tensor.
    let declared = usize::try_from(m).ok().and_then(|m| m.checked_mul(3));
    if declared != Some(values.len()) {
        let declared = declared.map_or_else(|| "more than can be addressed".to_string(), |n| n.to_string());
        return Err(bad(format!(
            "input `{INPUT_NAME}` has shape {shape:?} ({declared} values) but carries {} values",
            values.len()
        )));
    }
    Ok(values.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect())
}

/// Little-endian f32 values of a binary tensor.
pub fn f32_from_le(bytes: &[u8]) -> Result<Vec<f32>> {
    if bytes.len() % 4 != 0 {
        return Err(Error::InvalidParameter {
            name: "inputs",
            message: format!("binary FP32 data of {} bytes is not a whole number of 4-byte floats", bytes.len()),
        });
    }
    Ok(bytes.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect())
}

/// `orient` request parameter: "none" (default), "consistent" (or "viewpoint:x,y,z").
pub fn parse_orient(value: Option<&str>) -> Result<Orient> {
    value.map(Orient::parse).transpose().map(Option::unwrap_or_default)
}

pub fn predict_request(
    points: Vec<Point>,
    decode: Duration,
    model: String,
    wanted: &[OutputName],
    orient: Orient,
) -> PredictRequest {
    let outputs = Outputs {
        normals: wanted.contains(&OutputName::Normals),
        sharp: wanted.iter().any(|o| matches!(o, OutputName::Sharp | OutputName::SharpProbability)),
    };
    PredictRequest { input: Input::Points { points, decode }, model, outputs, orient }
}

pub enum TensorData {
    Fp32(Vec<f32>),
    Bool(Vec<bool>),
}

impl TensorData {
    /// Raw little-endian bytes (BOOL: one byte each), as in `raw_output_contents` and binary HTTP outputs.
    pub fn to_bytes(&self) -> Vec<u8> {
        match self {
            TensorData::Fp32(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            TensorData::Bool(v) => v.iter().map(|&b| b as u8).collect(),
        }
    }
}

pub struct OutputTensor {
    pub name: OutputName,
    pub shape: Vec<i64>,
    pub data: TensorData,
}

/// The requested outputs of a prediction as tensors, in the order asked.
pub fn output_tensors(prediction: &Prediction, wanted: &[OutputName]) -> Result<Vec<OutputTensor>> {
    let m = prediction.points.len() as i64;
    let missing = |o: OutputName| Error::Internal(format!("the pipeline did not produce `{}`", o.as_str()));
    wanted
        .iter()
        .map(|&o| {
            let data = match o {
                OutputName::Normals => TensorData::Fp32(
                    prediction.normals.as_ref().ok_or_else(|| missing(o))?.iter().flatten().copied().collect(),
                ),
                OutputName::SharpProbability => {
                    TensorData::Fp32(prediction.sharp_probability.clone().ok_or_else(|| missing(o))?)
                }
                OutputName::Sharp => TensorData::Bool(prediction.sharp.clone().ok_or_else(|| missing(o))?),
            };
            Ok(OutputTensor { name: o, shape: o.shape(m), data })
        })
        .collect()
}

/// Timings and counts returned as response parameters.
pub fn response_parameters(p: &Prediction) -> Vec<(&'static str, ParamValue)> {
    let t = &p.timings;
    vec![
        ("points", ParamValue::Int(p.points.len() as i64)),
        ("patches", ParamValue::Int(p.patches as i64)),
        ("decode_ms", ParamValue::Double(t.decode)),
        ("tiling_ms", ParamValue::Double(t.tiling)),
        ("queue_ms", ParamValue::Double(t.queue)),
        ("inference_ms", ParamValue::Double(t.inference)),
        ("merge_ms", ParamValue::Double(t.merge)),
        ("orient_ms", ParamValue::Double(t.orient)),
        ("total_ms", ParamValue::Double(t.total)),
    ]
}

pub enum ParamValue {
    Int(i64),
    Double(f64),
}

// ---------------------------------------------------------------------------------------------------
// gRPC: inference.GRPCInferenceService

#[derive(Clone)]
pub struct InferenceService {
    serving: Serving,
    stream_concurrency: usize,
}

impl InferenceService {
    pub fn new(serving: Serving, stream_concurrency: usize) -> Self {
        Self { serving, stream_concurrency: stream_concurrency.max(1) }
    }

    async fn infer(&self, mut request: pb::ModelInferRequest) -> Result<pb::ModelInferResponse> {
        let t = Instant::now();
        let pipeline = self.serving.pipeline()?;
        let model = resolve_model(&pipeline, &request.model_name, &request.model_version)?;
        let wanted = requested_outputs(&pipeline, &model, request.outputs.iter().map(|o| o.name.as_str()))?;
        let orient = parse_orient(request.parameters.get("orient").and_then(string_param))?;
        if request.inputs.len() != 1 {
            return Err(Error::InvalidParameter {
                name: "inputs",
                message: format!("expected one input tensor `{INPUT_NAME}`, got {}", request.inputs.len()),
            });
        }
        if request.raw_input_contents.len() > request.inputs.len() {
            return Err(Error::InvalidParameter {
                name: "raw_input_contents",
                message: format!(
                    "{} raw_input_contents for {} input(s); send at most one per input",
                    request.raw_input_contents.len(),
                    request.inputs.len()
                ),
            });
        }
        let request_id = std::mem::take(&mut request.id);
        let input = request.inputs.swap_remove(0);
        let raw = request.raw_input_contents.pop();
        // Up to a whole message of floats to convert: off the async threads.
        let points = tokio::task::spawn_blocking(move || {
            let values = match raw {
                Some(raw) => {
                    if input.contents.as_ref().is_some_and(|c| !c.fp32_contents.is_empty()) {
                        return Err(Error::InvalidParameter {
                            name: "inputs",
                            message: "input has both `contents` and `raw_input_contents`".into(),
                        });
                    }
                    f32_from_le(&raw)?
                }
                None => input.contents.map(|c| c.fp32_contents).unwrap_or_default(),
            };
            points_from_tensor(&input.name, &input.datatype, &input.shape, values)
        })
        .await
        .map_err(|_| Error::Internal("decoding the input tensor failed".into()))??;
        let prediction = self
            .serving
            .predict("grpc-v2", predict_request(points, t.elapsed(), model.clone(), &wanted, orient))
            .await?;
        let tensors = output_tensors(&prediction, &wanted)?;
        let mut parameters = HashMap::new();
        for (k, v) in response_parameters(&prediction) {
            let choice = match v {
                ParamValue::Int(i) => pb::infer_parameter::ParameterChoice::Int64Param(i),
                ParamValue::Double(d) => pb::infer_parameter::ParameterChoice::DoubleParam(d),
            };
            parameters.insert(k.to_string(), pb::InferParameter { parameter_choice: Some(choice) });
        }
        Ok(pb::ModelInferResponse {
            model_name: model,
            model_version: MODEL_VERSION.into(),
            id: request_id,
            parameters,
            outputs: tensors
                .iter()
                .map(|t| pb::model_infer_response::InferOutputTensor {
                    name: t.name.as_str().into(),
                    datatype: t.name.datatype().into(),
                    shape: t.shape.clone(),
                    parameters: HashMap::new(),
                    contents: None,
                })
                .collect(),
            // Like Triton: outputs always travel as raw bytes over gRPC.
            raw_output_contents: tensors.iter().map(|t| t.data.to_bytes()).collect(),
        })
    }
}

fn string_param(p: &pb::InferParameter) -> Option<&str> {
    match &p.parameter_choice {
        Some(pb::infer_parameter::ParameterChoice::StringParam(s)) => Some(s),
        _ => None,
    }
}

type StreamOf<T> = Pin<Box<dyn Stream<Item = std::result::Result<T, Status>> + Send + 'static>>;

#[tonic::async_trait]
impl pb::grpc_inference_service_server::GrpcInferenceService for InferenceService {
    async fn server_live(
        &self,
        _: Request<pb::ServerLiveRequest>,
    ) -> std::result::Result<Response<pb::ServerLiveResponse>, Status> {
        Ok(Response::new(pb::ServerLiveResponse { live: true }))
    }

    async fn server_ready(
        &self,
        _: Request<pb::ServerReadyRequest>,
    ) -> std::result::Result<Response<pb::ServerReadyResponse>, Status> {
        Ok(Response::new(pb::ServerReadyResponse { ready: self.serving.is_ready() }))
    }

    async fn model_ready(
        &self,
        request: Request<pb::ModelReadyRequest>,
    ) -> std::result::Result<Response<pb::ModelReadyResponse>, Status> {
        let r = request.into_inner();
        let ready = match self.serving.pipeline() {
            Ok(p) => {
                resolve_model(&p, &r.name, &r.version).map_err(|e| to_status(&e))?;
                true
            }
            Err(_) => false,
        };
        Ok(Response::new(pb::ModelReadyResponse { ready }))
    }

    async fn server_metadata(
        &self,
        _: Request<pb::ServerMetadataRequest>,
    ) -> std::result::Result<Response<pb::ServerMetadataResponse>, Status> {
        Ok(Response::new(pb::ServerMetadataResponse {
            name: SERVER_NAME.into(),
            version: env!("CARGO_PKG_VERSION").into(),
            extensions: EXTENSIONS.iter().map(|s| s.to_string()).collect(),
        }))
    }

    async fn model_metadata(
        &self,
        request: Request<pb::ModelMetadataRequest>,
    ) -> std::result::Result<Response<pb::ModelMetadataResponse>, Status> {
        let r = request.into_inner();
        let pipeline = self.serving.pipeline().map_err(|e| to_status(&e))?;
        let meta = model_metadata(&pipeline, &r.name, &r.version).map_err(|e| to_status(&e))?;
        use pb::model_metadata_response::TensorMetadata;
        Ok(Response::new(pb::ModelMetadataResponse {
            name: meta.name,
            versions: vec![MODEL_VERSION.into()],
            platform: meta.platform.into(),
            inputs: vec![TensorMetadata { name: INPUT_NAME.into(), datatype: "FP32".into(), shape: vec![-1, 3] }],
            outputs: meta
                .outputs
                .iter()
                .map(|o| TensorMetadata { name: o.as_str().into(), datatype: o.datatype().into(), shape: o.shape(-1) })
                .collect(),
        }))
    }

    async fn model_infer(
        &self,
        request: Request<pb::ModelInferRequest>,
    ) -> std::result::Result<Response<pb::ModelInferResponse>, Status> {
        match self.infer(request.into_inner()).await {
            Ok(r) => Ok(Response::new(r)),
            Err(e) => {
                self.serving.count_error(&e);
                Err(to_status(&e))
            }
        }
    }

    type ModelStreamInferStream = StreamOf<pb::ModelStreamInferResponse>;

    /// Ordered, with `stream_concurrency` requests in flight; the inbound stream is read only as answers
    /// leave, so a client that does not read its answers is throttled by HTTP/2 flow control.
    async fn model_stream_infer(
        &self,
        request: Request<Streaming<pb::ModelInferRequest>>,
    ) -> std::result::Result<Response<Self::ModelStreamInferStream>, Status> {
        let service = self.clone();
        let answers = request
            .into_inner()
            .map(move |item| {
                let service = service.clone();
                async move {
                    let request = item.map_err(super::grpc_gate::caller_fault)?;
                    let id = request.id.clone();
                    let model_name = request.model_name.clone();
                    Ok(match service.infer(request).await {
                        Ok(r) => pb::ModelStreamInferResponse { error_message: String::new(), infer_response: Some(r) },
                        Err(e) => {
                            service.serving.count_error(&e);
                            // Triton answers failed stream requests with an error message and the request's id.
                            pb::ModelStreamInferResponse {
                                error_message: e.to_string(),
                                infer_response: Some(pb::ModelInferResponse { model_name, id, ..Default::default() }),
                            }
                        }
                    })
                }
            })
            .buffered(self.stream_concurrency);
        Ok(Response::new(Box::pin(answers)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shapes_whose_product_wraps_are_refused() {
        // 6148914691236517207 * 3 wraps to 5 in 64-bit arithmetic.
        let wraps = 6148914691236517207i64;
        for shape in [vec![wraps, 3], vec![1, wraps, 3], vec![i64::MAX, 3]] {
            let r = points_from_tensor(INPUT_NAME, "FP32", &shape, vec![0.0; 5]);
            assert!(matches!(r, Err(Error::InvalidParameter { .. })), "{shape:?}: {r:?}");
        }
        assert_eq!(points_from_tensor(INPUT_NAME, "FP32", &[2, 3], vec![1.0; 6]).unwrap().len(), 2);
        assert!(points_from_tensor(INPUT_NAME, "FP32", &[-1, 3], vec![]).is_err());
    }
}
