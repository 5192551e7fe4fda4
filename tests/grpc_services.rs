//! The other gRPC services of the real binary: KServe v2 `ModelInfer`, health and reflection.

mod common;

use std::time::Duration;

use common::Server;
use common::grpc::*;
use futures::StreamExt as _;
use geoattn::api::grpc::proto::inference as kpb;
use tonic::Code;
use tonic::transport::Channel;

#[tokio::test(flavor = "multi_thread")]
async fn kserve_model_infer_with_raw_contents() {
    use kpb::grpc_inference_service_client::GrpcInferenceServiceClient;
    use kpb::model_infer_request::{InferInputTensor, InferRequestedOutputTensor};
    let server = Server::start(&[]);
    let mut c = GrpcInferenceServiceClient::connect(format!("http://{}", server.grpc_addr)).await.unwrap();
    assert!(c.server_ready(kpb::ServerReadyRequest {}).await.unwrap().into_inner().ready);
    let cloud = plane(30);
    let infer = |shape: Vec<i64>, model: &str| kpb::ModelInferRequest {
        model_name: model.into(),
        id: "r1".into(),
        inputs: vec![InferInputTensor { name: "points".into(), datatype: "FP32".into(), shape, ..Default::default() }],
        outputs: vec![InferRequestedOutputTensor { name: "normals".into(), ..Default::default() }],
        raw_input_contents: vec![le_bytes(&cloud)],
        ..Default::default()
    };
    let r = c.model_infer(infer(vec![1, cloud.len() as i64, 3], "pca")).await.unwrap().into_inner();
    assert_eq!((r.id.as_str(), r.outputs.len(), r.raw_output_contents.len()), ("r1", 1, 1));
    assert_eq!((r.outputs[0].name.as_str(), r.outputs[0].shape.as_slice()), ("normals", &[cloud.len() as i64, 3][..]));
    let raw = &r.raw_output_contents[0];
    assert_eq!(raw.len(), cloud.len() * 12);
    assert!(points_of_le_bytes(raw).iter().all(|n| n[2].abs() > 0.95));

    let e = c.model_infer(infer(vec![cloud.len() as i64, 2], "pca")).await.unwrap_err();
    assert!(e.code() == Code::InvalidArgument && e.message().contains("shape"), "{e:?}");
    assert_eq!(c.model_infer(infer(vec![cloud.len() as i64, 3], "nope")).await.unwrap_err().code(), Code::NotFound);
    assert_eq!(
        c.model_ready(kpb::ModelReadyRequest { name: "nope".into(), version: String::new() }).await.unwrap_err().code(),
        Code::NotFound
    );
}

#[tokio::test(flavor = "multi_thread")]
async fn health_serving_and_reflection() {
    use tonic_health::pb::health_check_response::ServingStatus;
    use tonic_health::pb::{HealthCheckRequest, health_client::HealthClient};
    let server = Server::start(&[]); // waits for /ready
    let channel = Channel::from_shared(format!("http://{}", server.grpc_addr)).unwrap().connect().await.unwrap();
    let mut health = HealthClient::new(channel.clone());
    for service in ["", "geoattn.v1.PointCloudService", "inference.GRPCInferenceService"] {
        let mut status = ServingStatus::Unknown;
        for _ in 0..50 {
            let r = health.check(HealthCheckRequest { service: service.into() }).await.unwrap().into_inner();
            status = r.status();
            if status == ServingStatus::Serving {
                break;
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        assert_eq!(status, ServingStatus::Serving, "{service:?}");
    }
    let e = health.check(HealthCheckRequest { service: "nope".into() }).await.unwrap_err();
    assert_eq!(e.code(), Code::NotFound);

    use tonic_reflection::pb::v1::ServerReflectionRequest;
    use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
    use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;
    use tonic_reflection::pb::v1::server_reflection_response::MessageResponse;
    let mut reflection = ServerReflectionClient::new(channel);
    let req = ServerReflectionRequest {
        host: String::new(),
        message_request: Some(MessageRequest::ListServices(String::new())),
    };
    let mut replies = reflection.server_reflection_info(futures::stream::iter([req])).await.unwrap().into_inner();
    let reply = replies.next().await.unwrap().unwrap();
    let Some(MessageResponse::ListServicesResponse(list)) = reply.message_response else { panic!("{reply:?}") };
    let names: Vec<String> = list.service.into_iter().map(|s| s.name).collect();
    for want in ["geoattn.v1.PointCloudService", "inference.GRPCInferenceService", "grpc.health.v1.Health"] {
        assert!(names.iter().any(|n| n == want), "{want} in {names:?}");
    }
}
