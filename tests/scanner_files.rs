//! The scanner formats against files other software wrote (`../shared/data/scanner_files`: libE57Format's and
//! las-rs's test sets) and files made here with the formats' own crates: what is read, what is written back,
//! and what is refused.

use std::io::Cursor;
use std::path::PathBuf;

use e57::{E57Reader, E57Writer, Quaternion, Record, RecordDataType, RecordName, RecordValue, Transform, Translation};
use geoattn::Error;
use geoattn::formats::{self, Annotated, Cloud, Format};

fn shared(path: &str) -> Vec<u8> {
    let at = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/data/scanner_files").join(path);
    std::fs::read(&at).unwrap_or_else(|e| panic!("{}: {e} (the scanner files live in ../shared)", at.display()))
}

/// A prediction for every point: normals along +z turned by `i`, alternate sharp labels.
struct Predicted {
    normals: Vec<[f32; 3]>,
    sharp: Vec<bool>,
    probability: Vec<f32>,
}

impl Predicted {
    fn for_cloud(cloud: &Cloud) -> Self {
        let m = cloud.points.len();
        let normals = (0..m).map(|i| if i % 2 == 0 { [0.0, 0.0, 1.0] } else { [0.6, 0.0, -0.8] }).collect();
        Self {
            normals,
            sharp: (0..m).map(|i| i % 3 == 0).collect(),
            probability: (0..m).map(|i| (i % 10) as f32 / 10.0).collect(),
        }
    }

    fn annotated<'a>(&'a self, cloud: &'a Cloud) -> Annotated<'a> {
        Annotated {
            points: &cloud.points,
            normals: Some(&self.normals),
            sharp: Some(&self.sharp),
            sharp_probability: Some(&self.probability),
            orient_confidence: None,
            file: &cloud.file,
        }
    }
}

fn raw_points(bytes: &[u8]) -> Vec<Vec<(RecordName, RecordValue)>> {
    let mut reader = E57Reader::new(Cursor::new(bytes)).unwrap();
    let mut out = Vec::new();
    for pc in reader.pointclouds() {
        let names: Vec<RecordName> = pc.prototype.iter().map(|r| r.name.clone()).collect();
        for values in reader.pointcloud_raw(&pc).unwrap() {
            out.push(names.iter().cloned().zip(values.unwrap()).collect());
        }
    }
    out
}

fn unknown(namespace: &str, name: &str) -> RecordName {
    RecordName::Unknown { namespace: namespace.into(), name: name.into() }
}

#[test]
fn e57_files_of_libe57format_read_and_come_back_whole() {
    for (file, points) in [
        ("e57/bunnyDouble.e57", 30_571),
        ("e57/bunnyFloat.e57", 30_571),
        ("e57/bunnyInt19.e57", 30_571),
        ("e57/tinyCartesianFloatRgb.e57", 2_090),
        ("e57/tiny_pc_and_images.e57", 2),
        ("e57/integer_intensity.e57", 2),
        // libE57Format's reproduction of an old reader bug: a valid file that libE57Format and pye57 read.
        ("e57/read_error.e57", 2_651),
    ] {
        let bytes = shared(file);
        let cloud = formats::decode(Format::E57, bytes.clone(), usize::MAX).unwrap();
        assert_eq!(cloud.points.len(), points, "{file}");
        let predicted = Predicted::for_cloud(&cloud);
        let written = formats::encode(Format::E57, &predicted.annotated(&cloud)).unwrap();
        let (before, after) = (raw_points(&bytes), raw_points(&written));
        assert_eq!(before.len(), after.len(), "{file}");
        for (i, (b, a)) in before.iter().zip(&after).enumerate() {
            for (name, value) in b {
                let kept = a.iter().find(|(n, _)| n == name).map(|(_, v)| v);
                assert_eq!(kept, Some(value), "{file} point {i} {name:?}");
            }
            let normal: Vec<&RecordValue> = ["normalX", "normalY", "normalZ"]
                .iter()
                .map(|n| &a.iter().find(|(r, _)| *r == unknown("nor", n)).unwrap().1)
                .collect();
            let expected = predicted.normals[i];
            assert_eq!(normal, expected.map(RecordValue::Single).iter().collect::<Vec<_>>(), "{file} point {i}");
        }
        let (r0, r1) =
            (E57Reader::new(Cursor::new(&bytes[..])).unwrap(), E57Reader::new(Cursor::new(&written[..])).unwrap());
        assert_eq!(r0.guid(), r1.guid());
        assert_eq!(r0.images().len(), r1.images().len(), "{file}: images kept");
        for (a, b) in r0.pointclouds().iter().zip(r1.pointclouds()) {
            assert_eq!((&a.guid, &a.name, &a.description), (&b.guid, &b.name, &b.description), "{file}");
            assert_eq!(format!("{:?}", a.transform), format!("{:?}", b.transform), "{file}: pose kept");
        }
    }
}

#[test]
fn e57_points_without_meaningful_coordinates_are_left_out_and_get_zero_normals() {
    let bytes = shared("e57/tiny_spherical.e57");
    let cloud = formats::decode(Format::E57, bytes.clone(), usize::MAX).unwrap();
    let all = raw_points(&bytes);
    let meaningful = all
        .iter()
        .filter(|p| p.iter().any(|(n, v)| *n == RecordName::SphericalInvalidState && *v == RecordValue::Integer(0)))
        .count();
    assert_eq!(cloud.points.len(), meaningful);
    assert!(meaningful < all.len(), "the file has invalid points");
    let predicted = Predicted::for_cloud(&cloud);
    let written = raw_points(&formats::encode(Format::E57, &predicted.annotated(&cloud)).unwrap());
    for p in &written {
        let invalid = p.iter().any(|(n, v)| *n == RecordName::SphericalInvalidState && *v != RecordValue::Integer(0));
        let x = &p.iter().find(|(n, _)| *n == unknown("nor", "normalX")).unwrap().1;
        let z = &p.iter().find(|(n, _)| *n == unknown("nor", "normalZ")).unwrap().1;
        if invalid {
            assert_eq!((x, z), (&RecordValue::Single(0.0), &RecordValue::Single(0.0)));
        }
    }
}

/// Two scans of a unit square around their sensors, each posed far from the file's origin and turned.
fn two_posed_scans() -> (Vec<u8>, [Transform; 2]) {
    let poses = [
        Transform {
            rotation: Quaternion { w: 1.0, x: 0.0, y: 0.0, z: 0.0 },
            translation: Translation { x: 5000.0, y: 20.0, z: 1.5 },
        },
        // Half a turn about z.
        Transform {
            rotation: Quaternion { w: 0.0, x: 0.0, y: 0.0, z: 1.0 },
            translation: Translation { x: 5003.0, y: 25.0, z: 1.5 },
        },
    ];
    let mut out = Cursor::new(Vec::new());
    let mut writer = E57Writer::new(&mut out, "{file}").unwrap();
    for (s, pose) in poses.iter().enumerate() {
        let double = || RecordDataType::Double { min: None, max: None };
        let prototype = vec![
            Record { name: RecordName::CartesianX, data_type: double() },
            Record { name: RecordName::CartesianY, data_type: double() },
            Record { name: RecordName::CartesianZ, data_type: double() },
            Record::INTENSITY_U16,
        ];
        let mut scan = writer.add_pointcloud(&format!("{{scan {s}}}"), prototype).unwrap();
        scan.set_transform(Some(pose.clone()));
        for i in 0..100 {
            // A wall 2 m in front of the sensor (local +x), facing it.
            let (u, v) = ((i % 10) as f64 * 0.1, (i / 10) as f64 * 0.1);
            scan.add_point(vec![
                RecordValue::Double(2.0),
                RecordValue::Double(u - 0.45),
                RecordValue::Double(v - 0.45),
                RecordValue::Integer(i),
            ])
            .unwrap();
        }
        scan.finalize().unwrap();
    }
    writer.finalize().unwrap();
    drop(writer);
    (out.into_inner(), poses)
}

#[test]
fn e57_scans_are_read_in_the_file_frame_with_their_sensors_and_written_back_in_their_own() {
    let (bytes, _) = two_posed_scans();
    let cloud = formats::decode(Format::E57, bytes.clone(), usize::MAX).unwrap();
    assert_eq!(cloud.points.len(), 200);
    assert_eq!(cloud.file.origin, [5002.0, 0.0, 0.0], "whole metres of the first point, where f32 needs it");
    let sensors = cloud.file.sensors.as_deref().unwrap();
    assert_eq!(sensors.positions, vec![[-2.0, 20.0, 1.5], [1.0, 25.0, 1.5]]);
    assert_eq!(sensors.of(0), [-2.0, 20.0, 1.5]);
    assert_eq!(sensors.of(150), [1.0, 25.0, 1.5]);
    // The second scan's wall is at local +x, turned half a turn: 2 m along file -x from its sensor.
    let p = cloud.points[100];
    assert!((p[0] + 1.0).abs() < 1e-4 && (p[1] - 25.45).abs() < 1e-4, "{p:?}");

    // Normals facing file -x for every point: the second scan's own frame sees them along +x.
    let normals = vec![[-1.0f32, 0.0, 0.0]; 200];
    let annotated = Annotated {
        points: &cloud.points,
        normals: Some(&normals),
        sharp: None,
        sharp_probability: None,
        orient_confidence: None,
        file: &cloud.file,
    };
    let written = raw_points(&formats::encode(Format::E57, &annotated).unwrap());
    let nx =
        |p: &Vec<(RecordName, RecordValue)>| p.iter().find(|(n, _)| *n == unknown("nor", "normalX")).unwrap().1.clone();
    assert_eq!(nx(&written[0]), RecordValue::Single(-1.0));
    assert_eq!(nx(&written[150]), RecordValue::Single(1.0));
}

#[test]
fn orienting_towards_sensors_faces_each_scan_its_own() {
    let (bytes, _) = two_posed_scans();
    let cloud = formats::decode(Format::E57, bytes, usize::MAX).unwrap();
    // Both walls' normals given facing away from their sensors.
    let mut normals: Vec<[f32; 3]> =
        (0..200).map(|i| if i < 100 { [1.0, 0.0, 0.0] } else { [-1.0, 0.0, 0.0] }).collect();
    let sensors = cloud.file.sensors.as_deref().unwrap();
    let confidence = geoattn::geometry::orient::orient_towards_sensors(&cloud.points, &mut normals, sensors);
    assert!(normals[..100].iter().all(|n| *n == [-1.0, 0.0, 0.0]));
    assert!(normals[100..].iter().all(|n| *n == [1.0, 0.0, 0.0]));
    assert!(confidence.iter().all(|&c| c > 0.8), "a wall 2 m ahead is seen nearly head-on");
}

fn las_records(bytes: &[u8]) -> (las::Header, Vec<u8>) {
    let mut reader = las::Reader::new(Cursor::new(bytes.to_vec())).unwrap();
    let data = reader.read_all().unwrap();
    (reader.header().clone(), data.raw_bytes().to_vec())
}

#[test]
fn las_and_laz_come_back_record_for_record_with_the_normals_as_extra_bytes() {
    for (file, format) in [
        ("las/autzen.las", Format::Las),
        ("las/autzen.laz", Format::Laz),
        ("las/extrabytes.laz", Format::Laz),
        ("las/32-1-472-150-76.laz", Format::Laz),
    ] {
        let bytes = shared(file);
        let cloud = formats::decode(format, bytes.clone(), usize::MAX).unwrap();
        let (header, records) = las_records(&bytes);
        assert_eq!(cloud.points.len() as u64, header.number_of_points(), "{file}");
        let predicted = Predicted::for_cloud(&cloud);
        for out_format in [Format::Las, Format::Laz] {
            let written = formats::encode(out_format, &predicted.annotated(&cloud)).unwrap();
            let (out_header, out_records) = las_records(&written);
            assert_eq!(out_header.point_format().is_compressed, out_format == Format::Laz);
            assert_eq!(out_header.transforms(), header.transforms(), "{file}: scales and offsets");
            assert_eq!(out_header.guid(), header.guid());
            assert_eq!(out_header.version(), header.version());
            let (old, new) = (header.point_format().len() as usize, out_header.point_format().len() as usize);
            assert_eq!(new, old + 3 * 4 + 1 + 4, "{file}: NormalX/Y/Z, Sharp, SharpProbability");
            for (i, (a, b)) in records.chunks_exact(old).zip(out_records.chunks_exact(new)).enumerate() {
                assert_eq!(a, &b[..old], "{file} record {i}");
                let f = |at: usize| f32::from_le_bytes(b[old + at..old + at + 4].try_into().unwrap());
                assert_eq!([f(0), f(4), f(8)], predicted.normals[i], "{file} record {i}");
                assert_eq!(b[old + 12], predicted.sharp[i] as u8);
                assert_eq!(f(13), predicted.probability[i]);
            }
            let kept: Vec<(String, u16)> = header
                .vlrs()
                .iter()
                .filter(|v| v.user_id != "laszip encoded")
                .map(|v| (v.user_id.clone(), v.record_id))
                .collect();
            let out: Vec<(String, u16)> = out_header.vlrs().iter().map(|v| (v.user_id.clone(), v.record_id)).collect();
            for vlr in &kept {
                assert!(out.contains(vlr), "{file}: VLR {vlr:?} kept");
            }
            let extra = out_header.vlrs().iter().find(|v| v.user_id == "LASF_Spec" && v.record_id == 4).unwrap();
            let names: Vec<String> = extra
                .data
                .chunks_exact(192)
                .map(|d| String::from_utf8_lossy(&d[4..36]).trim_end_matches('\0').to_string())
                .collect();
            assert!(
                names.ends_with(&["NormalX", "NormalY", "NormalZ", "Sharp", "SharpProbability"].map(String::from)),
                "{names:?}"
            );
        }
    }
}

#[test]
fn las_coordinates_far_from_zero_keep_their_centimetres() {
    let bytes = shared("las/autzen.las");
    let cloud = formats::decode(Format::Las, bytes.clone(), usize::MAX).unwrap();
    let mut reader = las::Reader::new(Cursor::new(bytes)).unwrap();
    let data = reader.read_all().unwrap();
    let annotated = Annotated {
        points: &cloud.points,
        normals: None,
        sharp: None,
        sharp_probability: None,
        orient_confidence: None,
        file: &cloud.file,
    };
    for (i, ((x, y), z)) in data.x().zip(data.y()).zip(data.z()).enumerate() {
        let p = annotated.position(i);
        assert!((p[0] - x).abs() < 1e-3 && (p[1] - y).abs() < 1e-3 && (p[2] - z).abs() < 1e-3, "{p:?} vs {x} {y} {z}");
    }
}

fn pcd(data: &str, body: &[u8]) -> Vec<u8> {
    let mut b = format!(
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\nWIDTH 3\nHEIGHT 1\nVIEWPOINT 1 2 3 1 0 0 0\nPOINTS 3\nDATA {data}\n"
    )
    .into_bytes();
    b.extend_from_slice(body);
    b
}

const PCD_POINTS: [[f32; 4]; 3] = [[0.0, 0.0, 0.0, 7.0], [f32::NAN, f32::NAN, f32::NAN, 8.0], [1.0, 0.5, -2.0, 9.0]];

#[test]
fn pcd_ascii_binary_and_compressed_keep_their_kind_fields_and_lines() {
    let binary: Vec<u8> = PCD_POINTS.iter().flatten().flat_map(|v| v.to_le_bytes()).collect();
    let ascii = "0 0 0 7\nnan nan nan 8\n1 0.5 -2 9.000\n";
    for (kind, body) in [("ascii", ascii.as_bytes().to_vec()), ("binary", binary.clone())] {
        let bytes = pcd(kind, &body);
        let cloud = formats::decode(Format::Pcd, bytes, usize::MAX).unwrap();
        assert_eq!(cloud.points, vec![[0.0, 0.0, 0.0], [1.0, 0.5, -2.0]], "{kind}: the invalid point is left out");
        assert_eq!(cloud.file.sensors.as_deref().unwrap().positions, vec![[1.0, 2.0, 3.0]], "{kind}: VIEWPOINT");
        let predicted = Predicted::for_cloud(&cloud);
        let written = formats::encode(Format::Pcd, &predicted.annotated(&cloud)).unwrap();
        let text = String::from_utf8_lossy(&written);
        assert!(text.contains("FIELDS x y z intensity normal_x normal_y normal_z sharp sharp_probability\n"), "{text}");
        assert!(text.contains("SIZE 4 4 4 4 4 4 4 1 4\n") && text.contains("TYPE F F F F F F F U F\n"));
        assert!(text.contains(&format!("DATA {kind}\n")) && text.contains("VIEWPOINT 1 2 3 1 0 0 0\n"));
        if kind == "ascii" {
            assert!(
                text.ends_with("0 0 0 7 0 0 1 1 0\nnan nan nan 8 nan nan nan 0 nan\n1 0.5 -2 9.000 0.6 0 -0.8 0 0.1\n"),
                "{text}"
            );
        } else {
            let body = &written[written.len() - 3 * 33..];
            assert_eq!(&body[..16], &binary[..16], "the first record's fields as read");
            assert_eq!(&body[66..82], &binary[32..48]);
        }
        // What was written reads back, predictions and all.
        assert_eq!(formats::decode(Format::Pcd, written, usize::MAX).unwrap().points, cloud.points);
    }
}

#[test]
fn pcd_compressed_round_trips_through_our_writer() {
    let binary: Vec<u8> = PCD_POINTS.iter().flatten().flat_map(|v| v.to_le_bytes()).collect();
    let cloud = formats::decode(Format::Pcd, pcd("binary", &binary), usize::MAX).unwrap();
    // Rewrite the header as binary_compressed with the columns LZF-packed by PCL's layout: a literal run each.
    let mut columns = Vec::new();
    for f in 0..4 {
        for p in PCD_POINTS {
            columns.extend_from_slice(&p[f].to_le_bytes());
        }
    }
    let mut packed = Vec::new();
    for run in columns.chunks(32) {
        packed.push((run.len() - 1) as u8);
        packed.extend_from_slice(run);
    }
    let mut body = (packed.len() as u32).to_le_bytes().to_vec();
    body.extend((columns.len() as u32).to_le_bytes());
    body.extend(packed);
    let compressed = formats::decode(Format::Pcd, pcd("binary_compressed", &body), usize::MAX).unwrap();
    assert_eq!(compressed.points, cloud.points);
    let predicted = Predicted::for_cloud(&compressed);
    let written = formats::encode(Format::Pcd, &predicted.annotated(&compressed)).unwrap();
    assert!(String::from_utf8_lossy(&written).contains("DATA binary_compressed\n"));
    assert_eq!(formats::decode(Format::Pcd, written, usize::MAX).unwrap().points, cloud.points);
}

#[test]
fn clouds_of_other_formats_become_new_scanner_files() {
    let points = vec![[636_000.25f32, 850_000.5, 10.0], [1.0, 2.0, 3.0]];
    let cloud = Cloud::plain(points.clone());
    let predicted = Predicted::for_cloud(&cloud);
    for format in [Format::E57, Format::Las, Format::Laz, Format::Pcd] {
        let written = formats::encode(format, &predicted.annotated(&cloud)).unwrap();
        let back = formats::decode(format, written, usize::MAX).unwrap();
        let annotated = Annotated {
            points: &back.points,
            normals: None,
            sharp: None,
            sharp_probability: None,
            orient_confidence: None,
            file: &back.file,
        };
        for (i, p) in points.iter().enumerate() {
            let q = annotated.position(i);
            for k in 0..3 {
                assert!((q[k] - p[k] as f64).abs() < 2e-3, "{format:?}: {q:?} vs {p:?}");
            }
        }
    }
}

fn refused(format: Format, bytes: Vec<u8>) -> Error {
    match formats::decode(format, bytes, 1_000_000) {
        Ok(cloud) => panic!("{format:?}: accepted {} points", cloud.points.len()),
        Err(e) => e,
    }
}

#[test]
fn bad_scanner_files_are_refused_with_what_is_wrong() {
    let e = refused(Format::E57, shared("e57/corrupt_crc.e57"));
    assert!(matches!(e, Error::Malformed { format: "E57", .. }) && e.to_string().contains("checksum"), "{e}");
    assert!(matches!(refused(Format::E57, shared("e57/empty_pc.e57")), Error::EmptyCloud));
    let bunny = shared("e57/bunnyFloat.e57");
    assert!(matches!(refused(Format::E57, bunny[..bunny.len() / 2].to_vec()), Error::Malformed { .. }));
    assert!(matches!(
        formats::decode(Format::E57, bunny, 1000),
        Err(Error::TooManyPoints { count: 30_571, max: 1000 })
    ));

    let las = shared("las/autzen.las");
    let e = refused(Format::Las, las[..las.len() - 100].to_vec());
    assert!(e.to_string().contains("106 points"), "truncated records: {e}");
    let mut lying = las.clone();
    lying[107..111].copy_from_slice(&4_000_000_000u32.to_le_bytes());
    assert!(matches!(refused(Format::Las, lying.clone()), Error::TooManyPoints { .. }));
    assert!(
        matches!(formats::decode(Format::Las, lying, usize::MAX), Err(Error::Malformed { .. })),
        "checked against the body"
    );
    let mut unknown_format = las.clone();
    unknown_format[104] = 42;
    assert!(refused(Format::Las, unknown_format).to_string().contains("point format 42"));
    let laz = shared("las/autzen.laz");
    assert!(matches!(refused(Format::Laz, laz[..laz.len() * 2 / 3].to_vec()), Error::Malformed { .. }));

    let mut lying_pcd = pcd("binary", &[0u8; 48]);
    for (field, lie) in [("POINTS 3", "POINTS 9999999"), ("WIDTH 3", "WIDTH 9999999")] {
        let at = String::from_utf8_lossy(&lying_pcd).find(field).unwrap();
        lying_pcd.splice(at..at + field.len(), lie.bytes());
    }
    assert!(refused(Format::Pcd, lying_pcd).to_string().contains("9999999 points"));
    let mut huge = (u32::MAX).to_le_bytes().to_vec();
    huge.extend(48u32.to_le_bytes());
    assert!(refused(Format::Pcd, pcd("binary_compressed", &huge)).to_string().contains("compressed bytes"));
    let e = refused(Format::Pcd, pcd("ascii", b"0 0 0 7\n1 1\n2 2 2 2\n"));
    assert!(e.to_string().contains("line 2"), "{e}");
}
