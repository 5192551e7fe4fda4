//! geoattn.v1 scanner mode on the real binary: a scan's frames answered in the context of the points received so
//! far, the whole scan at the end, and the point limits of a stream's scans.

mod common;

use common::grpc::*;
use common::{Server, sphere};
use futures::StreamExt as _;
use geoattn::api::grpc::proto::geoattn::v1 as pb;

#[tokio::test(flavor = "multi_thread")]
async fn scanner_mode_matches_the_whole_cloud() {
    let server = Server::start(&[]);
    let mut c = client(&server).await;
    // A sweep: the sphere's points in order of x, cut into 8 frames.
    let mut cloud = sphere(6000);
    cloud.sort_by(|a, b| a[0].total_cmp(&b[0]));
    let whole = c.predict(request(&cloud, "pca")).await.expect("whole cloud").into_inner();

    let chunks: Vec<Vec<Point>> = cloud.chunks(750).map(<[Point]>::to_vec).collect();
    let mut frames: Vec<pb::Frame> = chunks
        .iter()
        .enumerate()
        .map(|(i, pts)| {
            let mut f = frame(i as u64 + 1, pts);
            f.scan_id = "sweep".into();
            f.accumulate = true;
            let r = f.request.as_mut().unwrap();
            // The sensor sits at the centre: every normal must end up pointing inward.
            r.orient = pb::Orientation::Viewpoint as i32;
            r.viewpoint = Some(pb::Vec3 { x: 0.0, y: 0.0, z: 0.0 });
            f
        })
        .collect();
    // A bad frame inside the scan fails alone and adds nothing to it.
    let mut bad = frame(99, &[[f32::NAN, 0.0, 0.0]]);
    bad.scan_id = "sweep".into();
    bad.accumulate = true;
    frames.insert(3, bad);

    let mut answers = c.predict_stream(futures::stream::iter(frames)).await.expect("stream").into_inner();
    let mut per_frame = Vec::new();
    let mut finals = Vec::new();
    while let Some(a) = answers.next().await {
        let a = a.expect("frame result");
        if a.r#final { finals.push(a) } else { per_frame.push(a) }
    }
    assert_eq!(per_frame.len(), 9);
    assert_eq!(per_frame[3].id, 99);
    assert_eq!(per_frame[3].error.as_ref().expect("bad frame").code, "INVALID_ARGUMENT");
    per_frame.remove(3);

    let mut stitched = Vec::new();
    let mut context = 0;
    for (a, pts) in per_frame.iter().zip(&chunks) {
        assert!(a.error.is_none(), "{:?}", a.error);
        let r = a.result.as_ref().unwrap();
        assert_eq!(r.points as usize, pts.len(), "answers this frame's points only");
        context += pts.len();
        assert_eq!(a.context_points as usize, context, "on all the points received so far");
        let n = normals(r);
        for (n, p) in n.iter().zip(pts) {
            assert!(dot(*n, [-p[0], -p[1], -p[2]]) > 0.0, "oriented towards the frame's viewpoint");
        }
        stitched.extend(n);
    }

    assert_eq!(finals.len(), 1);
    let f = &finals[0];
    assert_eq!((f.scan_id.as_str(), f.context_points as usize), ("sweep", cloud.len()));
    let merged = f.result.as_ref().unwrap();
    let (merged_n, whole_n) = (normals(merged), normals(&whole));
    let a = agreement(&merged_n, &whole_n, 5.0);
    eprintln!("final scan vs whole cloud: {:.2}% within 5°", a * 100.0);
    assert!(a >= 0.99, "final scan vs whole cloud: {:.2}% within 5°", a * 100.0);
    assert!(merged_n.iter().zip(&cloud).all(|(n, p)| dot(*n, *p) < 0.0), "final: inward");
    let dp = merged.sharp_probability.iter().zip(&whole.sharp_probability).map(|(a, b)| (a - b).abs());
    assert!(dp.fold(0f32, f32::max) < 1e-4);
    // Frame answers lack only the points not yet received: they agree nearly everywhere.
    let a = agreement(&stitched, &whole_n, 5.0);
    eprintln!("per-frame answers vs whole cloud: {:.2}% within 5°", a * 100.0);
    assert!(a >= 0.95, "per-frame answers vs whole cloud: {:.2}% within 5°", a * 100.0);
}

/// Scanner context is real: with interleaved frames (each a sparse sample of the whole cube), the last frame
/// is answered on the whole cube and so matches a whole-cloud prediction, which the sparse frame alone would
/// not (checked too, so that the comparison can tell the two apart).
#[tokio::test(flavor = "multi_thread")]
async fn scanner_frames_use_the_points_received_so_far() {
    let server = Server::start(&[]);
    let mut c = client(&server).await;
    let cloud = jittered_cube(24);
    let whole = c.predict(request(&cloud, "pca")).await.expect("whole cloud").into_inner();
    const K: usize = 6;
    let parts: Vec<Vec<usize>> = (0..K).map(|k| (k..cloud.len()).step_by(K).collect()).collect();
    let frames: Vec<pb::Frame> = parts
        .iter()
        .enumerate()
        .map(|(i, idx)| {
            let pts: Vec<Point> = idx.iter().map(|&j| cloud[j]).collect();
            pb::Frame { scan_id: "cube".into(), accumulate: true, ..frame(i as u64 + 1, &pts) }
        })
        .collect();
    let last_alone = c.predict(frames[K - 1].request.clone().unwrap()).await.expect("frame alone").into_inner();
    let mut answers = c.predict_stream(futures::stream::iter(frames)).await.expect("stream").into_inner();
    let mut got = Vec::new();
    while let Some(a) = answers.next().await {
        got.push(a.expect("frame result"));
    }
    assert_eq!(got.len(), K + 1);
    let rows = &parts[K - 1];
    let whole_rows: Vec<f32> = rows.iter().map(|&j| whole.sharp_probability[j]).collect();
    let max_diff = |a: &[f32]| a.iter().zip(&whole_rows).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max);
    let last = got[K - 1].result.as_ref().unwrap();
    assert_eq!(got[K - 1].context_points as usize, cloud.len());
    assert!(max_diff(&last.sharp_probability) < 1e-4, "last frame: {}", max_diff(&last.sharp_probability));
    assert!(max_diff(&last_alone.sharp_probability) > 0.05, "the sparse frame alone differs");
    let first = got[0].result.as_ref().unwrap();
    assert_eq!((got[0].context_points as usize, first.points as usize), (parts[0].len(), parts[0].len()));
    assert!(got[K].r#final && got[K].result.as_ref().unwrap().points as usize == cloud.len());
}

#[tokio::test(flavor = "multi_thread")]
async fn scans_of_one_stream_stay_within_the_point_limit() {
    let server = Server::start(&["--max-points", "1000"]);
    let mut c = client(&server).await;
    let scan = |id: u64, scan_id: &str, n: usize| pb::Frame {
        scan_id: scan_id.into(),
        accumulate: true,
        ..frame(id, &plane(n))
    };
    // 400 + 400 fit; a third 400 (in another scan) does not; 100 more still fit.
    let frames = vec![scan(1, "a", 20), scan(2, "a", 20), scan(3, "b", 20), scan(4, "b", 10)];
    let mut answers = c.predict_stream(futures::stream::iter(frames)).await.unwrap().into_inner();
    let mut got = Vec::new();
    while let Some(a) = answers.next().await {
        got.push(a.unwrap());
    }
    assert!(got[0].error.is_none() && got[1].error.is_none());
    assert_eq!(got[2].error.as_ref().expect("over the limit").kind, "stream_points_exceeded");
    assert!(got[3].error.is_none(), "{:?}", got[3].error);
    let finals: Vec<(&str, u64)> = got[4..].iter().map(|f| (f.scan_id.as_str(), f.context_points)).collect();
    assert_eq!(finals, [("a", 800), ("b", 100)]);
}

#[tokio::test(flavor = "multi_thread")]
async fn scans_of_one_stream_stay_within_the_stream_cap() {
    let server = Server::start(&["--grpc-max-stream-points", "500"]);
    let mut c = client(&server).await;
    let scan = |id: u64, n: usize| pb::Frame { scan_id: "a".into(), accumulate: true, ..frame(id, &plane(n)) };
    // 400 fit; 400 more would hold 800 (under --max-points, over the stream cap); 100 more still fit.
    let frames = vec![scan(1, 20), scan(2, 20), scan(3, 10)];
    let mut answers = c.predict_stream(futures::stream::iter(frames)).await.unwrap().into_inner();
    let mut got = Vec::new();
    while let Some(a) = answers.next().await {
        got.push(a.unwrap());
    }
    assert!(got[0].error.is_none(), "{:?}", got[0].error);
    let e = got[1].error.as_ref().expect("over the stream cap");
    assert_eq!((e.kind.as_str(), e.code.as_str()), ("stream_points_exceeded", "RESOURCE_EXHAUSTED"), "{e:?}");
    assert!(e.message.contains("500"), "{e:?}");
    assert!(got[2].error.is_none(), "{:?}", got[2].error);
    assert_eq!(got.last().map(|f| (f.r#final, f.context_points)), Some((true, 500)));
}
