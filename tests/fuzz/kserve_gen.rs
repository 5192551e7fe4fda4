//! KServe v2 requests: HTTP JSON (with and without the binary tensor extension) and gRPC
//! `ModelInferRequest` messages, with shapes near overflow, byte counts that lie and more raw contents than
//! inputs.

use geoattn::api::grpc::proto::inference as pb;
use prost::Message as _;

use super::json_gen;
use super::rng::{EDGE_COUNTS, Rng};

/// A shape entry: small, negative, or large enough that products wrap.
fn dim(rng: &mut Rng) -> i64 {
    match rng.below(40) {
        0..=2 => rng.pick(EDGE_COUNTS) as i64,
        3 => -(rng.below(3) as i64) - 1,
        4 => i64::MIN,
        _ => rng.below(30) as i64,
    }
}

fn shape(rng: &mut Rng) -> Vec<i64> {
    match rng.below(20) {
        0 => (0..rng.below(5)).map(|_| dim(rng)).collect(),
        1 => vec![1, dim(rng), 3],
        _ => vec![dim(rng), if rng.chance(95) { 3 } else { dim(rng) }],
    }
}

fn f32_bytes(rng: &mut Rng, values: usize) -> Vec<u8> {
    let mut out: Vec<u8> = (0..values).flat_map(|_| (rng.float() as f32).to_le_bytes()).collect();
    if rng.chance(3) {
        out.truncate(out.len().saturating_sub(1 + rng.below(3)));
    }
    out
}

/// The values a shape asks for when that is few, a handful otherwise.
fn value_count(rng: &mut Rng, shape: &[i64]) -> usize {
    let declared = shape.iter().try_fold(1u64, |acc, &d| u64::try_from(d).ok().and_then(|d| acc.checked_mul(d)));
    match declared {
        Some(n) if n <= 3000 && rng.chance(95) => n as usize,
        _ => rng.below(30),
    }
}

/// The body and the `Inference-Header-Content-Length` value of a `/v2/models/{m}/infer` request.
pub fn http(rng: &mut Rng) -> (Vec<u8>, Option<Vec<u8>>) {
    let shape = shape(rng);
    let values = value_count(rng, &shape);
    let binary = rng.chance(50);
    let datatype = if rng.chance(97) { "\"FP32\"" } else { rng.pick(&["\"FP64\"", "\"INT32\"", "3", "\"\""]) };
    let name = if rng.chance(97) { "\"points\"".to_string() } else { json_gen::string(rng) };
    let shape_text: Vec<String> = shape.iter().map(i64::to_string).collect();
    let blob = f32_bytes(rng, values);
    let mut input = format!("\"name\": {name}, \"datatype\": {datatype}, \"shape\": [{}]", shape_text.join(","));
    if binary {
        let size = if rng.chance(95) { blob.len().to_string() } else { json_gen::number(rng) };
        input += &format!(", \"parameters\": {{\"binary_data_size\": {size}}}");
    } else {
        let data: Vec<String> = (0..values).map(|_| json_gen::number(rng)).collect();
        input += &match rng.below(30) {
            0 => format!(", \"data\": {}", json_gen::value(rng, 4)),
            1 => format!(", \"data\": {}", json_gen::deep(rng)),
            2..=14 => {
                // Nested row-major, as Triton's clients send it.
                let rows: Vec<String> = data.chunks(3).map(|c| format!("[{}]", c.join(","))).collect();
                format!(", \"data\": [{}]", rows.join(","))
            }
            _ => format!(", \"data\": [{}]", data.join(",")),
        };
    }
    let inputs: Vec<String> =
        (0..if rng.chance(97) { 1 } else { rng.below(3) * 2 }).map(|_| format!("{{{input}}}")).collect();
    let mut header = format!("{{\"inputs\": [{}]", inputs.join(","));
    if rng.chance(30) {
        header += ", \"outputs\": [{\"name\": \"normals\", \"parameters\": {\"binary_data\": true}}]";
    }
    if rng.chance(5) {
        header += &format!(", \"parameters\": {}", json_gen::value(rng, 2));
    }
    if rng.chance(10) {
        header += &format!(", \"id\": {}", json_gen::value(rng, 1));
    }
    header += "}";
    let mut body = header.into_bytes();
    let json_len = body.len();
    if binary {
        body.extend_from_slice(&blob);
        if rng.chance(3) {
            let n = 1 + rng.below(8);
            body.extend(rng.bytes(n));
        }
    }
    let length = match rng.below(40) {
        _ if !binary && rng.chance(50) => None,
        0 => Some(rng.pick(&["-1", "abc", "18446744073709551615", " 12 ", ""]).to_string()),
        1 => Some(rng.below(body.len() + 8).to_string()),
        _ => Some(json_len.to_string()),
    };
    (body, length.map(String::into_bytes))
}

/// An encoded `ModelInferRequest`, as the gRPC server receives it.
pub fn grpc(rng: &mut Rng) -> Vec<u8> {
    let inputs: Vec<_> = (0..if rng.chance(95) { 1 } else { rng.below(4) })
        .map(|_| {
            let shape = shape(rng);
            let values = value_count(rng, &shape);
            let contents = rng.chance(40).then(|| pb::InferTensorContents {
                fp32_contents: (0..values).map(|_| rng.float() as f32).collect(),
                ..Default::default()
            });
            pb::model_infer_request::InferInputTensor {
                name: if rng.chance(97) { "points".into() } else { "normals".into() },
                datatype: if rng.chance(97) { "FP32".into() } else { "INT64".into() },
                shape,
                parameters: Default::default(),
                contents,
            }
        })
        .collect();
    let raw_count = if rng.chance(90) { inputs.len().min(1) } else { rng.below(4) };
    let raw_input_contents = (0..raw_count)
        .map(|_| {
            let n = inputs.first().map_or(3, |i| value_count(rng, &i.shape));
            f32_bytes(rng, n)
        })
        .collect();
    let request = pb::ModelInferRequest { model_name: "pca".into(), inputs, raw_input_contents, ..Default::default() };
    let mut bytes = request.encode_to_vec();
    if rng.chance(3) {
        // Empty repeated fields, 2 bytes each: inputs, outputs, parameter entries or raw contents.
        let tag = rng.pick(&[0x2au8, 0x32, 0x22, 0x3a]);
        let n = rng.pick(&[100usize, 4000, 4097, 50_000]);
        bytes.extend([tag, 0].repeat(n));
    }
    bytes
}
