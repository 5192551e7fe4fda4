//! geoattn.v1 `Predict` on the real binary: bytes and floats, the error codes, the message size limit.

mod common;

use common::Server;
use common::grpc::*;
use geoattn::api::grpc::proto::geoattn::v1 as pb;
use tonic::Code;

#[tokio::test(flavor = "multi_thread")]
async fn predict_round_trip_bytes_and_floats() {
    let server = Server::start(&[]);
    let mut c = client(&server).await;
    let cloud = plane(40);

    let r = c.predict(request(&cloud, "pca")).await.expect("pca").into_inner();
    assert_eq!((r.model.as_str(), r.points, r.patches), ("pca", cloud.len() as u64, 0));
    let n = normals(&r);
    assert_eq!((n.len(), r.sharp.len(), r.sharp_probability.len()), (cloud.len(), cloud.len(), cloud.len()));
    assert!(n.iter().all(|n| n[2].abs() > 0.95), "plane normals are ±z");
    assert!(r.timings.as_ref().unwrap().total > 0.0);

    // Packed floats, a learned model, normals only, oriented towards a viewpoint above the plane.
    let floats = pb::PredictRequest {
        points: cloud.iter().flatten().copied().collect(),
        model: "ga".into(),
        outputs: vec!["normals".into()],
        orient: pb::Orientation::Viewpoint as i32,
        viewpoint: Some(pb::Vec3 { x: 0.5, y: 0.5, z: 3.0 }),
        ..Default::default()
    };
    let r = c.predict(floats).await.expect("ga").into_inner();
    assert!(r.patches >= 1 && r.sharp.is_empty() && r.sharp_probability.is_empty());
    let n = normals(&r);
    assert_eq!(n.len(), cloud.len());
    assert!(n.iter().all(|n| (dot(*n, *n).sqrt() - 1.0).abs() < 1e-3), "unit length");
    let close = n.iter().filter(|n| n[2] > 10f32.to_radians().cos()).count();
    assert!(close as f64 >= 0.9 * n.len() as f64, "ga: {close}/{} within 10° of +z", n.len());
}

#[tokio::test(flavor = "multi_thread")]
async fn predict_errors_map_to_grpc_codes() {
    let server = Server::start(&[]);
    let mut c = client(&server).await;
    let mut nan = plane(10);
    nan[7][1] = f32::NAN;
    let e = c.predict(request(&nan, "pca")).await.unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument, "{e:?}");
    assert!(e.message().contains("point 7"), "{}", e.message());
    assert_eq!(e.metadata().get("geoattn-error-kind").unwrap(), "non_finite");

    let e = c.predict(request(&plane(10), "nope")).await.unwrap_err();
    assert_eq!(e.code(), Code::NotFound, "{e:?}");
    assert!(e.message().contains("pca"), "lists the models: {}", e.message());

    let e = c.predict(pb::PredictRequest { model: "pca".into(), ..Default::default() }).await.unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument, "empty cloud: {e:?}");

    let e = c.predict(pb::PredictRequest { points: vec![1.0; 7], ..Default::default() }).await.unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument, "7 floats: {e:?}");

    let mut both = request(&plane(5), "pca");
    both.points = vec![0.0; 3];
    assert_eq!(c.predict(both).await.unwrap_err().code(), Code::InvalidArgument);

    let mut no_viewpoint = request(&plane(5), "pca");
    no_viewpoint.orient = pb::Orientation::Viewpoint as i32;
    let e = c.predict(no_viewpoint).await.unwrap_err();
    assert!(e.code() == Code::InvalidArgument && e.message().contains("viewpoint"), "{e:?}");

    let mut bad_output = request(&plane(5), "pca");
    bad_output.outputs = vec!["colour".into()];
    assert_eq!(c.predict(bad_output).await.unwrap_err().code(), Code::InvalidArgument);
}

#[tokio::test(flavor = "multi_thread")]
async fn message_size_limit_is_configurable_and_explained() {
    let server = Server::start(&["--grpc-max-message-bytes", "100000"]);
    let mut c = client(&server).await;
    let big = plane(100); // 10k points = 120 kB
    let e = c.predict(request(&big, "pca")).await.unwrap_err();
    // As HTTP answers a body over its limit: the table's body_too_large, with the limit in the message.
    assert_eq!(e.code(), Code::ResourceExhausted, "{e:?}");
    assert_eq!(e.metadata().get("geoattn-error-kind").unwrap(), "body_too_large", "{e:?}");
    assert!(e.message().contains("larger than the limit") && e.message().contains("100000"), "{}", e.message());
    assert!(c.predict(request(&plane(50), "pca")).await.is_ok(), "30 kB fits");
}
