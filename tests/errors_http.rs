//! Bad input gets a 4xx that says what is wrong; overload, timeouts and cancelled requests behave.

mod common;

use std::time::Duration;

use common::*;
use serde_json::json;

#[test]
fn bad_inputs_name_the_problem() {
    let server = Server::start(&["--max-points", "5000", "--max-body-bytes", "200000"]);
    let ok = plane(10, [0.0, 0.0, 1.0]);

    server.post_json("/v1/predict", &json!({"points": []})).assert_error(422, "empty_cloud", "empty");
    server.post("/v1/predict?model=pca", "application/octet-stream", b"").assert_error(422, "empty_cloud", "empty");

    let mut nan = ok.clone();
    nan[7][1] = f32::NAN;
    server.post("/v1/predict?model=pca", "application/octet-stream", &raw_f32(&nan)).assert_error(
        422,
        "non_finite",
        "point 7",
    );
    server
        .post_json("/v1/predict", &json!({"points": [[0, 0, 0], [1, 1, 1], [1e39, 0, 0]], "model": "pca"}))
        .assert_error(422, "non_finite", "point 2");

    server.post_json("/v1/predict", &json!({"points": [[0, 0, 0], [1, 2]]})).assert_error(
        400,
        "wrong_shape",
        "point 1 has 2 coordinates",
    );
    server.post_json("/v1/predict", &json!({"points": [[0, 0, 0, 1]]})).assert_error(
        400,
        "wrong_shape",
        "point 0 has 4 coordinates",
    );
    server.post("/v1/predict", "application/json", b"{\"points\": [[0, 0, 0]").assert_error(
        400,
        "malformed_input",
        "JSON",
    );
    server.post_json("/v1/predict", &json!({"points": ok, "modle": "pca"})).assert_error(
        400,
        "malformed_input",
        "modle",
    );

    server.post_json("/v1/predict", &json!({"points": ok, "model": "resnet"})).assert_error(
        400,
        "unknown_model",
        "resnet",
    );
    let r = server.post_json("/v1/predict", &json!({"points": ok, "model": "resnet"}));
    let message = r.json()["error"]["message"].as_str().unwrap().to_string();
    assert!(message.contains("pca") && message.contains("ga"), "lists the available models: {message}");
    server.post_json("/v1/predict", &json!({"points": ok, "outputs": ["curvature"]})).assert_error(
        400,
        "unknown_output",
        "curvature",
    );
    server
        .post("/v1/predict?model=pca&outputs=normals,colour", "application/octet-stream", &raw_f32(&ok))
        .assert_error(400, "unknown_output", "colour");
    server.post_json("/v1/predict", &json!({"points": ok, "outputs": []})).assert_error(
        400,
        "invalid_parameter",
        "at least one",
    );
    server.post_json("/v1/predict", &json!({"points": ok, "orient": "outward-ish"})).assert_error(
        400,
        "malformed_input",
        "orient",
    );
    server.post_json("/v1/predict", &json!({"points": ok, "orient": {"viewpoint": [1, 2]}})).assert_error(
        400,
        "malformed_input",
        "three",
    );
    server.post("/v1/predict?orient=viewpoint:1,2", "application/octet-stream", &raw_f32(&ok)).assert_error(
        400,
        "invalid_parameter",
        "viewpoint",
    );

    server
        .post(
            "/v1/predict?model=pca",
            "application/x-ply",
            b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nend_header\n1\n2\n3\n",
        )
        .assert_error(400, "malformed_input", "PLY");
    server.post("/v1/predict?model=pca", "application/x-ply", b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nend_header\n1 2 3\n").assert_error(400, "malformed_input", "PLY");
    server.post("/v1/predict?model=pca", "application/x-ply", b"hello").assert_error(400, "malformed_input", "ply");
    server.post("/v1/predict?model=pca", "application/octet-stream", &[0u8; 14]).assert_error(
        400,
        "malformed_input",
        "12 bytes",
    );
    server.post("/v1/predict?model=pca", "text/plain", b"1 2 3\n4 five 6\n").assert_error(
        400,
        "malformed_input",
        "line 2",
    );
    server.post("/v1/predict", "image/png", b"\x89PNG").assert_error(415, "unsupported_media_type", "image/png");

    // The rotation count, in the query string or the JSON body, is checked before any work.
    for bad in ["0", "17", "-1", "2.5", "many", "99999999999999999999"] {
        server
            .post(&format!("/v1/predict?model=pca&rotations={bad}"), "application/octet-stream", &raw_f32(&ok))
            .assert_error(400, "invalid_parameter", "1 to 16");
    }
    for bad in [json!(0), json!(17), json!(-1), json!(2.5), json!(1e300)] {
        server.post_json("/v1/predict", &json!({"points": ok, "model": "pca", "rotations": bad})).assert_error(
            400,
            "invalid_parameter",
            "1 to 16",
        );
    }

    // So is the normal filter's pass count.
    for bad in ["9", "-1", "2.5", "many"] {
        server
            .post(&format!("/v1/predict?model=pca&refine={bad}"), "application/octet-stream", &raw_f32(&ok))
            .assert_error(400, "invalid_parameter", "0 to 8");
    }
    for bad in [json!(9), json!(-1), json!(2.5), json!(1e300)] {
        server.post_json("/v1/predict", &json!({"points": ok, "model": "pca", "refine": bad})).assert_error(
            400,
            "invalid_parameter",
            "0 to 8",
        );
    }

    // Limits: body bytes (413) and point count (413), each named with the limit.
    let big = plane(130, [0.0, 0.0, 1.0]); // 16900 points = 202800 bytes raw
    server.post("/v1/predict?model=pca", "application/octet-stream", &raw_f32(&big)).assert_error(
        413,
        "body_too_large",
        "200000",
    );
    let many = plane(75, [0.0, 0.0, 1.0]); // 5625 points, 67500 bytes
    server.post("/v1/predict?model=pca", "application/octet-stream", &raw_f32(&many)).assert_error(
        413,
        "too_many_points",
        "5000",
    );
    let line: Vec<[u32; 3]> = (0..5001).map(|i| [i, 0, 0]).collect(); // a compact JSON body under the byte limit
    server.post_json("/v1/predict", &json!({"points": line, "model": "pca"})).assert_error(
        413,
        "too_many_points",
        "5000",
    );

    // After all that the server still serves.
    let r = server.post_json("/v1/predict", &json!({"points": ok, "model": "pca"}));
    assert_eq!(r.status, 200, "{}", r.text());

    // Every refusal was counted by kind.
    let metrics = server.get("/metrics").text();
    for kind in [
        "empty_cloud",
        "non_finite",
        "wrong_shape",
        "malformed_input",
        "unknown_model",
        "unknown_output",
        "unsupported_media_type",
        "body_too_large",
        "too_many_points",
    ] {
        assert!(metrics.contains(&format!("geoattn_errors_total{{kind=\"{kind}\"}}")), "{kind} counted");
    }
}

#[test]
fn full_queue_is_refused_with_429() {
    let server = std::sync::Arc::new(Server::start(&["--queue-capacity", "1", "--max-batch", "1"]));
    // Hundreds of patches keep the dgcnn queue full for seconds.
    let big = plane(400, [0.0, 0.0, 1.0]);
    let s = server.clone();
    let body = json!({"points": big, "model": "dgcnn", "outputs": ["sharp"]});
    let first = std::thread::spawn(move || s.post_json("/v1/predict", &body));
    wait_for_a_batch(&server, "dgcnn"); // the rest of its patches now wait in the one-patch queue
    let r = server.post_json(
        "/v1/predict",
        &json!({"points": plane(10, [0.0, 0.0, 1.0]), "model": "dgcnn", "outputs": ["sharp"]}),
    );
    r.assert_error(429, "overloaded", "dgcnn");
    // Other models are unaffected, and the admitted request completes.
    assert_eq!(
        server.post_json("/v1/predict", &json!({"points": plane(10, [0.0, 0.0, 1.0]), "model": "pca"})).status,
        200
    );
    assert_eq!(first.join().unwrap().status, 200);
}

#[test]
fn timed_out_requests_are_withdrawn_from_the_queue() {
    use geoattn::geometry::{knn::KnnIndex, tiling};
    let server = Server::start(&["--request-timeout-s", "3"]);
    let big = plane(500, [0.0, 0.0, 1.0]); // ~160 patches: more than 3 seconds of work on CPU
    let models = server.get("/v1/models").json();
    let ga = models["models"].as_array().unwrap().iter().find(|m| m["name"] == "ga").unwrap();
    let patch_points = ga["patch_points"].as_u64().unwrap() as usize;
    let patches = tiling::tile(&big, &KnnIndex::new(&big), tiling::TilingParams::new(patch_points)).patches.len();
    let r = server.post_json("/v1/predict", &json!({"points": big, "model": "ga", "outputs": ["normals"]}));
    r.assert_error(504, "timeout", "3s");
    // Every patch is either run or, once its request has gone, discarded unrun; some must be discarded.
    let metric = |text: &str, name: &str| -> usize {
        text.lines()
            .find(|l| l.starts_with(name))
            .and_then(|l| l.rsplit(' ').next())
            .map_or(0, |v| v.parse::<f64>().unwrap() as usize)
    };
    let deadline = std::time::Instant::now() + Duration::from_secs(60);
    loop {
        let text = server.get("/metrics").text();
        let dropped = metric(&text, "geoattn_patches_dropped_total{queue=\"ga\"}");
        let ran = metric(&text, "geoattn_batch_size_sum{queue=\"ga\"}");
        if dropped + ran == patches {
            assert!(dropped > 0 && ran < patches, "{ran} of {patches} patches ran after the timeout");
            break;
        }
        assert!(std::time::Instant::now() < deadline, "{dropped} dropped + {ran} ran != {patches} patches:\n{text}");
        std::thread::sleep(Duration::from_millis(100));
    }
}

#[test]
fn missing_onnx_runtime_says_how_to_install_it() {
    let out = std::process::Command::new(bin())
        .args(["serve", "--http-addr", "127.0.0.1:0"])
        .env("ORT_DYLIB_PATH", "/nonexistent/libonnxruntime.so")
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("scripts/setup-ort.sh") && stderr.contains("ORT_DYLIB_PATH"), "{stderr}");
    assert!(out.stdout.is_empty(), "exits before listening");
}

#[test]
fn disconnected_clients_are_withdrawn_from_the_queue() {
    use std::io::Write;
    let server = Server::start(&[]);
    let big = plane(400, [0.0, 0.0, 1.0]); // ~230 patches
    let body = serde_json::to_vec(&json!({"points": big, "model": "dgcnn", "outputs": ["sharp"]})).unwrap();
    let mut s = std::net::TcpStream::connect(server.addr).unwrap();
    write!(
        s,
        "POST /v1/predict HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: {}\r\n\r\n",
        body.len()
    )
    .unwrap();
    s.write_all(&body).unwrap();
    wait_for_a_batch(&server, "dgcnn");
    drop(s); // the client gives up, hundreds of patches before the end
    let deadline = std::time::Instant::now() + Duration::from_secs(30);
    loop {
        let metrics = server.get("/metrics").text();
        if metrics.lines().any(|l| l.starts_with("geoattn_patches_dropped_total{queue=\"dgcnn\"}")) {
            break;
        }
        assert!(std::time::Instant::now() < deadline, "no dropped patches counted:\n{metrics}");
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// Until `queue` has run a batch: a large request is then inside the queue, with most of its patches to go.
fn wait_for_a_batch(server: &Server, queue: &str) {
    let needle = format!("geoattn_batch_size_count{{queue=\"{queue}\"}}");
    let deadline = std::time::Instant::now() + Duration::from_secs(60);
    while !server.get("/metrics").text().lines().any(|l| l.starts_with(&needle)) {
        assert!(std::time::Instant::now() < deadline, "no {queue} batch ran");
        std::thread::sleep(Duration::from_millis(20));
    }
}
