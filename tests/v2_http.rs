//! KServe v2 HTTP details the Python client tests do not reach: the body limit and readiness routes.

mod common;

use common::Server;
use serde_json::json;

#[test]
fn body_limit_answers_413_with_the_limit() {
    let server = Server::start(&["--max-body-bytes", "2000"]);
    let data: Vec<f32> = (0..600).map(|i| i as f32 / 600.0).collect();
    let body = json!({"inputs": [{"name": "points", "shape": [200, 3], "datatype": "FP32", "data": data}]});
    let r = server.post_json("/v2/models/pca/infer", &body);
    assert_eq!(r.status, 413, "{}", r.text());
    assert!(r.json()["error"].as_str().unwrap().contains("2000"), "{}", r.text());

    let small = json!({"inputs": [{"name": "points", "shape": [1, 4, 3], "datatype": "FP32",
        "data": [[[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]]]}], "outputs": [{"name": "sharp"}]});
    let r = server.post_json("/v2/models/pca/versions/1/infer", &small);
    assert_eq!(r.status, 200, "{}", r.text());
    let out = &r.json()["outputs"][0];
    assert_eq!((out["name"].as_str(), out["shape"].clone()), (Some("sharp"), json!([4])));
    assert_eq!(server.post_json("/v2/models/pca/versions/2/infer", &small).status, 404);
}

#[test]
fn readiness_routes() {
    let server = Server::start(&[]);
    assert_eq!(server.get("/v2/health/live").status, 200);
    assert_eq!(server.get("/v2/health/ready").status, 200);
    assert_eq!(server.get("/v2/models/ga/ready").status, 200);
    assert_eq!(server.get("/v2/models/nope/ready").status, 404);
    assert_eq!(server.get("/v2/models/nope").status, 404);
    let meta = server.get("/v2/models/dgcnn").json();
    assert_eq!(meta["platform"], "onnxruntime_onnx");
    assert_eq!(server.get("/v2").json()["extensions"], json!(["binary_tensor_data"]));
}
