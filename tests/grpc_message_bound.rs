//! A gRPC message's structure is bounded before prost decodes it: a message of thousands of empty fields is
//! refused INVALID_ARGUMENT by the real binary (decoded, each 2-byte field would be a heap object of up to a
//! few hundred bytes), while an ordinary request on the same connection is answered.

mod common;

use common::Server;
use geoattn::api::grpc::proto::geoattn::v1 as pb;
use geoattn::api::grpc::proto::inference as kpb;
use kpb::grpc_inference_service_client::GrpcInferenceServiceClient;
use kpb::model_infer_request::{InferInputTensor, InferRequestedOutputTensor};
use pb::point_cloud_service_client::PointCloudServiceClient;
use tonic::Code;

#[tokio::test(flavor = "multi_thread")]
async fn messages_of_many_empty_fields_are_invalid_argument() {
    let server = Server::start(&[]);
    let cloud = common::plane(8, [0.0, 0.0, 1.0]);
    let points = common::raw_f32(&cloud);
    let mut kserve = GrpcInferenceServiceClient::connect(format!("http://{}", server.grpc_addr)).await.unwrap();
    let infer = |inputs: usize, outputs: usize| kpb::ModelInferRequest {
        model_name: "pca".into(),
        inputs: (0..inputs)
            .map(|_| InferInputTensor {
                name: "points".into(),
                datatype: "FP32".into(),
                shape: vec![cloud.len() as i64, 3],
                ..Default::default()
            })
            .collect(),
        outputs: vec![InferRequestedOutputTensor::default(); outputs],
        raw_input_contents: vec![points.clone()],
        ..Default::default()
    };
    for (inputs, outputs) in [(5000, 0), (1, 5000)] {
        let e = kserve.model_infer(infer(inputs, outputs)).await.unwrap_err();
        assert!(e.code() == Code::InvalidArgument && e.message().contains("more than 4096"), "{e:?}");
    }
    let ok = kserve.model_infer(infer(1, 0)).await.unwrap().into_inner();
    assert_eq!(ok.raw_output_contents[0].len(), cloud.len() * 12);

    let mut own = PointCloudServiceClient::connect(format!("http://{}", server.grpc_addr)).await.unwrap();
    let request = pb::PredictRequest {
        points_f32le: points.clone(),
        model: "pca".into(),
        outputs: vec![String::new(); 5000],
        ..Default::default()
    };
    let e = own.predict(request).await.unwrap_err();
    assert!(e.code() == Code::InvalidArgument && e.message().contains("more than 4096"), "{e:?}");
}
