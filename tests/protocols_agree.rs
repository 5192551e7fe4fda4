//! One cloud over every protocol the real binary speaks (HTTP JSON, geoattn.v1 gRPC, KServe v2 over HTTP and
//! gRPC): the same normals and confidences.

mod common;

use common::Server;
use common::grpc::*;
use geoattn::api::grpc::proto::geoattn::v1 as pb;
use geoattn::api::grpc::proto::inference as kpb;

/// The normals of one cloud, asked with `orient=consistent` over every protocol the server speaks: HTTP JSON,
/// geoattn.v1 gRPC, KServe v2 over HTTP and over gRPC.
async fn consistent_normals_by_protocol(
    server: &Server,
    cloud: &[Point],
    model: &str,
) -> Vec<(&'static str, Vec<Point>, Vec<f32>)> {
    use kpb::grpc_inference_service_client::GrpcInferenceServiceClient;
    use kpb::model_infer_request::{InferInputTensor, InferRequestedOutputTensor};
    let outputs = ["normals", "sharp"];
    let tensors = ["normals", "sharp", "orient_confidence"];

    let http = server.post_json(
        "/v1/predict",
        &serde_json::json!({"points": cloud, "model": model, "outputs": outputs, "orient": "consistent"}),
    );
    assert_eq!(http.status, 200, "{}", http.text());

    let mut c = client(server).await;
    let grpc = c
        .predict(pb::PredictRequest {
            outputs: outputs.map(String::from).to_vec(),
            orient: pb::Orientation::Consistent as i32,
            ..request(cloud, model)
        })
        .await
        .expect("geoattn.v1 predict")
        .into_inner();

    let flat: Vec<f32> = cloud.iter().flatten().copied().collect();
    let v2 = server.post_json(
        &format!("/v2/models/{model}/infer"),
        &serde_json::json!({
            "inputs": [{"name": "points", "shape": [cloud.len(), 3], "datatype": "FP32", "data": flat}],
            "outputs": tensors.map(|name| serde_json::json!({"name": name})),
            "parameters": {"orient": "consistent"},
        }),
    );
    assert_eq!(v2.status, 200, "{}", v2.text());
    let v2_json = v2.json();
    let v2_normals = v2_json["outputs"].as_array().unwrap().iter().find(|o| o["name"] == "normals").expect("normals");
    let v2_flat = common::f32s_of(v2_normals, "data");
    let v2_confidence = v2_json["outputs"].as_array().unwrap().iter().find(|o| o["name"] == "orient_confidence");
    let v2_confidence = common::f32s_of(v2_confidence.expect("orient_confidence"), "data");

    let mut k = GrpcInferenceServiceClient::connect(format!("http://{}", server.grpc_addr)).await.unwrap();
    let parameter = kpb::InferParameter {
        parameter_choice: Some(kpb::infer_parameter::ParameterChoice::StringParam("consistent".into())),
    };
    let kserve = k
        .model_infer(kpb::ModelInferRequest {
            model_name: model.into(),
            inputs: vec![InferInputTensor {
                name: "points".into(),
                datatype: "FP32".into(),
                shape: vec![cloud.len() as i64, 3],
                ..Default::default()
            }],
            outputs: tensors
                .iter()
                .map(|&name| InferRequestedOutputTensor { name: name.into(), ..Default::default() })
                .collect(),
            raw_input_contents: vec![le_bytes(cloud)],
            parameters: [("orient".to_string(), parameter)].into(),
            ..Default::default()
        })
        .await
        .expect("KServe ModelInfer")
        .into_inner();
    let raw = |name: &str| &kserve.raw_output_contents[kserve.outputs.iter().position(|o| o.name == name).unwrap()];
    let floats = |bytes: &[u8]| bytes.chunks_exact(4).map(|b| f32::from_le_bytes(b.try_into().unwrap())).collect();

    let triples = |v: Vec<f32>| v.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect::<Vec<Point>>();
    let http = http.json();
    vec![
        ("HTTP /v1/predict", common::normals_of(&http), common::f32s_of(&http, "orient_confidence")),
        ("gRPC geoattn.v1", normals(&grpc), grpc.orient_confidence.clone()),
        ("KServe v2 HTTP", triples(v2_flat), v2_confidence),
        ("KServe v2 gRPC", points_of_le_bytes(raw("normals")), floats(raw("orient_confidence"))),
    ]
}

#[tokio::test(flavor = "multi_thread")]
async fn consistent_orientation_is_the_same_over_every_protocol() {
    let server = Server::start(&[]);
    let cloud = common::cube(24);
    for model in ["pca", "dgcnn"] {
        let answers = consistent_normals_by_protocol(&server, &cloud, model).await;
        let (first, reference, confidence) = &answers[0];
        assert_eq!(reference.len(), cloud.len());
        assert_eq!(confidence.len(), cloud.len());
        // Not vacuous: the answer points out of the cube on (nearly) every point, and says it is sure of most.
        let outward = reference.iter().zip(&cloud).filter(|(n, p)| dot(**n, p.map(|c| c - 0.5)) > 0.0).count();
        assert!(outward as f64 >= 0.95 * cloud.len() as f64, "{model}: {outward} of {} outward", cloud.len());
        let sure = confidence.iter().filter(|&&c| c >= 0.5).count();
        assert!(sure as f64 >= 0.9 * cloud.len() as f64, "{model}: {sure} of {} with confidence", cloud.len());
        for (name, normals, c) in &answers[1..] {
            assert!(normals == reference, "{model}: {name} differs from {first}");
            assert!(c == confidence, "{model}: {name}'s orient_confidence differs from {first}'s");
        }
    }
}
