//! KServe v2 / Open Inference Protocol. This module holds the tensor conventions, shared by its two faces:
//! [`http`] (with the binary tensor extension) and [`grpc`] (`inference.GRPCInferenceService`). Neither
//! face knows the other's wire format.
//!
//! Input `points` FP32 `[M, 3]` (or `[1, M, 3]`); outputs `normals` FP32 `[M, 3]`, `sharp_probability` FP32 `[M]`,
//! `sharp` BOOL `[M]`. Model names are those of `/v1/models`; the only version is "1".

pub mod grpc;
pub mod http;
pub mod http_decode;

use std::time::Duration;

use crate::engine::Task;
use crate::error::{Error, Result};
use crate::geometry::Point;
use crate::pipeline::{
    Count, DEFAULT_MODEL, Input, Orient, Outputs, Pipeline, PredictRequest, Prediction, RefinePasses, RequestOptions,
    Rotations, ServedModel,
};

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
    /// Each normal's confidence in its sign; with an `orient` parameter only.
    OrientConfidence,
}

impl OutputName {
    pub const ALL: [OutputName; 4] =
        [OutputName::Normals, OutputName::SharpProbability, OutputName::Sharp, OutputName::OrientConfidence];

    pub fn parse(name: &str) -> Result<Self> {
        match name {
            "normals" => Ok(OutputName::Normals),
            "sharp_probability" => Ok(OutputName::SharpProbability),
            "sharp" => Ok(OutputName::Sharp),
            "orient_confidence" => Ok(OutputName::OrientConfidence),
            other => Err(Error::InvalidParameter {
                name: "outputs",
                message: format!(
                    "unknown output tensor `{other}`; expected normals, sharp_probability, sharp or orient_confidence"
                ),
            }),
        }
    }

    pub fn as_str(self) -> &'static str {
        match self {
            OutputName::Normals => "normals",
            OutputName::SharpProbability => "sharp_probability",
            OutputName::Sharp => "sharp",
            OutputName::OrientConfidence => "orient_confidence",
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
            OutputName::Normals | OutputName::OrientConfidence => Task::Normals,
            OutputName::Sharp | OutputName::SharpProbability => Task::Sharp,
        }
    }
}

/// The served model (an empty name means the default model), at a version KServe may ask for ("" or "1").
pub fn resolve_model<'p>(pipeline: &'p Pipeline, name: &str, version: &str) -> Result<ServedModel<'p>> {
    let model = pipeline.model(if name.is_empty() { DEFAULT_MODEL } else { name })?;
    if !version.is_empty() && version != MODEL_VERSION {
        let name = model.name();
        return Err(Error::UnknownModel {
            name: format!("{name} version {version}"),
            available: format!("{name} version {MODEL_VERSION}"),
        });
    }
    Ok(model)
}

/// The output tensors a model can produce, in [`OutputName::ALL`] order.
pub fn model_outputs(model: &ServedModel<'_>) -> Vec<OutputName> {
    OutputName::ALL.into_iter().filter(|o| model.answers(o.task())).collect()
}

pub struct ModelMetadata {
    pub name: String,
    pub platform: &'static str,
    pub outputs: Vec<OutputName>,
}

pub fn model_metadata(pipeline: &Pipeline, name: &str, version: &str) -> Result<ModelMetadata> {
    let model = resolve_model(pipeline, name, version)?;
    let platform = if model.is_classical() { "geoattn_classical" } else { "onnxruntime_onnx" };
    Ok(ModelMetadata { outputs: model_outputs(&model), name: model.name().to_string(), platform })
}

/// Requested output names (none: all the model has, `orient_confidence` when the normals are oriented), without
/// duplicates, in the order asked.
pub fn requested_outputs<'a>(
    model: &ServedModel<'_>,
    names: impl IntoIterator<Item = &'a str>,
    orient: Orient,
) -> Result<Vec<OutputName>> {
    let oriented = !matches!(orient, Orient::None);
    let mut out: Vec<OutputName> = Vec::new();
    for name in names {
        let o = OutputName::parse(name)?;
        if o == OutputName::OrientConfidence && !oriented {
            return Err(Error::InvalidParameter {
                name: "outputs",
                message: "`orient_confidence` is the confidence of an orientation: add an `orient` parameter".into(),
            });
        }
        if !out.contains(&o) {
            out.push(o);
        }
    }
    if out.is_empty() {
        out = model_outputs(model).into_iter().filter(|&o| oriented || o != OutputName::OrientConfidence).collect();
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

/// `orient` request parameter: "none" (default), "consistent", "sensor" (refused: a tensor carries no sensors) or
/// "viewpoint:x,y,z"; `Some(None)` is a
/// parameter sent as something other than a string, refused rather than read as absent.
pub fn parse_orient(value: Option<Option<&str>>) -> Result<Orient> {
    match value {
        None => Ok(Orient::default()),
        Some(Some(text)) => Orient::parse(text),
        Some(None) => Err(Error::InvalidParameter {
            name: "orient",
            message: "must be a string: none, consistent, sensor or viewpoint:x,y,z".into(),
        }),
    }
}

/// A request parameter's value as the protocol carried it, where a number is expected.
pub enum NumberParam<'a> {
    Int(i64),
    Text(&'a str),
    /// A boolean, a float, a list...: refused.
    Other,
}

/// `rotations` request parameter: an integer 1 to 16, or its decimal string; absent: the server's default.
pub fn parse_rotations(value: Option<NumberParam>) -> Result<Option<Rotations>> {
    count_param(value, &Rotations::RANGE, Rotations::parse)
}

/// `refine` request parameter: an integer 0 to 8, or its decimal string; absent: the server's default.
pub fn parse_refine(value: Option<NumberParam>) -> Result<Option<RefinePasses>> {
    count_param(value, &RefinePasses::RANGE, RefinePasses::parse)
}

/// A count parameter, as an integer or its decimal string, checked by `parse` (the query-string form); any other
/// value is refused, naming the range of `count` it should be in.
fn count_param<T>(value: Option<NumberParam>, count: &Count, parse: impl Fn(&str) -> Result<T>) -> Result<Option<T>> {
    match value {
        None => Ok(None),
        Some(NumberParam::Int(n)) => parse(&n.to_string()).map(Some),
        Some(NumberParam::Text(s)) => parse(s).map(Some),
        Some(NumberParam::Other) => Err(Error::InvalidParameter {
            name: count.name,
            message: format!("expected an integer parameter from {} to {}", count.min, count.max),
        }),
    }
}

/// The pipeline's options for a KServe request: the model it addressed, the outputs its tensors need, and what
/// its parameters say.
pub fn request_options(
    model: String,
    wanted: &[OutputName],
    orient: Orient,
    rotations: Option<Rotations>,
    refine: Option<RefinePasses>,
) -> RequestOptions {
    let outputs = Outputs {
        normals: wanted.iter().any(|o| matches!(o, OutputName::Normals | OutputName::OrientConfidence)),
        sharp: wanted.iter().any(|o| matches!(o, OutputName::Sharp | OutputName::SharpProbability)),
    };
    RequestOptions { model, outputs, orient, rotations, refine }
}

pub fn predict_request(points: Vec<Point>, decode: Duration, options: RequestOptions) -> PredictRequest {
    PredictRequest { input: Input::Points { points, decode }, options }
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
                OutputName::OrientConfidence => {
                    TensorData::Fp32(prediction.orient_confidence.clone().ok_or_else(|| missing(o))?)
                }
            };
            Ok(OutputTensor { name: o, shape: o.shape(m), data })
        })
        .collect()
}

/// Timings and counts returned as response parameters.
pub fn response_parameters(p: &Prediction) -> Vec<(String, ParamValue)> {
    let counts = [("points", p.points.len()), ("patches", p.patches)];
    let counts = counts.into_iter().map(|(name, n)| (name.to_string(), ParamValue::Int(n as i64)));
    let stages = p.timings.stages().into_iter().map(|(stage, ms)| (format!("{stage}_ms"), ParamValue::Double(ms)));
    counts.chain(stages).collect()
}

pub enum ParamValue {
    Int(i64),
    Double(f64),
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
