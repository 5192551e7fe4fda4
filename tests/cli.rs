//! `geoattn predict` round trips on a real cloud (fandisk, subsampled from PCPNet) and `geoattn bench`.

mod common;

use std::process::Command;

use common::*;

fn fandisk_normals() -> Vec<[f32; 3]> {
    String::from_utf8(read_fixture("fandisk-4k.normals"))
        .unwrap()
        .lines()
        .map(|l| {
            let v: Vec<f32> = l.split_whitespace().map(|x| x.parse().unwrap()).collect();
            normalize([v[0], v[1], v[2]])
        })
        .collect()
}

fn predict(args: &[&str]) -> std::process::Output {
    let out =
        Command::new(bin()).arg("predict").args(args).env("RUST_LOG", "warn").current_dir(repo()).output().unwrap();
    assert!(out.status.success(), "geoattn predict {args:?}: {}", String::from_utf8_lossy(&out.stderr));
    out
}

/// Among each point's 8 nearest neighbours whose normals are near-parallel (|cos| > 0.9), the fraction
/// pointing the opposite way.
fn sign_flips(points: &[[f32; 3]], normals: &[[f32; 3]]) -> f32 {
    let (mut pairs, mut flips) = (0usize, 0usize);
    for i in 0..points.len() {
        let mut d: Vec<(f32, usize)> = (0..points.len())
            .filter(|&j| j != i)
            .map(|j| {
                let e = [0, 1, 2].map(|k| points[i][k] - points[j][k]);
                (dot(e, e), j)
            })
            .collect();
        d.select_nth_unstable_by(8, |a, b| a.0.total_cmp(&b.0));
        for &(_, j) in &d[..8] {
            let c = dot(normals[i], normals[j]);
            if c.abs() > 0.9 {
                pairs += 1;
                flips += (c < 0.0) as usize;
            }
        }
    }
    flips as f32 / pairs.max(1) as f32
}

fn median_angle(normals: &[[f32; 3]], truth: &[[f32; 3]]) -> f32 {
    let mut a: Vec<f32> =
        normals.iter().zip(truth).map(|(n, t)| dot(*n, *t).abs().min(1.0).acos().to_degrees()).collect();
    a.sort_by(f32::total_cmp);
    a[a.len() / 2]
}

#[test]
fn predict_xyz_to_ply_xyz_and_npy() {
    let dir = tmp_dir("cli");
    let input = repo().join("tests/data/fandisk-4k.xyz");
    let truth = fandisk_normals();
    let points = geoattn::formats::xyz::decode(&read_fixture("fandisk-4k.xyz"), usize::MAX).unwrap();
    assert_eq!(points.len(), 4000);

    // pca -> binary PLY, consistently oriented.
    let ply = dir.join("fandisk-pca.ply");
    predict(&[input.to_str().unwrap(), "-o", ply.to_str().unwrap(), "--model", "pca", "--orient", "consistent"]);
    let bytes = std::fs::read(&ply).unwrap();
    assert_eq!(geoattn::formats::ply::decode(&bytes, usize::MAX).unwrap(), points, "x y z preserved");
    let end = bytes.windows(11).position(|w| w == b"end_header\n").unwrap() + 11;
    assert!(String::from_utf8_lossy(&bytes[..end]).contains("property float orient_confidence\n"));
    let body = &bytes[end..];
    // x y z nx ny nz sharp sharp_probability orient_confidence
    assert_eq!(body.len(), 4000 * 33);
    let f = |b: &[u8]| f32::from_le_bytes(b.try_into().unwrap());
    let normals: Vec<[f32; 3]> = body.chunks_exact(33).map(|r| [f(&r[12..16]), f(&r[16..20]), f(&r[20..24])]).collect();
    let sharp = body.chunks_exact(33).filter(|r| r[24] == 1).count();
    let sure = body.chunks_exact(33).filter(|r| (0.5..=1.0).contains(&f(&r[29..33]))).count();
    assert!(sure > 3800, "{sure} of 4000 normals oriented with confidence on fandisk");
    assert!(median_angle(&normals, &truth) < 5.0, "pca median angle {}", median_angle(&normals, &truth));
    assert!(sharp > 0 && sharp < 2000, "{sharp} sharp points on fandisk");
    // Consistent orientation: nearby points on the same face agree in sign. Unoriented PCA signs follow the
    // eigen-solver and disagree for a few percent of pairs, so the check can fail.
    let flipped = sign_flips(&points, &normals);
    assert!(flipped < 0.005, "{:.2}% of near-parallel neighbour pairs disagree in sign", 100.0 * flipped);
    let unoriented = dir.join("fandisk-pca-none.xyz");
    predict(&[input.to_str().unwrap(), "-o", unoriented.to_str().unwrap(), "--model", "pca"]);
    let raw: Vec<[f32; 3]> = std::fs::read_to_string(&unoriented)
        .unwrap()
        .lines()
        .map(|l| {
            let v: Vec<f32> = l.split(' ').map(|x| x.parse().unwrap()).collect();
            [v[3], v[4], v[5]]
        })
        .collect();
    let before = sign_flips(&points, &raw);
    assert!(before > 0.01, "the unoriented answer is not already consistent: {before}");

    // ga -> xyz with 7 columns.
    let xyz = dir.join("fandisk-ga.xyz");
    predict(&[input.to_str().unwrap(), "-o", xyz.to_str().unwrap(), "--model", "ga", "--outputs", "normals"]);
    let text = std::fs::read_to_string(&xyz).unwrap();
    let rows: Vec<Vec<f32>> = text.lines().map(|l| l.split(' ').map(|x| x.parse().unwrap()).collect()).collect();
    assert_eq!(rows.len(), 4000);
    assert!(rows.iter().all(|r| r.len() == 7));
    let normals: Vec<[f32; 3]> = rows.iter().map(|r| [r[3], r[4], r[5]]).collect();
    assert!(normals.iter().all(|n| (dot(*n, *n).sqrt() - 1.0).abs() < 1e-3));
    assert!(median_angle(&normals, &truth) < 10.0, "ga median angle {}", median_angle(&normals, &truth));

    // The .npy output reads back as [M, 7] float32 and the .npy input path works too.
    let npy = dir.join("fandisk-pca.npy");
    predict(&[input.to_str().unwrap(), "-o", npy.to_str().unwrap(), "--model", "pca"]);
    let again = dir.join("again.xyz");
    predict(&[npy.to_str().unwrap(), "-o", again.to_str().unwrap(), "--model", "pca"]);
    let header = String::from_utf8_lossy(&std::fs::read(&npy).unwrap()[..128]).replace(' ', "");
    assert!(header.contains("'descr':'<f4'") && header.contains("'shape':(4000,7"), "{header}");
    let round_trip = geoattn::formats::xyz::decode(&std::fs::read(&again).unwrap(), usize::MAX).unwrap();
    assert_eq!(round_trip, points, "xyz -> npy -> xyz keeps the coordinates");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn predict_finds_its_models_from_anywhere_and_takes_clouds_over_the_server_limit() {
    let dir = tmp_dir("cli-anywhere");
    let cloud = dir.join("cloud.xyz");
    let text: String = common::sphere(3000).iter().map(|p| format!("{} {} {}\n", p[0], p[1], p[2])).collect();
    std::fs::write(&cloud, text).unwrap();
    // Run outside the repository: no ./models here, no --models-dir, no GEOATTN_MODELS_DIR.
    let out = Command::new(bin())
        .args(["predict", "cloud.xyz", "-o", "cloud.ply", "--model", "dgcnn"])
        .env("RUST_LOG", "warn")
        .env_remove("GEOATTN_MODELS_DIR")
        .current_dir(&dir)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(!stderr.contains("no models directory"), "{stderr}");
    assert!(dir.join("cloud.ply").exists());
    // The server's 2,000,000-point default does not hold for a file on disk; a limit given does.
    let limited = Command::new(bin())
        .args(["predict", "cloud.xyz", "-o", "cloud.ply", "--model", "pca", "--max-points", "1000"])
        .current_dir(&dir)
        .output()
        .unwrap();
    assert!(!limited.status.success() && String::from_utf8_lossy(&limited.stderr).contains("limit of 1000"));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn predict_rejects_unknown_extensions_and_bad_files() {
    let dir = tmp_dir("cli-bad");
    let bad = dir.join("bad.ply");
    std::fs::write(&bad, b"ply\nformat ascii 1.0\nend_header\n").unwrap();
    let out = Command::new(bin())
        .args(["predict", bad.to_str().unwrap(), "-o", dir.join("o.ply").to_str().unwrap(), "--model", "pca"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("PLY"));
    let out = Command::new(bin())
        .args(["predict", bad.to_str().unwrap(), "-o", dir.join("o.obj").to_str().unwrap()])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("extension"));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn bench_prints_figures_for_pca() {
    let out = Command::new(bin())
        .args(["bench", "--points", "20000", "--models", "pca", "--repeat", "2"])
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.starts_with("cloud: 20000 points (synthetic cube surface)"), "{text}");
    let row = text.lines().find(|l| l.starts_with("pca")).unwrap_or_else(|| panic!("{text}"));
    let columns: Vec<&str> = row.split_whitespace().collect();
    let [_, patches, tiling, queue, _infer, merge, _orient, total, _share, points_per_s] = columns[..] else {
        panic!("{text}")
    };
    // pca runs on the whole cloud: nothing is tiled, queued or merged.
    assert_eq!((patches, tiling, queue, merge), ("0", "0.0", "0.0", "0.0"), "{text}");
    // The throughput column is the cloud over the mean total.
    let (total_ms, points_per_s): (f64, f64) = (total.parse().unwrap(), points_per_s.parse().unwrap());
    let expected = 20000.0 / (total_ms / 1e3);
    assert!((points_per_s - expected).abs() <= 0.05 * expected, "{points_per_s} points/s for {total_ms} ms: {text}");
}

/// `geoattn tile` output: (rows, columns, indices) of its uint32 .npy.
fn read_tiles(path: &std::path::Path) -> (usize, usize, Vec<u32>) {
    let bytes = std::fs::read(path).unwrap();
    assert!(bytes.starts_with(b"\x93NUMPY\x01\x00"));
    let len = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
    let header = std::str::from_utf8(&bytes[10..10 + len]).unwrap().replace(' ', "");
    assert!(header.contains("'descr':'<u4'") && header.contains("'fortran_order':False"), "{header}");
    let shape = header.split("'shape':(").nth(1).unwrap().split(')').next().unwrap();
    let dims: Vec<usize> = shape.split(',').filter(|s| !s.is_empty()).map(|s| s.parse().unwrap()).collect();
    let data = &bytes[10 + len..];
    assert_eq!(data.len(), dims[0] * dims[1] * 4);
    (dims[0], dims[1], data.chunks_exact(4).map(|b| u32::from_le_bytes(b.try_into().unwrap())).collect())
}

#[test]
fn tile_writes_the_patches_predict_runs() {
    let dir = tmp_dir("cli-tile");
    let input = repo().join("tests/data/fandisk-4k.xyz");
    let points = geoattn::formats::xyz::decode(&read_fixture("fandisk-4k.xyz"), usize::MAX).unwrap();
    let tiles = dir.join("tiles.npy");
    let out = Command::new(bin())
        .args(["tile", input.to_str().unwrap(), "-o", tiles.to_str().unwrap(), "--patch-points", "2048"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let (rows, cols, indices) = read_tiles(&tiles);
    assert_eq!(cols, 2048);
    // As many patches as `predict` runs for the shipped 2048-point model on the same cloud.
    let xyz = dir.join("ga.xyz");
    let predicted = predict(&[input.to_str().unwrap(), "-o", xyz.to_str().unwrap(), "--model", "ga"]);
    let stderr = String::from_utf8_lossy(&predicted.stderr);
    assert!(stderr.contains(&format!("4000 points, {rows} patches")), "{rows} tiles against: {stderr}");
    // Each row: distinct cloud indices, its centre first and the rest no nearer to it than the one before.
    let mut covered = vec![false; points.len()];
    for row in indices.chunks_exact(cols) {
        let mut sorted = row.to_vec();
        sorted.sort_unstable();
        sorted.dedup();
        assert_eq!(sorted.len(), cols, "a patch repeats points");
        let c = points[row[0] as usize];
        let d2 = |i: u32| {
            let p = points[i as usize];
            (0..3).map(|k| (p[k] - c[k]) * (p[k] - c[k])).sum::<f32>()
        };
        assert!(row.windows(2).all(|w| d2(w[0]) <= d2(w[1]) * (1.0 + 1e-4) + 1e-12), "not by distance to the centre");
        row.iter().for_each(|&i| covered[i as usize] = true);
    }
    assert!(covered.iter().all(|&c| c), "a point is in no patch");

    // Limits are checked before any work: a patch size past the limit and a cell fraction out of range.
    for bad in [["--patch-points", "0"], ["--patch-points", "70000"], ["--cell-fraction", "0.1"]] {
        let out = Command::new(bin())
            .args(["tile", input.to_str().unwrap(), "-o", tiles.to_str().unwrap()])
            .args(bad)
            .output()
            .unwrap();
        assert_eq!(out.status.code(), Some(2), "{bad:?}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}
