//! `geoattn predict --memory-limit` on a cloud over its limit (read in chunks) against the same run whole, and
//! `geoattn batch` shared among N local processes as an Indexed Job's pods share a list.

mod common;

use std::path::Path;
use std::process::Command;

use common::*;

/// A small deterministic generator (xorshift), so that the cloud is the same on every run.
struct Rng(u64);

impl Rng {
    fn unit(&mut self) -> f32 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        (self.0 >> 40) as f32 / (1u64 << 24) as f32
    }
}

/// Points uniformly over the surfaces of axis-aligned boxes `(lo, size)`, with their outward normals.
fn boxes(boxes: &[([f32; 3], [f32; 3])], per_area: f32, rng: &mut Rng) -> (Vec<[f32; 3]>, Vec<[f32; 3]>) {
    let (mut points, mut normals) = (Vec::new(), Vec::new());
    for &(lo, size) in boxes {
        for axis in 0..3 {
            let (u, v) = ((axis + 1) % 3, (axis + 2) % 3);
            let n = (size[u] * size[v] * per_area) as usize;
            for side in [0.0f32, 1.0] {
                for _ in 0..n {
                    let mut p = [0.0; 3];
                    p[axis] = lo[axis] + side * size[axis];
                    p[u] = lo[u] + rng.unit() * size[u];
                    p[v] = lo[v] + rng.unit() * size[v];
                    let mut normal = [0.0; 3];
                    normal[axis] = if side == 0.0 { -1.0 } else { 1.0 };
                    points.push(p);
                    normals.push(normal);
                }
            }
        }
    }
    (points, normals)
}

fn write_ply(path: &Path, points: &[[f32; 3]]) {
    let mut bytes = format!(
        "ply\nformat binary_little_endian 1.0\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\nend_header\n",
        points.len()
    )
    .into_bytes();
    bytes.extend(points.iter().flatten().flat_map(|c| c.to_le_bytes()));
    std::fs::write(path, bytes).unwrap();
}

/// The vertices of a PLY `geoattn predict` wrote: positions and normals (float `x y z` and `nx ny nz`), and the
/// bytes a vertex takes.
fn read_answer(path: &Path) -> (Vec<[f32; 3]>, Vec<[f32; 3]>, usize) {
    let bytes = std::fs::read(path).unwrap();
    let end = bytes.windows(11).position(|w| w == b"end_header\n").unwrap() + 11;
    let header = std::str::from_utf8(&bytes[..end]).unwrap();
    let mut offsets = std::collections::HashMap::new();
    let mut stride = 0;
    for property in header.lines().filter_map(|l| l.strip_prefix("property ")) {
        let (ty, name) = property.split_once(' ').unwrap();
        offsets.insert(name.to_string(), stride);
        stride += if ty == "uchar" { 1 } else { 4 };
    }
    let f = |r: &[u8], name: &str| {
        let at = offsets[name];
        f32::from_le_bytes(r[at..at + 4].try_into().unwrap())
    };
    let (mut points, mut normals) = (Vec::new(), Vec::new());
    for r in bytes[end..].chunks_exact(stride) {
        points.push([f(r, "x"), f(r, "y"), f(r, "z")]);
        normals.push([f(r, "nx"), f(r, "ny"), f(r, "nz")]);
    }
    (points, normals, stride)
}

fn predict(args: &[&str]) -> String {
    let out = Command::new(bin())
        .arg("predict")
        .args(args)
        .args(["--models-dir", repo().join("models").to_str().unwrap()])
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(out.status.success(), "geoattn predict {args:?}: {stderr}");
    stderr
}

#[test]
fn a_cloud_over_its_memory_limit_is_read_in_chunks_and_answers_as_the_whole_run() {
    let dir = tmp_dir("out-of-core");
    let mut rng = Rng(0x9e37_79b9_7f4a_7c15);
    // A row of boxes and a long slab under them: every cut between chunks runs through the slab, and through
    // the boxes it falls in.
    let mut parts: Vec<([f32; 3], [f32; 3])> = (0..6).map(|i| ([i as f32 * 1.5, 0.0, 0.5], [1.0, 1.0, 1.0])).collect();
    parts.push(([0.0, 0.0, 0.0], [8.5, 1.0, 0.3]));
    let (points, truth) = boxes(&parts, 26_000.0, &mut rng);
    assert!(points.len() > 700_000, "{} points", points.len());
    let input = dir.join("row.ply");
    write_ply(&input, &points);
    let (whole, chunked) = (dir.join("whole.ply"), dir.join("chunked.ply"));
    let i = input.to_str().unwrap();
    let log = predict(&[
        i,
        "-o",
        whole.to_str().unwrap(),
        "--model",
        "pca",
        "--orient",
        "consistent",
        "--memory-limit",
        "64Gi",
    ]);
    assert_eq!(chunks_of(&log), 0, "{log}");
    let scratch = dir.join("scratch");
    std::fs::create_dir_all(&scratch).unwrap();
    let args = [i, "-o", chunked.to_str().unwrap(), "--model", "pca", "--orient", "consistent"];
    let log = predict(&[&args[..], &["--memory-limit", "180M", "--scratch-dir", scratch.to_str().unwrap()]].concat());
    let chunks = chunks_of(&log);
    assert!(chunks >= 4, "read in {chunks} chunks: {log}");
    assert_eq!(std::fs::read_dir(&scratch).unwrap().count(), 0, "the scratch files go with the run");

    let (p_whole, n_whole, stride) = read_answer(&whole);
    let (p_chunked, n_chunked, stride_chunked) = read_answer(&chunked);
    assert_eq!(stride, stride_chunked, "the same properties");
    assert_eq!(p_whole, points, "positions in the file's order");
    assert_eq!(p_chunked, points);
    let n = points.len() as f64;
    let same_sign = n_whole.iter().zip(&n_chunked).filter(|(a, b)| dot(**a, **b) > 0.0).count() as f64 / n;
    let same_line = n_whole.iter().zip(&n_chunked).filter(|(a, b)| dot(**a, **b).abs() > 0.9999).count() as f64 / n;
    let outward = n_chunked.iter().zip(&truth).filter(|(a, b)| dot(**a, **b) > 0.0).count() as f64 / n;
    assert!(same_line > 0.999, "the same normals up to sign: {same_line}");
    assert!(same_sign > 0.999, "the same signs: {same_sign}");
    assert!(outward > 0.99, "outward: {outward}");
}

/// The chunks a run's report line says it read.
fn chunks_of(log: &str) -> usize {
    log.split(" points in ").nth(1).and_then(|s| s.split(' ').next()).and_then(|s| s.parse().ok()).unwrap_or(0)
}

/// Two scans of the row, split at x = 4, each seen from a sensor above its half: written as an E57 whose second
/// scan is posed (turned a quarter about z and moved), its points stored in that scan's own frame.
fn two_scans_e57(path: &Path, points: &[[f32; 3]]) {
    use e57::{E57Writer, Quaternion, Record, RecordDataType, RecordName, RecordValue, Transform, Translation};
    let turned = Transform {
        rotation: Quaternion { w: 0.5f64.sqrt(), x: 0.0, y: 0.0, z: 0.5f64.sqrt() },
        translation: Translation { x: 6.0, y: 0.5, z: 4.0 },
    };
    let poses = [Transform { translation: Translation { x: 2.0, y: 0.5, z: 4.0 }, ..Transform::default() }, turned];
    let mut writer = E57Writer::from_file(path, "{row}").unwrap();
    for (s, pose) in poses.iter().enumerate() {
        let double = || RecordDataType::Double { min: None, max: None };
        let prototype = [RecordName::CartesianX, RecordName::CartesianY, RecordName::CartesianZ]
            .map(|name| Record { name, data_type: double() })
            .to_vec();
        let mut scan = writer.add_pointcloud(&format!("{{scan {s}}}"), prototype).unwrap();
        scan.set_transform(Some(pose.clone()));
        let t = [pose.translation.x, pose.translation.y, pose.translation.z];
        for p in points.iter().filter(|p| (p[0] >= 4.0) == (s == 1)) {
            // The file's frame into the scan's: less the translation, then turned back.
            let d = [0, 1, 2].map(|k| p[k] as f64 - t[k]);
            let local = if s == 1 { [d[1], -d[0], d[2]] } else { d };
            scan.add_point(local.map(RecordValue::Double).to_vec()).unwrap();
        }
        scan.finalize().unwrap();
    }
    writer.finalize().unwrap();
}

#[test]
fn laz_and_posed_e57_scans_stream_through_chunks_and_answer_as_the_whole_run() {
    let dir = tmp_dir("out-of-core-scanners");
    let mut rng = Rng(0x2545_f491_4f6c_dd1d);
    let mut parts: Vec<([f32; 3], [f32; 3])> = (0..6).map(|i| ([i as f32 * 1.5, 0.0, 0.5], [1.0, 1.0, 1.0])).collect();
    parts.push(([0.0, 0.0, 0.0], [8.5, 1.0, 0.3]));
    let (points, _) = boxes(&parts, 9_000.0, &mut rng);
    assert!(points.len() > 200_000, "{} points", points.len());
    let plain = geoattn::formats::FileContext::PLAIN;
    let cloud = geoattn::formats::Annotated::positions(&points, &plain);
    let laz = dir.join("row.laz");
    std::fs::write(&laz, geoattn::formats::las::encode(&cloud, true).unwrap()).unwrap();
    let e57 = dir.join("row.e57");
    two_scans_e57(&e57, &points);

    for (input, orient) in [(&laz, "consistent"), (&e57, "sensor"), (&e57, "consistent")] {
        let (whole, chunked) = (dir.join("whole.ply"), dir.join("chunked.ply"));
        let i = input.to_str().unwrap();
        let args = [i, "--model", "pca", "--orient", orient];
        let log = predict(&[&args[..], &["-o", whole.to_str().unwrap(), "--memory-limit", "64Gi"]].concat());
        assert_eq!(chunks_of(&log), 0, "{log}");
        let log = predict(&[&args[..], &["-o", chunked.to_str().unwrap(), "--memory-limit", "160M"]].concat());
        assert!(chunks_of(&log) >= 2, "{i}: read in {} chunks: {log}", chunks_of(&log));
        let (p_whole, n_whole, stride) = read_answer(&whole);
        let (p_chunked, n_chunked, stride_chunked) = read_answer(&chunked);
        assert_eq!(stride_chunked, stride, "{i}: the same properties (the scan of each point's included)");
        assert_eq!(p_whole.len(), points.len());
        assert_eq!(p_chunked, p_whole, "{i}: positions in the file's order, in its frame");
        let n = points.len() as f64;
        let same_sign = n_whole.iter().zip(&n_chunked).filter(|(a, b)| dot(**a, **b) > 0.9999).count() as f64 / n;
        assert!(same_sign > 0.999, "{i} --orient {orient}: the same normals, the same way: {same_sign}");

        // The scanner file written again, chunk by chunk, as the whole run writes it.
        let kind = input.extension().unwrap().to_str().unwrap();
        let (whole, chunked) = (dir.join(format!("whole.{kind}")), dir.join(format!("chunked.{kind}")));
        predict(&[&args[..], &["-o", whole.to_str().unwrap(), "--memory-limit", "64Gi"]].concat());
        let log = predict(&[&args[..], &["-o", chunked.to_str().unwrap(), "--memory-limit", "160M"]].concat());
        assert!(chunks_of(&log) >= 2, "{log}");
        let (whole, chunked) = if kind == "laz" {
            (las_answer(&whole), las_answer(&chunked))
        } else {
            (e57_answer(&whole), e57_answer(&chunked))
        };
        assert_eq!(chunked.0, whole.0, "{i} -> .{kind}: every value the file had, as it had them");
        let same = whole.1.iter().zip(&chunked.1).filter(|(a, b)| dot(**a, **b) > 0.9999).count() as f64 / n;
        assert!(same > 0.999, "{i} -> .{kind} --orient {orient}: the same normals: {same}");
    }

    // One worker, both files, each over the limit: the second is sized as the first was, not shrunk by what the
    // first left resident for the allocator to reuse.
    let list = dir.join("scans.txt");
    std::fs::write(&list, "row.laz\nrow.e57\n").unwrap();
    let out = dir.join("answers");
    let _ = std::fs::remove_dir_all(&out);
    let done = Command::new(bin())
        .args(["batch", list.to_str().unwrap(), "--output-dir", out.to_str().unwrap(), "--model", "pca"])
        .args(["--orient", "consistent", "--extension", "same", "--memory-limit", "160M"])
        .args(["--models-dir", repo().join("models").to_str().unwrap()])
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    let log = String::from_utf8_lossy(&done.stderr);
    assert!(done.status.success(), "{log}");
    assert_eq!(log.matches(" chunks ").count(), 2, "both files read in chunks: {log}");
    assert!(out.join("row.laz").exists() && out.join("row.e57").exists());
}

/// Every point record of a LAS or LAZ as the `las` crate reads it, the extra bytes geoattn added aside, and the
/// normals it added (`NormalX`, `NormalY`, `NormalZ`: the first extra bytes of a file that had none).
fn las_answer(path: &Path) -> (Vec<String>, Vec<[f32; 3]>) {
    let mut reader = las::Reader::from_path(path).unwrap();
    let vlr = reader.header().vlrs().iter().find(|v| v.user_id == "LASF_Spec" && v.record_id == 4).unwrap();
    let name = |d: &[u8]| String::from_utf8_lossy(&d[4..36]).trim_end_matches('\0').to_string();
    let names: Vec<String> = vlr.data.chunks_exact(192).map(name).collect();
    assert_eq!(names[..3], ["NormalX", "NormalY", "NormalZ"], "PDAL's names");
    let format = *reader.header().point_format();
    let base = format.len() as usize - format.extra_bytes as usize;
    let data = reader.read_all().unwrap();
    let (mut records, mut normals) = (Vec::new(), Vec::new());
    for r in data.raw_bytes().chunks_exact(format.len() as usize) {
        let f = |k: usize| f32::from_le_bytes(r[base + 4 * k..base + 4 * k + 4].try_into().unwrap());
        normals.push([f(0), f(1), f(2)]);
        records.push(format!("{:?}", &r[..base]));
    }
    (records, normals)
}

/// Every scan of an E57 as the `e57` crate reads it — its prototype, pose and values, the added fields aside — and
/// the normals geoattn added (`nor:normalX/Y/Z`, in each scan's own frame).
fn e57_answer(path: &Path) -> (Vec<String>, Vec<[f32; 3]>) {
    use e57::{RecordName, RecordValue};
    let mut reader = e57::E57Reader::from_file(path).unwrap();
    let (mut kept, mut normals) = (Vec::new(), Vec::new());
    for pc in reader.pointclouds() {
        let ours = |r: &e57::Record| matches!(&r.name, RecordName::Unknown { namespace, .. } if namespace == "nor" || namespace == "geoattn");
        let at = |axis: &str| {
            pc.prototype
                .iter()
                .position(|r| r.name == RecordName::Unknown { namespace: "nor".into(), name: axis.into() })
                .unwrap()
        };
        let axes = [at("normalX"), at("normalY"), at("normalZ")];
        kept.push(format!(
            "{:?} {:?} {:?}",
            pc.guid,
            pc.transform,
            pc.prototype.iter().filter(|r| !ours(r)).collect::<Vec<_>>()
        ));
        for values in reader.pointcloud_raw(&pc).unwrap() {
            let values = values.unwrap();
            let v = |i: usize| match values[i] {
                RecordValue::Single(s) => s,
                ref other => panic!("a normal of {other:?}"),
            };
            normals.push(axes.map(v));
            kept.push(format!(
                "{:?}",
                values
                    .iter()
                    .enumerate()
                    .filter(|(k, _)| !axes.contains(k) && !ours(&pc.prototype[*k]))
                    .map(|(_, v)| v)
                    .collect::<Vec<_>>()
            ));
        }
    }
    (kept, normals)
}

#[test]
fn an_out_of_core_run_refuses_what_it_cannot_do_with_a_clear_error() {
    let dir = tmp_dir("out-of-core-refusals");
    let (points, _) = boxes(&[([0.0; 3], [1.0; 3])], 20_000.0, &mut Rng(7));
    let input = dir.join("box.ply");
    write_ply(&input, &points);
    let run = |args: &[&str]| {
        let out = Command::new(bin()).arg("predict").arg(&input).args(args).env("RUST_LOG", "warn").output().unwrap();
        (out.status.success(), String::from_utf8_lossy(&out.stderr).into_owned())
    };
    let (ok, err) = run(&["-o", dir.join("x.ply").to_str().unwrap(), "--model", "pca", "--memory-limit", "1M"]);
    assert!(!ok && err.contains("raise --memory-limit"), "{err}");
    let (ok, err) = run(&["-o", dir.join("x.las").to_str().unwrap(), "--model", "pca", "--memory-limit", "1M"]);
    assert!(!ok && err.contains("out of core writes .ply, .npy or .xyz"), "{err}");
    let (ok, err) = run(&["-o", dir.join("x.ply").to_str().unwrap(), "--memory-limit", "12 parsecs"]);
    assert!(!ok && err.contains("unknown unit"), "{err}");
}

fn batch(list: &Path, out: &Path, index: usize, count: usize) -> std::process::Child {
    Command::new(bin())
        .args(["batch", list.to_str().unwrap(), "--output-dir", out.to_str().unwrap(), "--model", "pca"])
        .args(["--index", &index.to_string(), "--count", &count.to_string()])
        .env("RUST_LOG", "warn")
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap()
}

#[test]
fn a_list_shared_among_n_processes_is_predicted_once_each_and_a_rerun_skips_what_is_done() {
    let dir = tmp_dir("batch");
    let out = dir.join("answers");
    let _ = std::fs::remove_dir_all(&out);
    let mut names = Vec::new();
    for k in 0..5 {
        let (points, _) = boxes(&[([k as f32, 0.0, 0.0], [1.0, 0.5 + 0.1 * k as f32, 1.0])], 2_000.0, &mut Rng(k + 1));
        let name = format!("scan-{k}.ply");
        write_ply(&dir.join(&name), &points);
        names.push(name);
    }
    let list = dir.join("list.txt");
    std::fs::write(&list, format!("# scans\n{}\n\n", names.join("\n"))).unwrap();
    // Three workers, as an Indexed Job of three completions runs them: at once.
    let workers: Vec<_> = (0..3).map(|i| batch(&list, &out, i, 3)).collect();
    for w in workers {
        let done = w.wait_with_output().unwrap();
        assert!(done.status.success(), "{}", String::from_utf8_lossy(&done.stderr));
    }
    let mut written: Vec<String> =
        std::fs::read_dir(&out).unwrap().map(|e| e.unwrap().file_name().into_string().unwrap()).collect();
    written.sort();
    assert_eq!(written, names, "every file once, nothing partial left");
    // Each answer is what `geoattn predict` gives the file alone.
    let alone = dir.join("alone.ply");
    predict(&[dir.join(&names[3]).to_str().unwrap(), "-o", alone.to_str().unwrap(), "--model", "pca"]);
    assert_eq!(std::fs::read(out.join(&names[3])).unwrap(), std::fs::read(&alone).unwrap());
    // A retried worker skips the answers it wrote.
    let again = batch(&list, &out, 1, 3).wait_with_output().unwrap();
    let log = String::from_utf8_lossy(&again.stderr);
    assert!(again.status.success() && log.contains("0 written, 2 already there"), "{log}");
    let bad = batch(&list, &out, 3, 3).wait_with_output().unwrap();
    assert!(!bad.status.success() && String::from_utf8_lossy(&bad.stderr).contains("not below --count"));
}
