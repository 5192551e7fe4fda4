//! /v1/models, /health, /ready, /metrics, /openapi.json, /docs.

mod common;

use common::*;
use serde_json::json;

#[test]
fn models_health_docs_and_metrics() {
    let server = Server::start(&[]);
    assert_eq!(server.get("/health").json()["status"], "ok");
    assert_eq!(server.get("/ready").json()["status"], "ready");

    let v = server.get("/v1/models").json();
    assert_eq!(v["provider"], "cpu");
    assert!(v["max_batch"].as_u64().unwrap() >= 1);
    let names: Vec<&str> = v["models"].as_array().unwrap().iter().map(|m| m["name"].as_str().unwrap()).collect();
    assert_eq!(names, ["dgcnn", "ga", "pca"]);
    for m in v["models"].as_array().unwrap() {
        if m["kind"] == "onnx" {
            assert_eq!(m["outputs"], json!(["normals", "sharp"]));
            assert!(m["patch_points"].as_u64().unwrap() >= m["k"].as_u64().unwrap());
            for net in m["networks"].as_array().unwrap() {
                assert_eq!(net["arch"], m["name"]);
                assert_eq!(net["provider"], "cpu");
                for key in ["tasks", "patch_points", "k", "version", "data", "metrics", "file"] {
                    assert!(net.get(key).is_some(), "{key} in {net}");
                }
            }
        } else {
            assert_eq!(m["name"], "pca");
            assert_eq!(m["k"], 16);
        }
    }

    let doc = server.get("/openapi.json").json();
    assert!(doc["openapi"].as_str().unwrap().starts_with("3."));
    for path in ["/v1/predict", "/v1/models", "/health", "/ready", "/metrics"] {
        assert!(doc["paths"].get(path).is_some(), "{path} documented");
    }
    let docs = server.get("/docs");
    assert_eq!(docs.status, 200);
    assert!(docs.text().contains("/openapi.json") && !docs.text().contains("https://"), "self-contained page");

    // Traffic, then the metrics that describe it.
    let pts = plane(20, [0.0, 0.0, 1.0]);
    for model in ["pca", "ga"] {
        assert_eq!(server.post_json("/v1/predict", &json!({"points": pts, "model": model})).status, 200);
    }
    server.post_json("/v1/predict", &json!({"points": []})).assert_error(422, "empty_cloud", "empty");
    let metrics = server.get("/metrics");
    assert!(metrics.header("content-type").unwrap().starts_with("text/plain"));
    let text = metrics.text();
    for needle in [
        "geoattn_requests_total{model=\"pca\",protocol=\"http\"} 1",
        // The refused empty cloud was a request for the default model too.
        "geoattn_requests_total{model=\"ga\",protocol=\"http\"} 2",
        "geoattn_errors_total{kind=\"empty_cloud\"} 1",
        "geoattn_points_total{model=\"ga\"} 400",
        "geoattn_points_total{model=\"pca\"} 400",
        "geoattn_patches_total{model=\"ga\"} 1",
        "geoattn_request_duration_seconds_count{model=\"ga\"} 1",
        // One network answers both outputs: one patch, one batch, on the model's one queue.
        "geoattn_queue_duration_seconds_count{queue=\"ga\"} 1",
        "geoattn_inference_duration_seconds_count{queue=\"ga\"} 1",
        "geoattn_batch_size_sum{queue=\"ga\"} 1",
        "geoattn_queue_depth{queue=\"ga\"}",
        "geoattn_execution_provider{provider=\"cpu\",queue=\"dgcnn\"} 1",
        "geoattn_stage_duration_seconds_count{stage=\"tiling\"} 1",
    ] {
        assert!(text.contains(needle), "{needle} missing in\n{text}");
    }
}
