//! gRPC adapters (tonic): geoattn's own `geoattn.v1.PointCloudService` (unary `Predict`, streaming
//! `PredictStream` with scanner mode), the KServe v2 `inference.GRPCInferenceService`
//! ([`super::kserve::grpc`]), `grpc.health.v1.Health` tied to model readiness, and server reflection — all
//! on one address.

use std::future::Future;
use std::net::SocketAddr;
use std::ops::Range;
use std::sync::Arc;
use std::time::{Duration, Instant};

use futures::StreamExt as _;
use tonic::{Request, Response, Status, Streaming};

use super::auth::ApiKey;
use super::grpc_gate::{GrpcGateLayer, caller_fault};
use super::grpc_handshake::PrefaceTimeouts;
use super::grpc_streaming::{StreamLimits, StreamOf, answer_in_order, delivered};
use super::kserve::grpc::InferenceService;
use super::serving::Serving;
use super::status::{code_name, grpc_code, to_status};
use crate::error::{Error, Result};
use crate::formats::{self, Format};
use crate::pipeline::budget::PointBudget;
use crate::pipeline::scan::{FramePlace, FrameViews, ScanFrame, StreamScans};
use crate::pipeline::{
    Input, Orient, Outputs, PredictRequest, Prediction, RefinePasses, RequestOptions, Rotations, blocking,
};

/// The generated code, also reachable through this adapter for clients that name it so.
pub use super::proto;
use proto::geoattn::v1 as pb;

#[derive(Debug, Clone)]
pub struct GrpcConfig {
    /// Largest message decoded or encoded, in bytes.
    pub max_message_bytes: usize,
    /// Frames of one stream predicted at the same time; more are not read until one is answered.
    pub stream_concurrency: usize,
    /// Scanner mode: the most points the scans of one stream may hold together (never above the cloud limit).
    pub max_stream_points: usize,
    /// Scanner mode: the most points the scans of all streams may hold together.
    pub stream_points_budget: usize,
    /// Calls (streams) one connection may have open at once; HTTP/2 refuses the stream past it.
    pub max_concurrent_streams: u32,
    /// Needed by every method but health and KServe liveness/readiness.
    pub api_key: ApiKey,
    /// A new connection must start the HTTP/2 preface within `idle` and finish it within `header_read` of its
    /// first byte.
    pub preface_timeouts: PrefaceTimeouts,
    /// Connections held open at once; newer ones are closed on arrival.
    pub max_connections: usize,
    /// HTTP/2 keepalive ping interval, and how long an unanswered ping is waited for.
    pub keepalive_interval: Duration,
    pub keepalive_timeout: Duration,
    /// The longest a unary call may take, arrival of its message included.
    pub unary_timeout: Duration,
    /// A streaming call with none of its messages being answered that sends nothing for this long is ended.
    pub stream_idle_timeout: Duration,
}

// ---------------------------------------------------------------------------------------------------
// Own API

#[derive(Clone)]
pub struct PointCloudService {
    serving: Serving,
    streams: StreamLimits,
    max_stream_points: usize,
    budget: PointBudget,
}

impl PointCloudService {
    pub fn new(serving: Serving, streams: StreamLimits, max_stream_points: usize, budget: PointBudget) -> Self {
        Self { serving, streams, max_stream_points, budget }
    }
}

/// The options of a request, checked before any point is touched.
fn options(r: &pb::PredictRequest) -> Result<RequestOptions> {
    let model = RequestOptions::model_or_default((!r.model.is_empty()).then_some(r.model.as_str()));
    let outputs =
        if r.outputs.is_empty() { Outputs::default() } else { Outputs::parse(r.outputs.iter().map(String::as_str))? };
    let orient = match pb::Orientation::try_from(r.orient) {
        Ok(pb::Orientation::None) => Orient::None,
        Ok(pb::Orientation::Consistent) => Orient::Consistent,
        Ok(pb::Orientation::Sensor) => Orient::Sensor,
        Ok(pb::Orientation::Viewpoint) => match &r.viewpoint {
            Some(v) => Orient::viewpoint(&[v.x, v.y, v.z])?,
            None => {
                return Err(Error::InvalidParameter {
                    name: "orient",
                    message: "ORIENTATION_VIEWPOINT needs `viewpoint`".into(),
                });
            }
        },
        Err(_) => {
            return Err(Error::InvalidParameter {
                name: "orient",
                message: format!("unknown orientation {}", r.orient),
            });
        }
    };
    let rotations = match r.rotations {
        0 => None,
        n => Some(Rotations::new(n.into())?),
    };
    let refine = r.refine.map(|n| RefinePasses::new(n.into())).transpose()?;
    Ok(RequestOptions { model, outputs, orient, rotations, refine })
}

/// The request's cloud, handed to the pipeline undecoded (bytes, a file) or as points (floats), the floats
/// counted against `max_points` before they are copied into points.
fn input(r: pb::PredictRequest, max_points: usize) -> Result<Input> {
    let given = [!r.points_f32le.is_empty(), !r.points.is_empty(), !r.file.is_empty()];
    if given.iter().filter(|&&g| g).count() > 1 {
        return Err(Error::InvalidParameter {
            name: "points",
            message: "send the cloud in one of `points_f32le`, `points` and `file`".into(),
        });
    }
    match given {
        [true, ..] => Ok(Input::Encoded { format: Format::RawF32, bytes: r.points_f32le }),
        [_, _, true] => Ok(Input::Encoded { format: file_format(&r.file_type, "file_type")?, bytes: r.file }),
        _ => {
            let t = Instant::now();
            let floats = r.points;
            if floats.len() % 3 != 0 {
                return Err(Error::WrongShape { index: floats.len() / 3, found: floats.len() % 3 });
            }
            if floats.len() / 3 > max_points {
                return Err(Error::TooManyPoints { count: floats.len() / 3, max: max_points });
            }
            let points = floats.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
            Ok(Input::Points { points, decode: t.elapsed() })
        }
    }
}

/// A media type naming a file format, as HTTP's Content-Type and Accept do.
fn file_format(media_type: &str, field: &'static str) -> Result<Format> {
    match Format::from_content_type(media_type) {
        Some(f) if f != Format::Json && f != Format::RawF32 => Ok(f),
        _ => Err(Error::InvalidParameter {
            name: field,
            message: format!(
                "`{}` is no file format; use model/e57, application/vnd.las, application/vnd.laszip, application/x-pcd, application/x-ply, application/x-npy or text/plain",
                crate::error::clip(media_type)
            ),
        }),
    }
}

/// The answer file a request asks for, checked before anything runs.
fn answer_file(r: &pb::PredictRequest) -> Result<Option<Format>> {
    (!r.answer_file_type.is_empty()).then(|| file_format(&r.answer_file_type, "answer_file_type")).transpose()
}

fn timings(p: &Prediction) -> pb::Timings {
    let t = &p.timings;
    pb::Timings {
        decode: t.decode,
        tiling: t.tiling,
        queue: t.queue,
        inference: t.inference,
        merge: t.merge,
        orient: t.orient,
        total: t.total,
    }
}

/// The rows `rows` of a prediction (all of them for `None`).
fn response(p: &Prediction, rows: Option<Range<usize>>) -> pb::PredictResponse {
    let rows = rows.unwrap_or(0..p.points.len());
    pb::PredictResponse {
        model: p.model.clone(),
        points: rows.len() as u64,
        patches: p.patches as u64,
        normals: p.normals.as_ref().map(|n| n[rows.clone()].iter().flatten().copied().collect()).unwrap_or_default(),
        sharp: p.sharp.as_ref().map(|s| s[rows.clone()].to_vec()).unwrap_or_default(),
        sharp_probability: p.sharp_probability.as_ref().map(|s| s[rows.clone()].to_vec()).unwrap_or_default(),
        orient_confidence: p.orient_confidence.as_ref().map(|s| s[rows.clone()].to_vec()).unwrap_or_default(),
        timings: Some(timings(p)),
        ..Default::default()
    }
}

fn frame_error(id: u64, scan_id: String, e: &Error) -> pb::FrameResult {
    pb::FrameResult {
        id,
        scan_id,
        error: Some(pb::Error {
            code: code_name(grpc_code(e)).into(),
            kind: e.kind().as_str().into(),
            message: e.to_string(),
        }),
        ..Default::default()
    }
}

/// What to do for one inbound frame, decided in arrival order (so a scan's context is exactly the frames
/// before it), then run concurrently with the frames around it.
enum Job {
    Done(pb::FrameResult),
    Run {
        id: u64,
        scan_id: String,
        request: PredictRequest,
        /// Scanner mode: this frame's rows in the cloud predicted (its points and their context).
        place: Option<FramePlace>,
    },
}

impl PointCloudService {
    async fn predict_unary(&self, r: pb::PredictRequest) -> Result<pb::PredictResponse> {
        let options = options(&r)?;
        let answer = answer_file(&r)?;
        let max_points = self.serving.pipeline()?.config().max_points;
        let request = PredictRequest { input: input(r, max_points)?, options };
        let p = self.serving.predict("grpc", request).await?;
        let mut answered = response(&p, None);
        if let Some(format) = answer {
            answered.file = blocking("encode", move || formats::encode(format, &p.annotated())).await??;
            answered.file_type = format.media_type().into();
        }
        Ok(answered)
    }

    fn prepare(&self, scans: &StreamScans, frame: pb::Frame) -> Job {
        let (id, scan_id) = (frame.id, frame.scan_id.clone());
        // Scanner frames are decoded, and their context gathered, here, in arrival order: tell the
        // runtime this thread is busy so that other connections' tasks move elsewhere meanwhile.
        match self.serving.counted(tokio::task::block_in_place(|| self.prepare_inner(scans, frame))) {
            Ok(job) => job,
            Err(e) => Job::Done(frame_error(id, scan_id, &e)),
        }
    }

    fn prepare_inner(&self, scans: &StreamScans, frame: pb::Frame) -> Result<Job> {
        let request = frame
            .request
            .ok_or_else(|| Error::InvalidParameter { name: "request", message: "the frame has no `request`".into() })?;
        let options = options(&request)?;
        let pipeline = self.serving.pipeline()?;
        let max_points = pipeline.config().max_points;
        if !frame.accumulate || frame.scan_id.is_empty() {
            let request = PredictRequest { input: input(request, max_points)?, options };
            return Ok(Job::Run { id: frame.id, scan_id: frame.scan_id, request, place: None });
        }
        let (points, decode) = input(request, max_points)?.decode(max_points)?;
        let scan_frame = ScanFrame { options, points, decode };
        let added = scans.add(&pipeline, &frame.scan_id, scan_frame)?;
        Ok(Job::Run { id: frame.id, scan_id: frame.scan_id, request: added.request, place: Some(added.place) })
    }

    async fn run(&self, job: Job) -> pb::FrameResult {
        let Job::Run { id, scan_id, request, place } = job else {
            let Job::Done(r) = job else { unreachable!() };
            return r;
        };
        match self.serving.counted(self.serving.predict("grpc", request).await) {
            Err(e) => frame_error(id, scan_id, &e),
            Ok(mut p) => match place {
                None => pb::FrameResult { id, scan_id, result: Some(response(&p, None)), ..Default::default() },
                Some(place) => {
                    place.views.orient(&mut p);
                    pb::FrameResult {
                        id,
                        scan_id,
                        context_points: place.scan_points as u64,
                        result: Some(response(&p, Some(place.rows))),
                        ..Default::default()
                    }
                }
            },
        }
    }

    /// The whole scan, once the client has half-closed.
    async fn finish(&self, scan_id: String, request: PredictRequest, views: FrameViews) -> pb::FrameResult {
        match self.serving.counted(self.serving.predict("grpc", request).await) {
            Err(e) => pb::FrameResult { r#final: true, ..frame_error(0, scan_id, &e) },
            Ok(mut p) => {
                views.orient(&mut p);
                pb::FrameResult {
                    id: 0,
                    scan_id,
                    r#final: true,
                    context_points: p.points.len() as u64,
                    result: Some(response(&p, None)),
                    error: None,
                }
            }
        }
    }
}

#[tonic::async_trait]
impl pb::point_cloud_service_server::PointCloudService for PointCloudService {
    async fn predict(
        &self,
        request: Request<pb::PredictRequest>,
    ) -> std::result::Result<Response<pb::PredictResponse>, Status> {
        let outcome = self.predict_unary(request.into_inner()).await;
        self.serving.counted(outcome).map(Response::new).map_err(|e| to_status(&e))
    }

    type PredictStreamStream = StreamOf<pb::FrameResult>;

    /// Frames are pulled from the inbound stream only while fewer than `streams.concurrency` are in flight,
    /// and only as fast as the answers are taken by the transport, which takes them only as fast as the client
    /// reads them (HTTP/2 flow control): a slow reader slows the sender. A stream silent for `streams.idle` with no
    /// frame in flight is ended ([`answer_in_order`]). Each frame joins its scan as it is pulled, in order.
    async fn predict_stream(
        &self,
        request: Request<Streaming<pb::Frame>>,
    ) -> std::result::Result<Response<Self::PredictStreamStream>, Status> {
        let scans = Arc::new(StreamScans::new(self.max_stream_points, self.budget.clone()));
        let (svc, svc_final, scans_final) = (self.clone(), self.clone(), scans.clone());
        let answers = answer_in_order(request.into_inner(), self.streams, move |item| {
            let job = item
                .map(|frame| svc.prepare(&scans, frame))
                .map_err(|status| caller_fault(status, svc.serving.metrics()));
            let svc = svc.clone();
            async move {
                match job {
                    Ok(job) => Ok(svc.run(job).await),
                    Err(status) => Err(status),
                }
            }
        });
        let finals = futures::stream::once(async move {
            futures::stream::iter(scans_final.finish()).then(move |scan| {
                let svc = svc_final.clone();
                async move { Ok(svc.finish(scan.scan_id, scan.request, scan.views).await) }
            })
        })
        .flatten();
        let serving = self.serving.clone();
        let delivered = delivered(answers.chain(finals), self.streams, move |e| serving.count_error(e));
        Ok(Response::new(Box::pin(delivered)))
    }
}

// ---------------------------------------------------------------------------------------------------
// Server

/// All gRPC services on one listener.
pub struct GrpcServer {
    listener: tokio::net::TcpListener,
    serving: Serving,
    config: GrpcConfig,
    health: GrpcHealth,
    health_service: tonic_health::pb::health_server::HealthServer<tonic_health::server::HealthService>,
}

/// The grpc.health.v1 statuses of every service here: NOT_SERVING from [`GrpcServer::bind`] until
/// [`GrpcHealth::serving`].
#[derive(Clone)]
pub struct GrpcHealth(tonic_health::server::HealthReporter);

impl GrpcHealth {
    /// "" (the whole server) and each service by its full name.
    const SERVICES: [&'static str; 3] = [
        "",
        <pb::point_cloud_service_server::PointCloudServiceServer<PointCloudService> as tonic::server::NamedService>::NAME,
        <proto::inference::grpc_inference_service_server::GrpcInferenceServiceServer<InferenceService> as tonic::server::NamedService>::NAME,
    ];

    async fn set(&self, status: tonic_health::ServingStatus) {
        for name in Self::SERVICES {
            self.0.set_service_status(name, status).await;
        }
    }

    /// Report every service as SERVING; done when a Check sent after it returns will see it.
    pub async fn serving(&self) {
        self.set(tonic_health::ServingStatus::Serving).await;
    }
}

impl GrpcServer {
    pub async fn bind(addr: SocketAddr, serving: Serving, config: GrpcConfig) -> std::io::Result<Self> {
        let listener = tokio::net::TcpListener::bind(addr).await?;
        let reporter = tonic_health::server::HealthReporter::new();
        let health_service = tonic_health::pb::health_server::HealthServer::new(
            tonic_health::server::HealthService::from_health_reporter(reporter.clone()),
        );
        let health = GrpcHealth(reporter);
        health.set(tonic_health::ServingStatus::NotServing).await;
        Ok(Self { listener, serving, config, health, health_service })
    }

    pub fn local_addr(&self) -> std::io::Result<SocketAddr> {
        self.listener.local_addr()
    }

    /// The handle that turns health to SERVING once the models have loaded.
    pub fn health(&self) -> GrpcHealth {
        self.health.clone()
    }

    /// Serve until `shutdown` resolves.
    pub async fn serve(self, shutdown: impl Future<Output = ()> + Send + 'static) -> std::result::Result<(), String> {
        use proto::inference::grpc_inference_service_server::GrpcInferenceServiceServer;

        let config = self.config;
        let limit = config.max_message_bytes;
        let streams = StreamLimits::new(config.stream_concurrency, config.stream_idle_timeout);
        let own = pb::point_cloud_service_server::PointCloudServiceServer::new(PointCloudService::new(
            self.serving.clone(),
            streams,
            config.max_stream_points,
            PointBudget::new(config.stream_points_budget, "scanner-stream points"),
        ))
        .max_decoding_message_size(limit)
        .max_encoding_message_size(limit);
        let inference = GrpcInferenceServiceServer::new(InferenceService::new(self.serving.clone(), streams))
            .max_decoding_message_size(limit)
            .max_encoding_message_size(limit);

        let reflection = |b: tonic_reflection::server::Builder<'static>| {
            b.register_encoded_file_descriptor_set(proto::FILE_DESCRIPTOR_SET)
                .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        };
        let reflection_v1 = reflection(tonic_reflection::server::Builder::configure())
            .build_v1()
            .map_err(|e| format!("reflection: {e}"))?;
        let reflection_v1alpha = reflection(tonic_reflection::server::Builder::configure())
            .build_v1alpha()
            .map_err(|e| format!("reflection: {e}"))?;

        tonic::transport::Server::builder()
            .max_concurrent_streams(Some(config.max_concurrent_streams))
            .http2_keepalive_interval(Some(config.keepalive_interval))
            .http2_keepalive_timeout(Some(config.keepalive_timeout))
            // Streams are not cut: their handlers answer at once, the timeout bounds only unary calls.
            .timeout(config.unary_timeout)
            .layer(GrpcGateLayer::new(config.api_key, self.serving.metrics().clone()))
            .add_service(self.health_service)
            .add_service(reflection_v1)
            .add_service(reflection_v1alpha)
            .add_service(own)
            .add_service(inference)
            .serve_with_incoming_shutdown(
                super::grpc_handshake::handshaken(
                    self.listener,
                    config.preface_timeouts,
                    config.max_connections,
                    self.serving.metrics().listener("grpc"),
                ),
                shutdown,
            )
            .await
            .map_err(|e| format!("gRPC server: {e}"))
    }
}
