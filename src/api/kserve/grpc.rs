//! KServe v2 over gRPC: `inference.GRPCInferenceService`.

use std::collections::HashMap;
use std::time::Instant;

use tonic::{Request, Response, Status, Streaming};

use super::{
    EXTENSIONS, INPUT_NAME, MODEL_VERSION, NumberParam, ParamValue, SERVER_NAME, f32_from_le, model_metadata,
    output_tensors, parse_orient, parse_refine, parse_rotations, points_from_tensor, predict_request, request_options,
    requested_outputs, resolve_model, response_parameters,
};
use crate::api::grpc_streaming::{StreamLimits, StreamOf, answer_in_order, delivered};
use crate::api::proto::inference as pb;
use crate::api::serving::Serving;
use crate::api::status::to_status;
use crate::error::{Error, Result};
use crate::pipeline::blocking;

#[derive(Clone)]
pub struct InferenceService {
    serving: Serving,
    streams: StreamLimits,
}

impl InferenceService {
    pub fn new(serving: Serving, streams: StreamLimits) -> Self {
        Self { serving, streams }
    }

    async fn infer(&self, mut request: pb::ModelInferRequest) -> Result<pb::ModelInferResponse> {
        let t = Instant::now();
        let pipeline = self.serving.pipeline()?;
        let served = resolve_model(&pipeline, &request.model_name, &request.model_version)?;
        let orient = parse_orient(request.parameters.get("orient").map(string_param))?;
        let wanted = requested_outputs(&served, request.outputs.iter().map(|o| o.name.as_str()), orient)?;
        let model = served.name().to_string();
        let rotations = parse_rotations(request.parameters.get("rotations").map(number_param))?;
        let refine = parse_refine(request.parameters.get("refine").map(number_param))?;
        let options = request_options(model.clone(), &wanted, orient, rotations, refine);
        if request.inputs.len() != 1 {
            return Err(Error::InvalidParameter {
                name: "inputs",
                message: format!("expected one input tensor `{INPUT_NAME}`, got {}", request.inputs.len()),
            });
        }
        if request.raw_input_contents.len() > request.inputs.len() {
            return Err(Error::InvalidParameter {
                name: "raw_input_contents",
                message: format!(
                    "{} raw_input_contents for {} input(s); send at most one per input",
                    request.raw_input_contents.len(),
                    request.inputs.len()
                ),
            });
        }
        let request_id = std::mem::take(&mut request.id);
        let input = request.inputs.swap_remove(0);
        let raw = request.raw_input_contents.pop();
        // Up to a whole message of floats to convert: off the async threads.
        let points = blocking("decode", move || {
            let values = match raw {
                Some(raw) => {
                    if input.contents.as_ref().is_some_and(|c| !c.fp32_contents.is_empty()) {
                        return Err(Error::InvalidParameter {
                            name: "inputs",
                            message: "input has both `contents` and `raw_input_contents`".into(),
                        });
                    }
                    f32_from_le(&raw)?
                }
                None => input.contents.map(|c| c.fp32_contents).unwrap_or_default(),
            };
            points_from_tensor(&input.name, &input.datatype, &input.shape, values)
        })
        .await??;
        let prediction = self.serving.predict("grpc-v2", predict_request(points, t.elapsed(), options)).await?;
        let tensors = output_tensors(&prediction, &wanted)?;
        let mut parameters = HashMap::new();
        for (k, v) in response_parameters(&prediction) {
            let choice = match v {
                ParamValue::Int(i) => pb::infer_parameter::ParameterChoice::Int64Param(i),
                ParamValue::Double(d) => pb::infer_parameter::ParameterChoice::DoubleParam(d),
            };
            parameters.insert(k, pb::InferParameter { parameter_choice: Some(choice) });
        }
        Ok(pb::ModelInferResponse {
            model_name: model,
            model_version: MODEL_VERSION.into(),
            id: request_id,
            parameters,
            outputs: tensors
                .iter()
                .map(|t| pb::model_infer_response::InferOutputTensor {
                    name: t.name.as_str().into(),
                    datatype: t.name.datatype().into(),
                    shape: t.shape.clone(),
                    parameters: HashMap::new(),
                    contents: None,
                })
                .collect(),
            // Like Triton: outputs always travel as raw bytes over gRPC.
            raw_output_contents: tensors.iter().map(|t| t.data.to_bytes()).collect(),
        })
    }
}

fn number_param(p: &pb::InferParameter) -> NumberParam<'_> {
    match &p.parameter_choice {
        Some(pb::infer_parameter::ParameterChoice::Int64Param(n)) => NumberParam::Int(*n),
        Some(pb::infer_parameter::ParameterChoice::Uint64Param(n)) => {
            i64::try_from(*n).map_or(NumberParam::Other, NumberParam::Int)
        }
        Some(pb::infer_parameter::ParameterChoice::StringParam(s)) => NumberParam::Text(s),
        _ => NumberParam::Other,
    }
}

fn string_param(p: &pb::InferParameter) -> Option<&str> {
    match &p.parameter_choice {
        Some(pb::infer_parameter::ParameterChoice::StringParam(s)) => Some(s),
        _ => None,
    }
}

#[tonic::async_trait]
impl pb::grpc_inference_service_server::GrpcInferenceService for InferenceService {
    async fn server_live(
        &self,
        _: Request<pb::ServerLiveRequest>,
    ) -> std::result::Result<Response<pb::ServerLiveResponse>, Status> {
        Ok(Response::new(pb::ServerLiveResponse { live: true }))
    }

    async fn server_ready(
        &self,
        _: Request<pb::ServerReadyRequest>,
    ) -> std::result::Result<Response<pb::ServerReadyResponse>, Status> {
        Ok(Response::new(pb::ServerReadyResponse { ready: self.serving.is_ready() }))
    }

    async fn model_ready(
        &self,
        request: Request<pb::ModelReadyRequest>,
    ) -> std::result::Result<Response<pb::ModelReadyResponse>, Status> {
        let r = request.into_inner();
        let ready = match self.serving.pipeline() {
            Ok(p) => {
                resolve_model(&p, &r.name, &r.version).map_err(|e| to_status(&e))?;
                true
            }
            Err(_) => false,
        };
        Ok(Response::new(pb::ModelReadyResponse { ready }))
    }

    async fn server_metadata(
        &self,
        _: Request<pb::ServerMetadataRequest>,
    ) -> std::result::Result<Response<pb::ServerMetadataResponse>, Status> {
        Ok(Response::new(pb::ServerMetadataResponse {
            name: SERVER_NAME.into(),
            version: env!("CARGO_PKG_VERSION").into(),
            extensions: EXTENSIONS.iter().map(|s| s.to_string()).collect(),
        }))
    }

    async fn model_metadata(
        &self,
        request: Request<pb::ModelMetadataRequest>,
    ) -> std::result::Result<Response<pb::ModelMetadataResponse>, Status> {
        let r = request.into_inner();
        let pipeline = self.serving.pipeline().map_err(|e| to_status(&e))?;
        let meta = model_metadata(&pipeline, &r.name, &r.version).map_err(|e| to_status(&e))?;
        use pb::model_metadata_response::TensorMetadata;
        Ok(Response::new(pb::ModelMetadataResponse {
            name: meta.name,
            versions: vec![MODEL_VERSION.into()],
            platform: meta.platform.into(),
            inputs: vec![TensorMetadata { name: INPUT_NAME.into(), datatype: "FP32".into(), shape: vec![-1, 3] }],
            outputs: meta
                .outputs
                .iter()
                .map(|o| TensorMetadata { name: o.as_str().into(), datatype: o.datatype().into(), shape: o.shape(-1) })
                .collect(),
        }))
    }

    async fn model_infer(
        &self,
        request: Request<pb::ModelInferRequest>,
    ) -> std::result::Result<Response<pb::ModelInferResponse>, Status> {
        self.serving.counted(self.infer(request.into_inner()).await).map(Response::new).map_err(|e| to_status(&e))
    }

    type ModelStreamInferStream = StreamOf<pb::ModelStreamInferResponse>;

    /// Ordered, with `streams.concurrency` requests in flight; the inbound stream is read only as answers
    /// leave, so a client that does not read its answers is throttled by HTTP/2 flow control. A stream silent for
    /// `streams.idle` with no request in flight is ended ([`answer_in_order`]).
    async fn model_stream_infer(
        &self,
        request: Request<Streaming<pb::ModelInferRequest>>,
    ) -> std::result::Result<Response<Self::ModelStreamInferStream>, Status> {
        let service = self.clone();
        let answers = answer_in_order(request.into_inner(), self.streams, move |item| {
            let service = service.clone();
            async move {
                let request =
                    item.map_err(|status| crate::api::grpc_gate::caller_fault(status, service.serving.metrics()))?;
                let id = request.id.clone();
                let model_name = request.model_name.clone();
                Ok(match service.serving.counted(service.infer(request).await) {
                    Ok(r) => pb::ModelStreamInferResponse { error_message: String::new(), infer_response: Some(r) },
                    // Triton answers failed stream requests with an error message and the request's id.
                    Err(e) => pb::ModelStreamInferResponse {
                        error_message: e.to_string(),
                        infer_response: Some(pb::ModelInferResponse { model_name, id, ..Default::default() }),
                    },
                })
            }
        });
        let serving = self.serving.clone();
        Ok(Response::new(Box::pin(delivered(answers, self.streams, move |e| serving.count_error(e)))))
    }
}
