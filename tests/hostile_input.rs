//! What a hostile client sends, against the real binary: PLY headers that declare more than the body holds,
//! KServe shapes whose product wraps, protobuf that does not decode, and model names made up to inflate
//! `/metrics`. Each gets a clear 4xx / INVALID_ARGUMENT and bounded work.

mod common;

use std::time::{Duration, Instant};

use common::*;
use futures::StreamExt as _;
use geoattn::api::grpc::proto::geoattn::v1 as pb;
use geoattn::api::grpc::proto::inference as kpb;
use kpb::grpc_inference_service_client::GrpcInferenceServiceClient;
use kpb::model_infer_request::InferInputTensor;
use serde_json::json;
use tonic::Code;
use tonic::transport::Channel;

/// 6148914691236517207 * 3 wraps to 5 in 64-bit arithmetic: five values would "match" the shape.
const WRAPPING_M: i64 = 6148914691236517207;

/// A KServe v2 binary request to `pca`: the JSON `header`, then `values` as little-endian f32.
fn post_kserve_binary(server: &Server, header: &serde_json::Value, values: &[f32]) -> Reply {
    let header = serde_json::to_vec(header).unwrap();
    let len = header.len().to_string();
    let body: Vec<u8> = header.into_iter().chain(values.iter().flat_map(|v| v.to_le_bytes())).collect();
    server.request(
        "POST",
        "/v2/models/pca/infer",
        &[("Content-Type", "application/octet-stream"), ("Inference-Header-Content-Length", &len)],
        &body,
    )
}

#[test]
fn ply_counts_the_body_cannot_hold_are_refused_at_once() {
    let server = Server::start(&[]);
    let xyz = "property float x\nproperty float y\nproperty float z\n";
    // A property-less element with a huge count before the vertices: nothing to read, so nothing to loop over.
    let empty = format!(
        "ply\nformat ascii 1.0\nelement junk {}\nelement vertex 3\n{xyz}end_header\n0 0 0\n1 0 0\n0 1 0\n",
        u64::MAX
    );
    let t = Instant::now();
    let r = server.post("/v1/predict?model=pca", "application/x-ply", empty.as_bytes());
    assert_eq!(r.status, 200, "{}", r.text());
    assert!(t.elapsed() < Duration::from_secs(30), "took {:?}", t.elapsed());

    let lying = format!(
        "ply\nformat binary_little_endian 1.0\nelement face {}\nproperty uchar a\nelement vertex 1\n{xyz}end_header\n",
        1u64 << 62
    );
    server.post("/v1/predict?model=pca", "application/x-ply", lying.as_bytes()).assert_error(
        400,
        "malformed_input",
        "body can hold",
    );
    assert_eq!(server.get("/health").status, 200, "the server still answers");
}

#[tokio::test(flavor = "multi_thread")]
async fn kserve_shapes_whose_product_wraps_are_invalid_over_every_protocol() {
    let server = Server::start(&[]);
    let five = [0.0f32, 1.0, 2.0, 3.0, 4.0];

    let body = json!({"inputs": [{"name": "points", "shape": [WRAPPING_M, 3], "datatype": "FP32", "data": five}]});
    let r = server.post_json("/v2/models/pca/infer", &body);
    assert_eq!(r.status, 400, "HTTP JSON: {}", r.text());
    assert!(r.json()["error"].as_str().unwrap().contains("shape"), "{}", r.text());

    let header = json!({"inputs": [{"name": "points", "shape": [WRAPPING_M, 3],
        "datatype": "FP32", "parameters": {"binary_data_size": 20}}]});
    let r = post_kserve_binary(&server, &header, &five);
    assert_eq!(r.status, 400, "HTTP binary: {}", r.text());

    let mut c = GrpcInferenceServiceClient::connect(format!("http://{}", server.grpc_addr)).await.unwrap();
    let request = |shape: Vec<i64>, raw: Vec<Vec<u8>>| kpb::ModelInferRequest {
        model_name: "pca".into(),
        inputs: vec![InferInputTensor { name: "points".into(), datatype: "FP32".into(), shape, ..Default::default() }],
        raw_input_contents: raw,
        ..Default::default()
    };
    let raw = five.iter().flat_map(|v| v.to_le_bytes()).collect::<Vec<u8>>();
    let e = c.model_infer(request(vec![WRAPPING_M, 3], vec![raw.clone()])).await.unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument, "gRPC: {e:?}");

    // More raw contents than inputs: the extra one belongs to nothing.
    let square = raw_f32(&plane(4, [0.0, 0.0, 1.0]));
    let ok = c.model_infer(request(vec![16, 3], vec![square.clone()])).await;
    assert!(ok.is_ok(), "{ok:?}");
    let e = c.model_infer(request(vec![16, 3], vec![square.clone(), square])).await.unwrap_err();
    assert!(e.code() == Code::InvalidArgument && e.message().contains("raw_input_contents"), "{e:?}");
}

/// Sends bytes as they are, so that the server gets protobuf no generated client would write.
#[derive(Clone, Copy)]
struct RawCodec;

struct RawEncoder;
struct RawDecoder;

impl tonic::codec::Codec for RawCodec {
    type Encode = Vec<u8>;
    type Decode = Vec<u8>;
    type Encoder = RawEncoder;
    type Decoder = RawDecoder;

    fn encoder(&mut self) -> RawEncoder {
        RawEncoder
    }

    fn decoder(&mut self) -> RawDecoder {
        RawDecoder
    }
}

impl tonic::codec::Encoder for RawEncoder {
    type Item = Vec<u8>;
    type Error = tonic::Status;

    fn encode(&mut self, item: Vec<u8>, dst: &mut tonic::codec::EncodeBuf<'_>) -> Result<(), tonic::Status> {
        prost::bytes::BufMut::put_slice(dst, &item);
        Ok(())
    }
}

impl tonic::codec::Decoder for RawDecoder {
    type Item = Vec<u8>;
    type Error = tonic::Status;

    fn decode(&mut self, src: &mut tonic::codec::DecodeBuf<'_>) -> Result<Option<Vec<u8>>, tonic::Status> {
        use prost::bytes::Buf as _;
        Ok(Some(src.copy_to_bytes(src.remaining()).to_vec()))
    }
}

/// Not a protobuf message: an unfinished varint.
const GARBAGE: [u8; 8] = [0xff; 8];

#[tokio::test(flavor = "multi_thread")]
async fn undecodable_protobuf_is_invalid_argument() {
    let server = Server::start(&[]);
    let channel = Channel::from_shared(format!("http://{}", server.grpc_addr)).unwrap().connect().await.unwrap();
    let mut grpc = tonic::client::Grpc::new(channel);
    for method in ["/inference.GRPCInferenceService/ModelInfer", "/geoattn.v1.PointCloudService/Predict"] {
        grpc.ready().await.unwrap();
        let path = method.parse().unwrap();
        let e = grpc.unary(tonic::Request::new(GARBAGE.to_vec()), path, RawCodec).await.unwrap_err();
        assert_eq!(e.code(), Code::InvalidArgument, "{method}: {e:?}");
        assert!(e.message().contains("decode"), "{method}: {}", e.message());
    }
    for method in ["/inference.GRPCInferenceService/ModelStreamInfer", "/geoattn.v1.PointCloudService/PredictStream"] {
        grpc.ready().await.unwrap();
        let path = method.parse().unwrap();
        let frames = futures::stream::iter([GARBAGE.to_vec()]);
        let mut answers = grpc.streaming(tonic::Request::new(frames), path, RawCodec).await.unwrap().into_inner();
        let e = loop {
            match answers.next().await {
                Some(Err(e)) => break e,
                Some(Ok(_)) => continue,
                None => panic!("{method}: the stream ended without an error"),
            }
        };
        assert_eq!(e.code(), Code::InvalidArgument, "{method}: {e:?}");
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn made_up_model_names_neither_become_labels_nor_come_back_whole() {
    let server = Server::start(&[]);
    let name = |c: char| c.to_string().repeat(100_000);
    for c in ['a', 'b'] {
        let body = json!({"points": plane(5, [0.0, 0.0, 1.0]), "model": name(c)});
        let r = server.post_json("/v1/predict", &body);
        r.assert_error(400, "unknown_model", &c.to_string().repeat(64));
        assert!(r.body.len() < 1000, "the error echoes {} bytes", r.body.len());
    }
    let r = server.post("/v1/predict?model=", "application/octet-stream", &raw_f32(&plane(5, [0.0, 0.0, 1.0])));
    assert_eq!(r.status, 400, "{}", r.text());

    let mut c = geoattn::api::grpc::proto::geoattn::v1::point_cloud_service_client::PointCloudServiceClient::connect(
        format!("http://{}", server.grpc_addr),
    )
    .await
    .unwrap();
    let request = pb::PredictRequest {
        points_f32le: raw_f32(&plane(5, [0.0, 0.0, 1.0])),
        model: name('c'),
        ..Default::default()
    };
    let e = c.predict(request).await.unwrap_err();
    assert!(e.code() == Code::NotFound && e.message().len() < 1000, "{} bytes", e.message().len());

    let metrics = server.get("/metrics").text();
    assert!(metrics.len() < 100_000, "/metrics is {} bytes", metrics.len());
    assert!(!metrics.contains("aaaa") && !metrics.contains("cccc"), "a client's name became a label");
    let unknown: Vec<&str> = metrics
        .lines()
        .filter(|l| l.starts_with("geoattn_requests_total") && l.contains("model=\"unknown\""))
        .collect();
    assert!(unknown.iter().any(|l| l.contains("protocol=\"http\"") && l.ends_with(" 3")), "{unknown:?}");
    assert!(unknown.iter().any(|l| l.contains("protocol=\"grpc\"") && l.ends_with(" 1")), "{unknown:?}");
}

#[tokio::test(flavor = "multi_thread")]
async fn grpc_messages_over_the_limits_answer_from_the_error_table() {
    let server = Server::start(&["--max-points", "1000", "--grpc-max-message-bytes", "65536"]);
    let mut c =
        pb::point_cloud_service_client::PointCloudServiceClient::connect(format!("http://{}", server.grpc_addr))
            .await
            .unwrap()
            .max_encoding_message_size(1 << 20);
    let predict =
        |floats: usize| pb::PredictRequest { model: "pca".into(), points: vec![0.5; floats], ..Default::default() };
    // Over the message limit: tonic's OUT_OF_RANGE becomes the table's body_too_large, as HTTP's 413.
    let e = c.predict(predict(3 * 6000)).await.unwrap_err();
    assert_eq!(e.code(), Code::ResourceExhausted, "{e:?}");
    assert_eq!(e.metadata().get("geoattn-error-kind").unwrap(), "body_too_large", "{e:?}");
    // Within it but over --max-points: refused before the floats become points.
    let e = c.predict(predict(3 * 1001)).await.unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument, "{e:?}");
    assert_eq!(e.metadata().get("geoattn-error-kind").unwrap(), "too_many_points", "{e:?}");
    let metrics = server.get("/metrics").text();
    assert!(metrics.contains("geoattn_errors_total{kind=\"body_too_large\"} 1"), "{metrics}");
}

#[test]
fn kserve_parameters_of_the_wrong_kind_are_refused_not_ignored() {
    let server = Server::start(&[]);
    let square: Vec<f32> = plane(4, [0.0, 0.0, 1.0]).into_iter().flatten().collect();
    let body = json!({"inputs": [{"name": "points", "shape": [16, 3], "datatype": "FP32", "data": square}],
                      "parameters": {"orient": 1}});
    let r = server.post_json("/v2/models/pca/infer", &body);
    assert_eq!(r.status, 400, "{}", r.text());
    assert!(r.json()["error"].as_str().unwrap().contains("orient"), "{}", r.text());

    // Values sent twice, as JSON `data` and as binary bytes: which one is meant is not ours to guess.
    let header = json!({"inputs": [{"name": "points", "shape": [16, 3], "datatype": "FP32",
        "data": square, "parameters": {"binary_data_size": 192}}]});
    let r = post_kserve_binary(&server, &header, &square);
    assert_eq!(r.status, 400, "{}", r.text());
    assert!(r.json()["error"].as_str().unwrap().contains("both"), "{}", r.text());
}
