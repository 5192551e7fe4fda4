//! `--api-key` / `--api-key-file` over HTTP and gRPC (probes and metrics stay open), and CORS (off unless
//! `--cors-origin` names an origin).

mod common;

use common::*;
use geoattn::api::grpc::proto::geoattn::v1 as pb;
use geoattn::api::grpc::proto::inference as kpb;
use serde_json::json;
use tonic::Code;
use tonic::transport::Channel;

const KEY: &str = "k3y-for-tests";

fn bearer(key: &str) -> String {
    format!("Bearer {key}")
}

#[test]
fn http_routes_need_the_key_and_probes_do_not() {
    let server = Server::start(&["--api-key", KEY]);
    let cloud = raw_f32(&plane(5, [0.0, 0.0, 1.0]));
    let predict = |auth: Option<&str>| {
        let mut headers = vec![("Content-Type", "application/octet-stream")];
        if let Some(a) = auth {
            headers.push(("Authorization", a));
        }
        server.request("POST", "/v1/predict?model=pca", &headers, &cloud)
    };
    let r = predict(None);
    r.assert_error(401, "unauthorized", "Bearer");
    assert_eq!(r.header("www-authenticate"), Some("Bearer"));
    predict(Some(&bearer("k3y-for-test"))).assert_error(401, "unauthorized", "Bearer");
    predict(Some(KEY)).assert_error(401, "unauthorized", "Bearer");
    let r = predict(Some(&bearer(KEY)));
    assert_eq!(r.status, 200, "{}", r.text());

    let v2 = json!({"inputs": [{"name": "points", "shape": [25, 3], "datatype": "FP32", "data": plane(5, [0.0, 0.0, 1.0])}]});
    let v2 = serde_json::to_vec(&v2).unwrap();
    let r = server.request("POST", "/v2/models/pca/infer", &[("Content-Type", "application/json")], &v2);
    r.assert_error(401, "unauthorized", "Bearer");
    let auth = bearer(KEY);
    let r = server.request("POST", "/v2/models/pca/infer", &[("Authorization", &auth)], &v2);
    assert_eq!(r.status, 200, "{}", r.text());
    for closed in ["/v1/models", "/v2/models/pca", "/v2"] {
        assert_eq!(server.get(closed).status, 401, "{closed}");
    }
    for open in ["/health", "/ready", "/metrics", "/v2/health/live", "/v2/health/ready", "/openapi.json"] {
        assert_eq!(server.get(open).status, 200, "{open}");
    }
    // Refusals are counted: 3 predictions, 1 inference, 3 listings.
    let metrics = server.get("/metrics").text();
    assert!(metrics.contains("geoattn_errors_total{kind=\"unauthorized\"} 7"), "{metrics}");
}

#[tokio::test(flavor = "multi_thread")]
async fn grpc_methods_need_the_key_from_a_file_and_health_does_not() {
    let dir = tmp_dir("api-key");
    let file = dir.join("key");
    std::fs::write(&file, format!("{KEY}\n")).unwrap();
    let server = Server::start(&["--api-key-file", file.to_str().unwrap()]);
    let channel = Channel::from_shared(format!("http://{}", server.grpc_addr)).unwrap().connect().await.unwrap();

    let with_key = |mut request: tonic::Request<pb::PredictRequest>, key: &str| {
        request.metadata_mut().insert("authorization", bearer(key).parse().unwrap());
        request
    };
    let cloud = || pb::PredictRequest {
        points_f32le: raw_f32(&plane(5, [0.0, 0.0, 1.0])),
        model: "pca".into(),
        ..Default::default()
    };
    let mut own = pb::point_cloud_service_client::PointCloudServiceClient::new(channel.clone());
    let e = own.predict(cloud()).await.unwrap_err();
    assert_eq!(e.code(), Code::Unauthenticated, "{e:?}");
    let e = own.predict(with_key(tonic::Request::new(cloud()), "wrong")).await.unwrap_err();
    assert_eq!(e.code(), Code::Unauthenticated, "{e:?}");
    assert!(own.predict(with_key(tonic::Request::new(cloud()), KEY)).await.is_ok());
    let e = own.predict_stream(futures::stream::iter(Vec::<pb::Frame>::new())).await.unwrap_err();
    assert_eq!(e.code(), Code::Unauthenticated, "{e:?}");

    let mut kserve = kpb::grpc_inference_service_client::GrpcInferenceServiceClient::new(channel.clone());
    let e = kserve.model_infer(kpb::ModelInferRequest::default()).await.unwrap_err();
    assert_eq!(e.code(), Code::Unauthenticated, "{e:?}");
    let e = kserve.model_metadata(kpb::ModelMetadataRequest { name: "pca".into(), version: String::new() }).await;
    assert_eq!(e.unwrap_err().code(), Code::Unauthenticated);
    assert!(kserve.server_live(kpb::ServerLiveRequest {}).await.unwrap().into_inner().live);
    assert!(kserve.server_ready(kpb::ServerReadyRequest {}).await.unwrap().into_inner().ready);

    use tonic_health::pb::{HealthCheckRequest, health_client::HealthClient};
    let mut health = HealthClient::new(channel);
    assert!(health.check(HealthCheckRequest { service: String::new() }).await.is_ok());
    let metrics = server.get("/metrics").text();
    assert!(metrics.contains("geoattn_errors_total{kind=\"unauthorized\"} 5"), "{metrics}");
}

#[test]
fn the_key_must_be_usable() {
    let out = std::process::Command::new(bin())
        .args(["serve", "--api-key", "has space", "--http-addr", "127.0.0.1:0", "--grpc-addr", "127.0.0.1:0"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("visible ASCII"), "{}", String::from_utf8_lossy(&out.stderr));
}

#[test]
fn cors_is_off_unless_an_origin_is_named() {
    let preflight = |server: &Server, origin: &str| {
        server.request(
            "OPTIONS",
            "/v1/predict",
            &[
                ("Origin", origin),
                ("Access-Control-Request-Method", "POST"),
                ("Access-Control-Request-Headers", "authorization,content-type"),
            ],
            b"",
        )
    };
    let server = Server::start(&[]);
    assert_eq!(preflight(&server, "https://viewer.example").header("access-control-allow-origin"), None);
    let r = server.request("GET", "/health", &[("Origin", "https://viewer.example")], b"");
    assert_eq!(r.header("access-control-allow-origin"), None);
    drop(server);

    let server = Server::start(&["--cors-origin", "https://viewer.example", "--api-key", KEY]);
    let r = preflight(&server, "https://viewer.example");
    assert!(r.status < 300, "{} {}", r.status, r.text());
    assert_eq!(r.header("access-control-allow-origin"), Some("https://viewer.example"));
    assert!(r.header("access-control-allow-headers").unwrap_or("").contains("authorization"), "{:?}", r.headers);
    assert_eq!(preflight(&server, "https://evil.example").header("access-control-allow-origin"), None);
    let r = server.request("GET", "/health", &[("Origin", "https://viewer.example")], b"");
    assert_eq!(r.header("access-control-allow-origin"), Some("https://viewer.example"));
}
