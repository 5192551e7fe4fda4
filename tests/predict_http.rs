//! The real server over HTTP: every model on known shapes, every body format, the PLY answer.

mod common;

use common::*;
use serde_json::json;

const EZ_TILT: [f32; 3] = [0.0, 0.6, 0.8];

fn angle_deg(a: [f32; 3], b: [f32; 3]) -> f32 {
    dot(normalize(a), normalize(b)).abs().min(1.0).acos().to_degrees()
}

fn check_shapes(v: &serde_json::Value, m: usize) {
    assert_eq!(v["points"], m);
    let normals = normals_of(v);
    assert_eq!(normals.len(), m);
    for n in &normals {
        assert!((dot(*n, *n).sqrt() - 1.0).abs() < 1e-3, "not unit: {n:?}");
    }
    let prob = f32s_of(v, "sharp_probability");
    let sharp = v["sharp"].as_array().unwrap();
    assert_eq!(prob.len(), m);
    assert_eq!(sharp.len(), m);
    for (p, s) in prob.iter().zip(sharp) {
        assert!((0.0..=1.0).contains(p));
        assert_eq!(s.as_bool().unwrap(), *p >= 0.5, "sharp label follows the probability");
    }
    for key in ["decode", "tiling", "queue", "inference", "merge", "orient", "total"] {
        assert!(v["timings_ms"][key].as_f64().unwrap() >= 0.0, "timings_ms.{key}");
    }
}

#[test]
fn plane_normals_with_every_model() {
    let server = Server::start(&[]);
    // 60 x 60 = 3600 points: two or more patches of the networks' 2048.
    let pts = plane(60, EZ_TILT);
    for model in ["pca", "dgcnn", "ga"] {
        let r = server.post_json("/v1/predict", &json!({"points": pts, "model": model}));
        assert_eq!(r.status, 200, "{model}: {}", r.text());
        let v = r.json();
        assert_eq!(v["model"], model);
        check_shapes(&v, pts.len());
        let angles: Vec<f32> = normals_of(&v).iter().map(|n| angle_deg(*n, EZ_TILT)).collect();
        let mean = angles.iter().sum::<f32>() / angles.len() as f32;
        if model == "pca" {
            assert_eq!(v["patches"], 0);
            assert!(normals_of(&v).iter().all(|n| dot(*n, EZ_TILT).abs() > 0.95));
            assert!(angles.iter().all(|&a| a < 1.0), "pca on a clean plane is exact");
        } else {
            assert!(v["patches"].as_u64().unwrap() >= 2, "{model}: tiled");
            // Learned models start from the in-graph PCA estimate; trained ones must not be worse on a plane.
            assert!(mean < 10.0, "{model}: mean angle {mean}°");
        }
    }
}

#[test]
fn a_small_cloud_is_one_patch_and_answered_per_point() {
    let server = Server::start(&[]);
    let pts = plane(20, EZ_TILT); // 400 points, less than one patch: one patch of 400
    for model in ["ga", "dgcnn"] {
        let v = server.post_json("/v1/predict", &json!({"points": pts, "model": model})).json();
        assert_eq!(v["patches"], 1);
        check_shapes(&v, 400);
        let mean = normals_of(&v).iter().map(|n| angle_deg(*n, EZ_TILT)).sum::<f32>() / 400.0;
        assert!(mean < 10.0, "{model}: mean angle {mean}°");
    }
}

#[test]
fn cube_edges_are_sharper_than_faces_with_pca() {
    let server = Server::start(&[]);
    let n = 20;
    let pts = cube(n);
    let v = server.post_json("/v1/predict", &json!({"points": pts, "model": "pca"})).json();
    check_shapes(&v, pts.len());
    let prob = f32s_of(&v, "sharp_probability");
    let h = 1.0 / n as f32;
    let on_boundary = |c: f32| c < 0.5 * h || c > 1.0 - 0.5 * h;
    let (mut edge, mut face) = (vec![], vec![]);
    for (p, &s) in pts.iter().zip(&prob) {
        let boundary_axes = p.iter().filter(|&&c| on_boundary(c)).count();
        let deep = p.iter().filter(|&&c| c > 4.0 * h && c < 1.0 - 4.0 * h).count() == 2;
        if boundary_axes >= 2 {
            edge.push(s);
        } else if deep {
            face.push(s);
        }
    }
    let mean = |x: &[f32]| x.iter().sum::<f32>() / x.len() as f32;
    assert!(mean(&edge) > 0.9 && mean(&face) < 0.1, "edge {} face {}", mean(&edge), mean(&face));
    // Face normals are the axis normals.
    for (p, nrm) in pts.iter().zip(normals_of(&v)) {
        if p.iter().filter(|&&c| c > 4.0 * h && c < 1.0 - 4.0 * h).count() == 2 {
            let axis = (0..3).find(|&k| on_boundary(p[k])).unwrap();
            assert!(nrm[axis].abs() > 0.99, "{p:?} {nrm:?}");
        }
    }
}

#[test]
fn every_body_format_and_the_ply_answer() {
    let server = Server::start(&[]);
    let pts = plane(30, [0.0, 0.0, 1.0]);
    let m = pts.len();

    // Raw little-endian f32 with options in the query; viewpoint above the plane orients every normal +z.
    let r = server.post(
        "/v1/predict?model=pca&outputs=normals&orient=viewpoint:0.5,0.5,10",
        "application/octet-stream",
        &raw_f32(&pts),
    );
    assert_eq!(r.status, 200, "{}", r.text());
    let v = r.json();
    assert!(v.get("sharp").is_none() && v.get("sharp_probability").is_none(), "only normals asked for");
    assert!(normals_of(&v).iter().all(|n| n[2] > 0.99), "oriented towards the viewpoint");
    let r = server.post(
        "/v1/predict?model=pca&outputs=normals&orient=viewpoint:0.5,0.5,-10",
        "application/octet-stream",
        &raw_f32(&pts),
    );
    assert!(normals_of(&r.json()).iter().all(|n| n[2] < -0.99));

    // ASCII PLY with an extra property and a face element.
    let mut ascii = format!(
        "ply\nformat ascii 1.0\nelement vertex {m}\nproperty float x\nproperty float y\nproperty float z\nproperty uchar intensity\nelement face 0\nproperty list uchar int vertex_indices\nend_header\n"
    );
    for p in &pts {
        ascii += &format!("{} {} {} 7\n", p[0], p[1], p[2]);
    }
    let r = server.post("/v1/predict?model=pca", "application/x-ply", ascii.as_bytes());
    assert_eq!(r.status, 200, "{}", r.text());
    check_shapes(&r.json(), m);

    // Binary little-endian PLY, answered as binary PLY.
    let mut binary = format!("ply\nformat binary_little_endian 1.0\nelement vertex {m}\nproperty float x\nproperty float y\nproperty float z\nend_header\n").into_bytes();
    binary.extend(raw_f32(&pts));
    let r = server.request(
        "POST",
        "/v1/predict?model=pca",
        &[("Content-Type", "application/x-ply"), ("Accept", "application/x-ply")],
        &binary,
    );
    assert_eq!(r.status, 200, "{}", r.text());
    assert_eq!(r.header("content-type"), Some("application/x-ply"));
    // What the PLY body cannot carry comes as headers: the model, its patches, the stage timings.
    assert_eq!(r.header("geoattn-model"), Some("pca"));
    assert_eq!(r.header("geoattn-patches"), Some("0"));
    let timing: std::collections::HashMap<&str, f64> = r
        .header("server-timing")
        .expect("Server-Timing")
        .split(", ")
        .map(|stage| {
            let (name, dur) = stage.split_once(";dur=").expect("name;dur=ms");
            (name, dur.parse().expect("milliseconds"))
        })
        .collect();
    // Inference is the batches' summed run time (sessions run in parallel, so it may exceed the wall total).
    assert!(timing["inference"] >= 0.0 && timing["queue"] >= 0.0, "{timing:?}");
    for stage in ["decode", "tiling", "merge", "orient"] {
        assert!(timing[stage] >= 0.0 && timing[stage] <= timing["total"], "{stage} within total: {timing:?}");
    }
    let header_end = r.body.windows(11).position(|w| w == b"end_header\n").unwrap() + 11;
    let header = std::str::from_utf8(&r.body[..header_end]).unwrap();
    assert!(header.contains("format binary_little_endian 1.0"));
    assert!(header.contains(&format!("element vertex {m}")));
    for prop in
        ["float x", "float y", "float z", "float nx", "float ny", "float nz", "uchar sharp", "float sharp_probability"]
    {
        assert!(header.contains(&format!("property {prop}\n")), "{prop} in {header}");
    }
    let data = &r.body[header_end..];
    assert_eq!(data.len(), m * 29);
    let f = |b: &[u8]| f32::from_le_bytes(b.try_into().unwrap());
    for (i, rec) in data.chunks_exact(29).enumerate() {
        assert_eq!([f(&rec[0..4]), f(&rec[4..8]), f(&rec[8..12])], pts[i]);
        assert!(f(&rec[20..24]).abs() > 0.99, "nz");
        assert!(rec[24] <= 1);
        assert_eq!(rec[24] == 1, f(&rec[25..29]) >= 0.5);
    }
    // The answer parses back with the server's own reader.
    assert_eq!(geoattn::formats::ply::decode(&r.body, usize::MAX).unwrap(), pts);

    // .npy body (float32 [M, 7] as this server writes it; the first three columns are x y z).
    let normals = vec![[0.0f32, 0.0, 1.0]; m];
    let npy = geoattn::formats::npy::encode(&geoattn::formats::Annotated {
        points: &pts,
        normals: Some(&normals),
        sharp: None,
        sharp_probability: None,
        orient_confidence: None,
        file: &geoattn::formats::FileContext::PLAIN,
    });
    let r = server.post("/v1/predict?model=pca", "application/x-npy", &npy);
    assert_eq!(r.status, 200, "{}", r.text());
    check_shapes(&r.json(), m);

    // xyz text body.
    let xyz: String = pts.iter().map(|p| format!("{} {} {}\n", p[0], p[1], p[2])).collect();
    let r = server.post("/v1/predict?model=pca", "text/plain", xyz.as_bytes());
    assert_eq!(r.status, 200, "{}", r.text());
    check_shapes(&r.json(), m);

    // Answered as NPY and as xyz text where Accept names them, as gRPC's answer_file_type can.
    let r = server.request(
        "POST",
        "/v1/predict?model=pca",
        &[("Content-Type", "text/plain"), ("Accept", "application/x-npy")],
        xyz.as_bytes(),
    );
    assert_eq!(r.status, 200, "{}", r.text());
    assert_eq!(r.header("content-type"), Some("application/x-npy"));
    assert!(r.body.starts_with(b"\x93NUMPY"), "an .npy file");
    assert_eq!(geoattn::formats::npy::decode(&r.body, usize::MAX).unwrap(), pts, "x y z first, as written");
    let r = server.request(
        "POST",
        "/v1/predict?model=pca",
        &[("Content-Type", "application/x-npy"), ("Accept", "text/plain")],
        &npy,
    );
    assert_eq!(r.status, 200, "{}", r.text());
    assert_eq!(r.header("content-type"), Some("text/plain"));
    let text = r.text();
    let lines: Vec<&str> = text.lines().filter(|l| !l.starts_with('#')).collect();
    assert_eq!(lines.len(), m);
    assert!(lines.iter().all(|l| l.split_whitespace().count() == 7), "x y z nx ny nz sharp_probability");
}

#[test]
fn concurrent_requests_are_batched() {
    // A long queue delay makes batching observable: requests arriving together share batches.
    let server = std::sync::Arc::new(Server::start(&["--max-queue-delay-ms", "200", "--max-batch", "8"]));
    let pts = plane(20, EZ_TILT);
    let handles: Vec<_> = (0..4)
        .map(|_| {
            let server = server.clone();
            let body = json!({"points": pts, "model": "dgcnn", "outputs": ["normals"]});
            std::thread::spawn(move || server.post_json("/v1/predict", &body))
        })
        .collect();
    for h in handles {
        let r = h.join().unwrap();
        assert_eq!(r.status, 200, "{}", r.text());
        assert_eq!(r.json()["patches"], 1);
    }
    let metrics = server.get("/metrics").text();
    let value = |name: &str| -> f64 {
        metrics
            .lines()
            .find(|l| l.starts_with(name))
            .and_then(|l| l.rsplit(' ').next())
            .and_then(|x| x.parse().ok())
            .unwrap_or_else(|| panic!("{name} missing in\n{metrics}"))
    };
    let batches = value("geoattn_batch_size_count{queue=\"dgcnn\"}");
    let patches = value("geoattn_batch_size_sum{queue=\"dgcnn\"}");
    assert_eq!(patches, 4.0);
    assert!(batches < 4.0, "4 patches in {batches} batches");
}

#[test]
fn every_model_answers_the_same_plane_at_any_scale() {
    // The networks and the classical model square coordinates: a raw 1e20 overflows f32, a raw 1e-20 vanishes.
    // The server brings the cloud into its unit frame first, so the scale is nobody's business.
    let server = Server::start(&[]);
    let n = normalize([0.2, -0.3, 0.93]);
    let unit = plane(40, n);
    for model in ["ga", "dgcnn", "pca"] {
        for scale in [1e-20f32, 1.0, 1e20] {
            let pts: Vec<[f32; 3]> = unit.iter().map(|p| p.map(|c| (c + 5.0) * scale)).collect();
            let r = server.post(
                &format!("/v1/predict?model={model}&outputs=normals"),
                "application/octet-stream",
                &raw_f32(&pts),
            );
            assert_eq!(r.status, 200, "{model} at {scale}: {}", r.text());
            let normals = normals_of(&r.json());
            let off = normals.iter().filter(|m| dot(**m, n).abs() < 0.99).count();
            assert!(
                off <= normals.len() / 100,
                "{model} at {scale}: {off} of {} normals off the plane's",
                normals.len()
            );
        }
    }
}

#[test]
fn cube_with_learned_models() {
    let server = Server::start(&[]);
    let n = 16;
    let pts = cube(n); // 1538 points: two or more patches
    let h = 1.0 / n as f32;
    let on_boundary = |c: f32| c < 0.5 * h || c > 1.0 - 0.5 * h;
    let models = server.get("/v1/models").json();
    for model in ["dgcnn", "ga"] {
        let v = server.post_json("/v1/predict", &json!({"points": pts, "model": model})).json();
        check_shapes(&v, pts.len());
        let normals = normals_of(&v);
        // Face interiors: the normal is the face's axis.
        let face_angles: Vec<f32> = pts
            .iter()
            .zip(&normals)
            .filter(|(p, _)| p.iter().filter(|&&c| c > 3.0 * h && c < 1.0 - 3.0 * h).count() == 2)
            .map(|(p, nrm)| {
                let axis = (0..3).find(|&k| on_boundary(p[k])).unwrap();
                nrm[axis].abs().min(1.0).acos().to_degrees()
            })
            .collect();
        let mean = face_angles.iter().sum::<f32>() / face_angles.len() as f32;
        assert!(mean < 10.0, "{model}: face normals off by {mean}° on average");

        // Sharp edges: the shipped networks are trained, and their cards say on what they were evaluated;
        // every one of them must tell a cube's edges from its faces.
        let card = models["models"].as_array().unwrap().iter().find(|m| m["name"] == model).unwrap();
        let sharp_net = card["networks"]
            .as_array()
            .unwrap()
            .iter()
            .find(|n| n["tasks"].as_array().unwrap().iter().any(|t| t == "sharp"))
            .unwrap();
        assert!(sharp_net["metrics"].get("eval").is_some(), "{model}: the card reports no evaluation: {sharp_net}");
        let prob = f32s_of(&v, "sharp_probability");
        let mean_where = |f: &dyn Fn(&[f32; 3]) -> bool| {
            let sel: Vec<f32> = pts.iter().zip(&prob).filter(|(p, _)| f(p)).map(|(_, &s)| s).collect();
            sel.iter().sum::<f32>() / sel.len() as f32
        };
        let edge = mean_where(&|p| p.iter().filter(|&&c| on_boundary(c)).count() >= 2);
        let face = mean_where(&|p| p.iter().filter(|&&c| c > 3.0 * h && c < 1.0 - 3.0 * h).count() == 2);
        assert!(edge > face + 0.3, "{model}: sharp probability edge {edge} vs face {face}");
    }
}

#[test]
fn real_ply_file_against_ground_truth() {
    let server = Server::start(&[]);
    let ply = read_fixture("fandisk-4k.ply");
    let truth: Vec<[f32; 3]> = String::from_utf8(read_fixture("fandisk-4k.normals"))
        .unwrap()
        .lines()
        .map(|l| {
            let v: Vec<f32> = l.split_whitespace().map(|x| x.parse().unwrap()).collect();
            normalize([v[0], v[1], v[2]])
        })
        .collect();
    let r = server.post("/v1/predict?model=pca&orient=consistent", "application/x-ply", &ply);
    assert_eq!(r.status, 200, "{}", r.text());
    let v = r.json();
    check_shapes(&v, 4000);
    let mut angles: Vec<f32> = normals_of(&v).iter().zip(&truth).map(|(n, t)| angle_deg(*n, *t)).collect();
    angles.sort_by(f32::total_cmp);
    // PCA with k=16 is accurate on fandisk's faces and smooths its edges: the median is held, not the mean.
    assert!(angles[2000] < 5.0, "median {}°", angles[2000]);
    let sharp = v["sharp"].as_array().unwrap().iter().filter(|s| s.as_bool().unwrap()).count();
    assert!((100..2000).contains(&sharp), "{sharp} of 4000 points called sharp on fandisk");
}

fn solo_batches(server: &Server, model: &str) -> f64 {
    server.metric(&format!("geoattn_solo_batches_total{{queue=\"{model}\"}}"))
}

#[test]
fn a_lone_patch_runs_on_the_solo_session_and_answers_as_the_others_do() {
    let solo = Server::start(&[]);
    let plain = Server::start(&["--solo-threads", "1"]);
    let pts = cube(12); // one patch: nothing else runs or waits
    for model in ["ga", "dgcnn"] {
        let request = json!({"points": pts, "model": model});
        let (a, b) = (solo.post_json("/v1/predict", &request).json(), plain.post_json("/v1/predict", &request).json());
        assert_eq!(a["patches"], 1);
        check_shapes(&a, pts.len());
        let (na, nb) = (normals_of(&a), normals_of(&b));
        let (pa, pb) = (f32s_of(&a, "sharp_probability"), f32s_of(&b, "sharp_probability"));
        let same_normal = na.iter().zip(&nb).filter(|(x, y)| dot(**x, **y).abs() > 1.0 - 1e-5).count();
        let same_probability = pa.iter().zip(&pb).filter(|(x, y)| (**x - **y).abs() < 1e-4).count();
        assert!(same_normal * 100 >= pts.len() * 99, "{model}: {same_normal} of {} normals agree", pts.len());
        assert!(
            same_probability * 100 >= pts.len() * 99,
            "{model}: {same_probability} of {} probabilities agree",
            pts.len()
        );
        assert_eq!(solo_batches(&solo, model), 1.0, "{model}: the lone patch ran on the solo session");
        assert_eq!(solo_batches(&plain, model), 0.0, "{model}: --solo-threads 1 has no solo session");
    }
}
