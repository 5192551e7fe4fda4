//! geoattn.v1 `PredictStream` on the real binary: every frame answered in order, a bad frame failing alone, a
//! reader that stops reading throttling its sender, a silent stream ended.

mod common;

use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Duration;

use common::Server;
use common::grpc::*;
use futures::StreamExt as _;
use geoattn::api::grpc::proto::geoattn::v1 as pb;
use tonic::Code;

#[tokio::test(flavor = "multi_thread")]
async fn stream_answers_every_frame_in_order_and_bad_frames_fail_alone() {
    let server = Server::start(&[]);
    let mut c = client(&server).await;
    let mut frames = Vec::new();
    for id in 1..=24u64 {
        // Sizes vary so that later frames finish before earlier ones when run concurrently.
        let n = if id % 3 == 0 { 90 } else { 12 + id as usize };
        let mut cloud = plane(n);
        if id == 5 {
            cloud[3][0] = f32::INFINITY;
        }
        let mut f = frame(id, &cloud);
        if id == 9 {
            f.request.as_mut().unwrap().model = "nope".into();
        }
        if id == 13 {
            f.request = None;
        }
        frames.push((f, cloud.len()));
    }
    let expected: Vec<(u64, usize)> = frames.iter().map(|(f, n)| (f.id, *n)).collect();
    let outbound = futures::stream::iter(frames.into_iter().map(|(f, _)| f));
    let mut answers = c.predict_stream(outbound).await.expect("stream").into_inner();
    let mut got = Vec::new();
    while let Some(a) = answers.next().await {
        got.push(a.expect("frame result"));
    }
    assert_eq!(got.len(), expected.len(), "one answer per frame, no final message without scans");
    for (a, (id, n)) in got.iter().zip(&expected) {
        assert_eq!(a.id, *id, "in order");
        match *id {
            5 => {
                let e = a.error.as_ref().expect("error");
                assert_eq!((e.code.as_str(), e.kind.as_str()), ("INVALID_ARGUMENT", "non_finite"));
                assert!(a.result.is_none());
            }
            9 => assert_eq!(a.error.as_ref().expect("error").code, "NOT_FOUND"),
            13 => assert_eq!(a.error.as_ref().expect("error").code, "INVALID_ARGUMENT"),
            _ => {
                assert!(a.error.is_none(), "frame {id}: {:?}", a.error);
                let r = a.result.as_ref().unwrap();
                assert_eq!(r.points as usize, *n);
                assert!(normals(r).iter().all(|n| n[2].abs() > 0.95));
            }
        }
    }
}

/// A client that sends 150 frames of 240 kB through a one-slot channel and reads no answer: the server
/// pulls only as many frames as its in-flight bound and the HTTP/2 windows allow, then stops reading, so
/// the client's sends block. Reading the answers afterwards releases the rest, all in order.
#[tokio::test(flavor = "multi_thread")]
async fn slow_reader_throttles_the_sender() {
    let server = Server::start(&["--grpc-stream-concurrency", "2"]);
    let mut c = client(&server).await;
    const FRAMES: u64 = 150;
    let cloud = plane(142); // 20164 points
    let (tx, rx) = tokio::sync::mpsc::channel::<pb::Frame>(1);
    let sent = Arc::new(AtomicUsize::new(0));
    let sender = {
        let sent = sent.clone();
        let cloud = cloud.clone();
        tokio::spawn(async move {
            for id in 1..=FRAMES {
                let mut f = frame(id, &cloud);
                f.request.as_mut().unwrap().outputs = vec!["normals".into()];
                if tx.send(f).await.is_err() {
                    break;
                }
                sent.fetch_add(1, Ordering::SeqCst);
            }
        })
    };
    let mut answers =
        c.predict_stream(tokio_stream::wrappers::ReceiverStream::new(rx)).await.expect("stream").into_inner();
    // Do not read: let the server run ahead as far as it will, until the sender has been stuck for a while
    // (a server that kept reading would take every frame long before the deadline).
    let deadline = std::time::Instant::now() + Duration::from_secs(60);
    let (mut taken, mut since) = (sent.load(Ordering::SeqCst), std::time::Instant::now());
    while since.elapsed() < Duration::from_secs(2) && std::time::Instant::now() < deadline && !sender.is_finished() {
        tokio::time::sleep(Duration::from_millis(50)).await;
        let now = sent.load(Ordering::SeqCst);
        if now != taken {
            (taken, since) = (now, std::time::Instant::now());
        }
    }
    eprintln!("frames taken while nobody read: {taken} of {FRAMES}, none more for {:?}", since.elapsed());
    assert!(taken <= 48, "the server kept reading an unread stream: {taken} of {FRAMES} frames taken");
    assert!(!sender.is_finished(), "the sender is blocked, not done");

    let mut ids = Vec::new();
    while let Some(a) = answers.next().await {
        let a = a.expect("frame result");
        assert!(a.error.is_none(), "{:?}", a.error);
        assert_eq!(a.result.as_ref().unwrap().points as usize, cloud.len());
        ids.push(a.id);
    }
    sender.await.unwrap();
    assert_eq!(sent.load(Ordering::SeqCst) as u64, FRAMES);
    assert_eq!(ids, (1..=FRAMES).collect::<Vec<_>>());
}

#[tokio::test(flavor = "multi_thread")]
async fn a_stream_that_goes_silent_is_ended_after_the_idle_timeout() {
    let server = Server::start(&["--idle-timeout-s", "1"]);
    let mut c = client(&server).await;
    // One scanner frame, then a client that neither sends nor half-closes.
    let scan = pb::Frame { scan_id: "a".into(), accumulate: true, ..frame(1, &plane(20)) };
    let frames = futures::stream::iter(vec![scan]).chain(futures::stream::pending());
    let mut answers = c.predict_stream(frames).await.unwrap().into_inner();
    let first = answers.next().await.unwrap().unwrap();
    assert!(first.error.is_none(), "{:?}", first.error);
    let started = std::time::Instant::now();
    let e = tokio::time::timeout(std::time::Duration::from_secs(30), answers.next())
        .await
        .expect("the server ended the stream")
        .unwrap()
        .unwrap_err();
    assert_eq!(e.code(), Code::DeadlineExceeded, "{e:?}");
    assert_eq!(e.metadata().get("geoattn-error-kind").unwrap(), "body_timeout");
    assert!(started.elapsed() < std::time::Duration::from_secs(10), "{:?}", started.elapsed());
}
