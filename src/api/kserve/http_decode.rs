//! Decoding a KServe v2 HTTP inference request: the JSON header, then the binary tensor data that follows
//! it. Pure over bytes (no async, no server state) so that the fuzz tests drive the exact code the route
//! runs.

use serde::Deserialize;
use serde_json::{Map, Value};

use super::{self as kserve, INPUT_NAME};
use crate::api::bounded_json as bounded;
use crate::error::{Error, Result};
use crate::geometry::Point;

/// The request header. Every field a client can make long is read into a bounded or flat form: a
/// `serde_json::Value` costs 30 to 40 heap bytes per one-digit number, so a body of numbers decoded into one
/// would take about forty times its size.
#[derive(Deserialize)]
pub struct InferRequest {
    #[serde(default)]
    pub(crate) id: Option<String>,
    #[serde(default, deserialize_with = "bounded::parameters")]
    pub(crate) parameters: Map<String, Value>,
    #[serde(deserialize_with = "bounded::list")]
    pub(crate) inputs: Vec<InputTensor>,
    #[serde(default, deserialize_with = "bounded::list")]
    pub(crate) outputs: Vec<RequestedOutput>,
}

#[derive(Deserialize)]
pub struct InputTensor {
    name: String,
    #[serde(deserialize_with = "bounded::list")]
    shape: Vec<i64>,
    datatype: String,
    #[serde(default, deserialize_with = "bounded::parameters")]
    parameters: Map<String, Value>,
    #[serde(default)]
    data: Option<bounded::FlatNumbers>,
}

#[derive(Deserialize)]
pub struct RequestedOutput {
    pub(crate) name: String,
    #[serde(default, deserialize_with = "bounded::parameters")]
    pub(crate) parameters: Map<String, Value>,
}

fn bad(message: impl Into<String>) -> Error {
    Error::InvalidParameter { name: "inputs", message: message.into() }
}

/// The length of the JSON header: the `Inference-Header-Content-Length` value, or the whole body without one.
pub fn header_length(value: Option<&[u8]>, body_len: usize) -> Result<usize> {
    let Some(value) = value else { return Ok(body_len) };
    let n: usize = std::str::from_utf8(value)
        .ok()
        .and_then(|v| v.trim().parse().ok())
        .ok_or_else(|| bad("Inference-Header-Content-Length is not a number"))?;
    if n > body_len {
        return Err(bad(format!("Inference-Header-Content-Length is {n} but the body has only {body_len} bytes")));
    }
    Ok(n)
}

/// The request and its points, from a body whose first `header_len` bytes are the JSON header.
pub fn decode(body: &[u8], header_len: usize) -> Result<(InferRequest, Vec<Point>)> {
    let (json, mut binary) = body.split_at(header_len.min(body.len()));
    let mut request: InferRequest =
        serde_json::from_slice(json).map_err(|e| Error::malformed("JSON", format!("inference request: {e}")))?;
    if request.inputs.len() != 1 {
        return Err(bad(format!("expected one input tensor `{INPUT_NAME}`, got {}", request.inputs.len())));
    }
    let input = &mut request.inputs[0];
    let values = match input.parameters.get("binary_data_size") {
        Some(_) if input.data.is_some() => {
            return Err(bad("input carries both `data` and `binary_data_size`; send its values one way"));
        }
        Some(size) => {
            let size = size.as_u64().ok_or_else(|| bad("`binary_data_size` must be a number"))?;
            let size = usize::try_from(size).ok().filter(|&s| s <= binary.len()).ok_or_else(|| {
                bad(format!(
                    "input `{}` declares {size} binary bytes but only {} follow the JSON header",
                    crate::error::clip(&input.name),
                    binary.len()
                ))
            })?;
            let (mine, rest) = binary.split_at(size);
            binary = rest;
            kserve::f32_from_le(mine)?
        }
        None => input.data.take().ok_or_else(|| bad("input has no `data`"))?.0,
    };
    if !binary.is_empty() {
        return Err(bad(format!("{} bytes after the binary inputs belong to no input", binary.len())));
    }
    let points = kserve::points_from_tensor(&input.name, &input.datatype, &input.shape, values)?;
    Ok((request, points))
}
