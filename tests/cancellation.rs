//! A request that goes away stops the CPU work it started, against the real binary: one that hits the
//! request timeout (answered 504), one whose client hangs up part-way, a gRPC call past its deadline and a
//! PredictStream whose scanner goes away. The work is a learned model's
//! tiling of a large cloud, which runs for seconds and would be followed by thousands of patches; the
//! server counts the stop in `geoattn_requests_cancelled_total{stage}` once the stage has returned.

mod common;

use std::future::Future;
use std::io::{Read, Write};
use std::net::TcpStream;
use std::sync::{Mutex, MutexGuard};
use std::time::{Duration, Instant};

use common::Server;
use geoattn::api::grpc::proto::geoattn::v1 as pb;
use pb::point_cloud_service_client::PointCloudServiceClient;

/// Points of the cloud: its tiling alone takes seconds.
const SIDE: usize = 408;
/// The tests compare a stop with how long the stage takes: one server busy at a time.
static ONE_AT_A_TIME: Mutex<()> = Mutex::new(());
/// A stage that checks its flag stops within a fraction of this; one that ran to its end would not.
const STOPS_WITHIN: Duration = Duration::from_millis(1500);

fn alone() -> MutexGuard<'static, ()> {
    ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner())
}

/// Runs an async test body on a runtime of its own, so that the one-at-a-time guard is held outside it.
fn on_runtime(body: impl Future<Output = ()>) {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .expect("a runtime")
        .block_on(body)
}

const PREDICT: &str = "/v1/predict?model=ga&orient=consistent";

fn cancelled(server: &Server, stage: &str) -> u64 {
    server.metric(&format!("geoattn_requests_cancelled_total{{stage=\"{stage}\"}}")) as u64
}

fn finished(server: &Server, stage: &str) -> u64 {
    server.metric(&format!("geoattn_stage_duration_seconds_count{{stage=\"{stage}\"}}")) as u64
}

/// The tiling stopped within [`STOPS_WITHIN`] of `event` and never finished.
fn assert_tiling_stopped(server: &Server, event: &str) {
    let stopped = stopped_within(server, "tiling", Duration::from_secs(60));
    eprintln!("tiling stopped {stopped:?} after {event}");
    let stopped = stopped.expect("the tiling stopped");
    assert!(stopped < STOPS_WITHIN, "the tiling stopped {stopped:?} after {event}");
    assert_eq!(finished(server, "tiling"), 0, "and never finished");
}

/// How long until the server counts `stage` cancelled, if it does within `limit`.
fn stopped_within(server: &Server, stage: &str, limit: Duration) -> Option<Duration> {
    let since = Instant::now();
    while since.elapsed() < limit {
        if cancelled(server, stage) == 1 {
            return Some(since.elapsed());
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    None
}

fn send(server: &Server, body: &[u8]) -> TcpStream {
    let mut s = TcpStream::connect(server.addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(120))).unwrap();
    let head = format!(
        "POST {PREDICT} HTTP/1.1\r\nHost: x\r\nConnection: close\r\nContent-Type: application/octet-stream\r\nContent-Length: {}\r\n\r\n",
        body.len()
    );
    s.write_all(head.as_bytes()).unwrap();
    s.write_all(body).unwrap();
    s
}

#[test]
fn a_request_past_the_timeout_stops_its_tiling() {
    let _alone = alone();
    let server = Server::start(&["--request-timeout-s", "0.5"]);
    let mut s = send(&server, &common::raw_f32(&common::cube(SIDE)));
    let mut raw = Vec::new();
    s.read_to_end(&mut raw).unwrap();
    let answer = common::Reply::parse(&raw).unwrap();
    answer.assert_error(504, "timeout", "did not finish");
    assert_tiling_stopped(&server, "the 504");
}

#[test]
fn a_client_that_hangs_up_stops_its_tiling() {
    let _alone = alone();
    let server = Server::start(&[]);
    let s = send(&server, &common::raw_f32(&common::cube(SIDE)));
    // The cloud is decoded: the tiling is under way.
    let deadline = Instant::now() + Duration::from_secs(60);
    while finished(&server, "decode") == 0 {
        assert!(Instant::now() < deadline, "the request was never decoded");
        std::thread::sleep(Duration::from_millis(5));
    }
    drop(s);
    assert_tiling_stopped(&server, "the client left");
}

async fn grpc_client(server: &Server) -> PointCloudServiceClient<tonic::transport::Channel> {
    PointCloudServiceClient::connect(format!("http://{}", server.grpc_addr))
        .await
        .expect("connect")
        .max_encoding_message_size(usize::MAX)
        .max_decoding_message_size(usize::MAX)
}

fn grpc_request() -> pb::PredictRequest {
    pb::PredictRequest {
        points_f32le: common::raw_f32(&common::cube(SIDE)),
        model: "ga".into(),
        orient: pb::Orientation::Consistent as i32,
        ..Default::default()
    }
}

#[test]
fn a_grpc_call_past_its_deadline_stops_its_tiling() {
    let _alone = alone();
    on_runtime(async {
        let server = Server::start(&[]);
        let mut client = grpc_client(&server).await;
        let mut call = tonic::Request::new(grpc_request());
        call.set_timeout(Duration::from_millis(500));
        let e = client.predict(call).await.unwrap_err();
        assert!(matches!(e.code(), tonic::Code::DeadlineExceeded | tonic::Code::Cancelled), "{e:?}");
        assert_tiling_stopped(&server, "the deadline");
    });
}

#[test]
fn a_scanner_that_goes_away_stops_its_frames_tiling() {
    let _alone = alone();
    on_runtime(async {
        let server = Server::start(&[]);
        let mut client = grpc_client(&server).await;
        let frame = pb::Frame { id: 1, request: Some(grpc_request()), scan_id: "scan".into(), accumulate: true };
        // The stream stays open (no half-close): the scanner is still scanning when it goes away.
        let (frames, rx) = tokio::sync::mpsc::channel(1);
        frames.send(frame).await.unwrap();
        let answers = client.predict_stream(tokio_stream::wrappers::ReceiverStream::new(rx)).await.unwrap();
        let deadline = Instant::now() + Duration::from_secs(60);
        while finished(&server, "decode") == 0 && cancelled(&server, "tiling") == 0 {
            assert!(Instant::now() < deadline, "the frame was never decoded");
            std::thread::sleep(Duration::from_millis(5));
        }
        drop((answers, frames, client));
        assert_tiling_stopped(&server, "the scanner left");
    });
}
