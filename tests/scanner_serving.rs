//! Scanner files through the real binary's protocols: HTTP answers a scanner file in its own format, gRPC takes a
//! file and answers one, and `orient=sensor` turns each scan's normals towards its own sensor, or is refused
//! where the cloud carries no sensors.

mod common;

use std::io::Cursor;

use common::Server;
use e57::{E57Reader, E57Writer, Quaternion, Record, RecordDataType, RecordName, RecordValue, Transform, Translation};
use geoattn::api::grpc::proto::geoattn::v1 as pb;
use pb::point_cloud_service_client::PointCloudServiceClient;
use tonic::Code;

/// Two scans, each a hemisphere of radius 1 around a point 3 m ahead of its sensor (local +x), the one posed far
/// from the origin and turned a quarter about z.
fn two_scans() -> Vec<u8> {
    let poses = [
        Transform { rotation: Quaternion::default(), translation: Translation { x: 0.0, y: 0.0, z: 0.0 } },
        Transform {
            rotation: Quaternion {
                w: std::f64::consts::FRAC_1_SQRT_2,
                x: 0.0,
                y: 0.0,
                z: std::f64::consts::FRAC_1_SQRT_2,
            },
            translation: Translation { x: 2500.0, y: -40.0, z: 3.0 },
        },
    ];
    let mut out = Cursor::new(Vec::new());
    let mut writer = E57Writer::new(&mut out, "{two scans}").unwrap();
    for (s, pose) in poses.iter().enumerate() {
        let double = || RecordDataType::Double { min: None, max: None };
        let prototype = [RecordName::CartesianX, RecordName::CartesianY, RecordName::CartesianZ]
            .map(|name| Record { name, data_type: double() })
            .to_vec();
        let mut scan = writer.add_pointcloud(&format!("{{scan {s}}}"), prototype).unwrap();
        scan.set_transform(Some(pose.clone()));
        let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
        for i in 0..1500 {
            // The half of the sphere that faces the sensor (normals towards -x).
            let x = -(i as f64 + 0.5) / 1500.0;
            let r = (1.0 - x * x).sqrt();
            let (y, z) = (r * (golden * i as f64).cos(), r * (golden * i as f64).sin());
            scan.add_point([3.0 + x, y, z].map(RecordValue::Double).to_vec()).unwrap();
        }
        scan.finalize().unwrap();
    }
    writer.finalize().unwrap();
    drop(writer);
    out.into_inner()
}

/// Per scan, the share of points whose written normal (in the scan's own frame) faces the scan's sensor.
fn facing_own_sensor(file: &[u8]) -> Vec<f64> {
    let mut reader = E57Reader::new(Cursor::new(file)).unwrap();
    let mut shares = Vec::new();
    for pc in reader.pointclouds() {
        let at = |name: &RecordName| pc.prototype.iter().position(|r| &r.name == name).unwrap();
        let xyz = [RecordName::CartesianX, RecordName::CartesianY, RecordName::CartesianZ].map(|n| at(&n));
        let normal = ["normalX", "normalY", "normalZ"]
            .map(|n| at(&RecordName::Unknown { namespace: "nor".into(), name: n.into() }));
        let (mut facing, mut all) = (0, 0);
        for values in reader.pointcloud_raw(&pc).unwrap() {
            let values = values.unwrap();
            let f = |i: usize| values[i].to_f64(&pc.prototype[i].data_type).unwrap();
            let towards: f64 = (0..3).map(|k| f(normal[k]) * -f(xyz[k])).sum();
            facing += usize::from(towards > 0.0);
            all += 1;
        }
        shares.push(facing as f64 / all as f64);
    }
    shares
}

#[test]
fn http_answers_a_scanner_file_in_its_own_format_facing_each_sensor() {
    let server = Server::start(&[]);
    let file = two_scans();
    let r = server.post("/v1/predict?model=pca&orient=sensor", "model/e57", &file);
    assert_eq!(r.status, 200, "{}", r.text());
    assert_eq!(r.header("content-type"), Some("model/e57"));
    for share in facing_own_sensor(&r.body) {
        assert!(share > 0.99, "{share}");
    }
    // The same request asking for JSON: every point answered, oriented with a confidence.
    let r = server.request(
        "POST",
        "/v1/predict?model=pca&orient=sensor",
        &[("Content-Type", "model/e57"), ("Accept", "application/json")],
        &file,
    );
    assert_eq!(r.status, 200, "{}", r.text());
    assert_eq!(r.json()["points"], 3000);
    assert_eq!(common::f32s_of(&r.json(), "orient_confidence").len(), 3000);
}

#[test]
fn sensor_orientation_without_sensors_is_refused_by_name() {
    let server = Server::start(&[]);
    let r = server.post(
        "/v1/predict?model=pca&orient=sensor",
        "application/octet-stream",
        &common::raw_f32(&common::sphere(200)),
    );
    r.assert_error(400, "invalid_parameter", "sensor");
}

#[tokio::test(flavor = "multi_thread")]
async fn grpc_takes_a_file_and_answers_one() {
    let server = Server::start(&[]);
    let mut client = PointCloudServiceClient::connect(format!("http://{}", server.grpc_addr))
        .await
        .unwrap()
        .max_decoding_message_size(usize::MAX);
    let request = pb::PredictRequest {
        file: two_scans(),
        file_type: "model/e57".into(),
        answer_file_type: "model/e57".into(),
        model: "pca".into(),
        orient: pb::Orientation::Sensor as i32,
        ..Default::default()
    };
    let answer = client.predict(request.clone()).await.unwrap().into_inner();
    assert_eq!(answer.points, 3000);
    assert_eq!(answer.orient_confidence.len(), 3000);
    assert_eq!(answer.file_type, "model/e57");
    for share in facing_own_sensor(&answer.file) {
        assert!(share > 0.99, "{share}");
    }

    let refused = |r: pb::PredictRequest| {
        let mut client = client.clone();
        async move { client.predict(r).await.unwrap_err() }
    };
    let e = refused(pb::PredictRequest { points: common::sphere(100).concat(), ..request.clone() }).await;
    assert_eq!(e.code(), Code::InvalidArgument, "a file and points: {e:?}");
    let e = refused(pb::PredictRequest { file_type: "image/png".into(), ..request.clone() }).await;
    assert!(e.code() == Code::InvalidArgument && e.message().contains("file_type"), "{e:?}");
    let e = refused(pb::PredictRequest { answer_file_type: "application/json".into(), ..request.clone() }).await;
    assert!(e.code() == Code::InvalidArgument && e.message().contains("answer_file_type"), "{e:?}");
    let points = pb::PredictRequest { points: common::sphere(100).concat(), file: Vec::new(), ..request };
    let e = refused(points).await;
    assert!(e.code() == Code::InvalidArgument && e.message().contains("sensor"), "points carry no sensors: {e:?}");
}
