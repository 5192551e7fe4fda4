//! Property fuzzing of every decoder a client's bytes reach: whatever the input, a decoder answers points
//! or a 4xx-class error, never panics, never holds more heap than a fixed allowance plus a bound
//! proportional to the input, and never loops (a case over 30 s fails the run).
//!
//! Inputs come from structure-aware generators (valid headers and messages with counts, shapes and sizes
//! near the integer limits), half of them mutated byte-wise. Every case is rebuilt from its seed, so a
//! failure prints the command that replays it.
//!
//! Budget: `GEOATTN_FUZZ_ITERS` cases per target (10,000 by default, what CI runs), or `GEOATTN_FUZZ_SECS`
//! seconds per target; `GEOATTN_FUZZ_SEED` picks another stream of cases. A long run:
//!
//! ```text
//! GEOATTN_FUZZ_SECS=30 GEOATTN_FUZZ_SEED=$RANDOM nice -n 5 cargo test --release --test fuzz_decoders -- --nocapture --test-threads=1
//! ```

mod fuzz;

use fuzz::{Case, Target, json_gen, kserve_gen, npy_gen, ply_gen, scanner_gen, text_gen};
use geoattn::api::grpc::proto::inference as pb;
use geoattn::api::kserve::http_decode;
use geoattn::formats::{self, Format};
use geoattn::{Error, Result};

#[global_allocator]
static ALLOCATOR: fuzz::counting_alloc::Counting = fuzz::counting_alloc::Counting;

/// The server's own decode step for an encoded body; no point limit, so that only the bytes bound the work. The
/// server moves the body into the decoder; the copy made here counts one byte per input byte against each bound.
fn decode_as(format: Format, case: &Case) -> Result<usize> {
    formats::decode(format, case.bytes.clone(), usize::MAX).map(|cloud| cloud.points.len())
}

fn ply_target(name: &'static str, generate: fn(&mut fuzz::rng::Rng) -> Case) -> Target {
    // A binary vertex of three uchars is 3 bytes and decodes to a 12-byte point.
    Target {
        name,
        generate,
        decode: |c| decode_as(Format::Ply, c),
        bytes_per_input_byte: 5,
        fixed_bytes: fuzz::FIXED_BYTES,
    }
}

#[test]
fn ply_ascii() {
    fuzz::run(ply_target("ply_ascii", |rng| ply_gen::generate(rng, Some("ascii")).into()));
}

#[test]
fn ply_binary_little_endian() {
    fuzz::run(ply_target("ply_binary_little_endian", |rng| {
        ply_gen::generate(rng, Some("binary_little_endian")).into()
    }));
}

#[test]
fn ply_binary_big_endian() {
    fuzz::run(ply_target("ply_binary_big_endian", |rng| ply_gen::generate(rng, Some("binary_big_endian")).into()));
}

#[test]
fn xyz() {
    // "0 0 0\n" is 6 bytes for a 12-byte point, and the vector doubles as it grows.
    fuzz::run(Target {
        name: "xyz",
        generate: |rng| text_gen::xyz(rng).into(),
        decode: |c| decode_as(Format::Xyz, c),
        bytes_per_input_byte: 5,
        fixed_bytes: fuzz::FIXED_BYTES,
    });
}

#[test]
fn npy() {
    // Points are sized up front from the header, after checking the data holds them: 12 bytes per 12.
    fuzz::run(Target {
        name: "npy",
        generate: |rng| npy_gen::generate(rng).into(),
        decode: |c| decode_as(Format::Npy, c),
        bytes_per_input_byte: 2,
        fixed_bytes: fuzz::FIXED_BYTES,
    });
}

#[test]
fn raw_f32() {
    fuzz::run(Target {
        name: "raw_f32",
        generate: |rng| text_gen::raw(rng).into(),
        decode: |c| decode_as(Format::RawF32, c),
        bytes_per_input_byte: 2,
        fixed_bytes: fuzz::FIXED_BYTES,
    });
}

#[test]
fn json_points() {
    // "[0,0,0]," is 8 bytes for a 12-byte point, and the vector doubles as it grows.
    fuzz::run(Target {
        name: "json_points",
        generate: |rng| json_gen::cloud(rng).into(),
        decode: |c| decode_as(Format::Json, c),
        bytes_per_input_byte: 4,
        fixed_bytes: fuzz::FIXED_BYTES,
    });
}

#[test]
fn e57() {
    // The file is parsed through its pages (1 KiB each, CRC-checked) and its XML (a DOM of the section); the
    // points and the scans' raw values come after.
    fuzz::run(Target {
        name: "e57",
        generate: |rng| scanner_gen::e57(rng).into(),
        decode: |c| decode_as(Format::E57, c),
        bytes_per_input_byte: 16,
        // The crate's page reader, XML parser and per-field queues.
        fixed_bytes: 4 * fuzz::FIXED_BYTES,
    });
}

#[test]
fn las_and_laz() {
    fuzz::run(Target {
        name: "las_and_laz",
        generate: |rng| scanner_gen::las(rng).into(),
        decode: |c| {
            decode_as(if c.bytes.get(104).is_some_and(|f| f & 0x80 != 0) { Format::Laz } else { Format::Las }, c)
        },
        // A LAZ's chunk table: 16 bytes an entry, at most one entry a byte of the file.
        bytes_per_input_byte: 24,
        // One step of point records (`formats::las`: 1 MiB) and the LASzip reader's buffers (about 2 MiB
        // whatever the file declares).
        fixed_bytes: fuzz::FIXED_BYTES + (4 << 20),
    });
}

/// A file on disk streamed as `geoattn predict` reads one over its memory limit (opened, counted, read block by
/// block) against the same bytes decoded whole: the same points, or both refuse the file. The stream's errors are
/// the CLI's messages, not a client's status: they count as the file's fault.
fn stream_as(format: Format, name: &str, case: &Case) -> Result<usize> {
    use geoattn::formats::stream::PointFile;
    let path = std::env::temp_dir().join(format!("geoattn-fuzz-{}-{name}", std::process::id()));
    std::fs::write(&path, &case.bytes).map_err(|e| Error::Internal(e.to_string()))?;
    let streamed = (|| -> Result<Option<Vec<[f32; 3]>>> {
        let Some(mut file) = PointFile::open(&path, format)? else { return Ok(None) };
        file.count()?;
        let mut points = Vec::new();
        file.for_each_block(|_, block| {
            points.extend_from_slice(block);
            Ok(())
        })
        .map_err(|message| Error::Malformed { format: "stream", message })?;
        Ok(Some(points))
    })();
    let whole = formats::decode(format, case.bytes.clone(), usize::MAX).map(|cloud| cloud.points);
    match (streamed, whole) {
        (Ok(Some(s)), Ok(w)) if s != w => {
            Err(Error::Internal(format!("streamed {} points, whole {}", s.len(), w.len())))
        }
        (Ok(Some(s)), Ok(_)) => Ok(s.len()),
        // The whole decoder refuses an empty cloud; `geoattn predict` refuses one out of core as it counts it.
        (Ok(Some(s)), Err(Error::EmptyCloud)) if s.is_empty() => Err(Error::EmptyCloud),
        (Ok(Some(s)), Err(e)) => {
            Err(Error::Internal(format!("streamed {} points, the whole file refused: {e}", s.len())))
        }
        (Err(e), Ok(w)) => {
            Err(Error::Internal(format!("the stream refused ({e}), the whole file read {} points", w.len())))
        }
        (Err(e), Err(_)) => Err(e),
        (Ok(None), w) => w.map(|w| w.len()),
    }
}

#[test]
fn ply_streamed_from_disk() {
    fuzz::run(Target {
        name: "ply_streamed_from_disk",
        generate: |rng| {
            let format = if rng.chance(50) { "binary_little_endian" } else { "binary_big_endian" };
            ply_gen::generate(rng, Some(format)).into()
        },
        decode: |c| stream_as(Format::Ply, "ply", c),
        // The whole decoder's (5), and the streamed points beside it (4: a 3-byte vertex is a 12-byte point).
        bytes_per_input_byte: 9,
        // The header's prefix read (up to 1 MiB) and a block of points (3 MiB).
        fixed_bytes: fuzz::FIXED_BYTES + (4 << 20),
    });
}

#[test]
fn npy_streamed_from_disk() {
    fuzz::run(Target {
        name: "npy_streamed_from_disk",
        generate: |rng| npy_gen::generate(rng).into(),
        decode: |c| stream_as(Format::Npy, "npy", c),
        bytes_per_input_byte: 4,
        fixed_bytes: fuzz::FIXED_BYTES + (4 << 20),
    });
}

#[test]
fn las_and_laz_streamed_from_disk() {
    fuzz::run(Target {
        name: "las_and_laz_streamed_from_disk",
        generate: |rng| scanner_gen::las(rng).into(),
        decode: |c| stream_as(Format::Laz, "las", c),
        // The whole decoder's, as above.
        bytes_per_input_byte: 24,
        // A step of records (1 MiB), a block of points (3 MiB), the file's buffer (1 MiB) and the LASzip reader's.
        fixed_bytes: fuzz::FIXED_BYTES + (8 << 20),
    });
}

#[test]
fn e57_streamed_from_disk() {
    fuzz::run(Target {
        name: "e57_streamed_from_disk",
        generate: |rng| scanner_gen::e57(rng).into(),
        decode: |c| stream_as(Format::E57, "e57", c),
        bytes_per_input_byte: 16,
        // As above, with a block of points (3 MiB) and the file's buffer (1 MiB).
        fixed_bytes: 4 * fuzz::FIXED_BYTES + (4 << 20),
    });
}

#[test]
fn pcd() {
    // A compressed body decompresses to what POINTS declares, no more than LZF can expand what came.
    fuzz::run(Target {
        name: "pcd",
        generate: |rng| scanner_gen::pcd(rng).into(),
        decode: |c| decode_as(Format::Pcd, c),
        bytes_per_input_byte: 16,
        fixed_bytes: fuzz::FIXED_BYTES,
    });
}

#[test]
fn v1_predict_body() {
    fuzz::run(Target {
        name: "v1_predict_body",
        generate: |rng| json_gen::predict_body(rng).into(),
        decode: |c| {
            serde_json::from_slice::<geoattn::api::http::PredictBody>(&c.bytes)
                .map(|_| 0)
                .map_err(formats::json::json_error)
        },
        bytes_per_input_byte: 3,
        fixed_bytes: fuzz::FIXED_BYTES,
    });
}

fn v2_http(case: &Case) -> Result<usize> {
    let header_len = http_decode::header_length(case.header.as_deref(), case.bytes.len())?;
    http_decode::decode(&case.bytes, header_len).map(|(_, points)| points.len())
}

#[test]
fn kserve_v2_http_json() {
    fuzz::run(Target {
        name: "kserve_v2_http_json",
        generate: |rng| loop {
            let (bytes, header) = kserve_gen::http(rng);
            if header.is_none() {
                break Case { bytes, header };
            }
        },
        decode: v2_http,
        bytes_per_input_byte: 8,
        fixed_bytes: fuzz::FIXED_BYTES,
    });
}

#[test]
fn kserve_v2_http_binary() {
    fuzz::run(Target {
        name: "kserve_v2_http_binary",
        generate: |rng| loop {
            let (bytes, header) = kserve_gen::http(rng);
            if header.is_some() {
                break Case { bytes, header };
            }
        },
        decode: v2_http,
        bytes_per_input_byte: 8,
        fixed_bytes: fuzz::FIXED_BYTES,
    });
}

/// What the KServe gRPC service does with a message before any model runs: the codec's decoding (a failure is
/// INVALID_ARGUMENT), then the tensor checks of `InferenceService::infer` through the same functions.
fn kserve_grpc(case: &Case) -> Result<usize> {
    use geoattn::api::kserve::{f32_from_le, points_from_tensor};
    let mut request = geoattn::api::grpc_codec::decode_bounded::<pb::ModelInferRequest>(case.bytes.as_slice())
        .map_err(|e| Error::InvalidParameter { name: "message", message: e.message().to_string() })?;
    if request.inputs.len() != 1 || request.raw_input_contents.len() > request.inputs.len() {
        return Err(Error::InvalidParameter { name: "inputs", message: "one input, at most one raw".into() });
    }
    let input = request.inputs.swap_remove(0);
    let values = match request.raw_input_contents.pop() {
        Some(raw) => f32_from_le(&raw)?,
        None => input.contents.map(|c| c.fp32_contents).unwrap_or_default(),
    };
    let points = points_from_tensor(&input.name, &input.datatype, &input.shape, values)?;
    formats::validate(&points, usize::MAX)?;
    Ok(points.len())
}

#[test]
fn kserve_grpc_raw_input_contents() {
    fuzz::run(Target {
        name: "kserve_grpc_raw_input_contents",
        generate: |rng| kserve_gen::grpc(rng).into(),
        decode: kserve_grpc,
        bytes_per_input_byte: 8,
        // Up to the codec's limit of length-delimited fields, each decoded into an object of up to a few
        // hundred bytes (an empty `InferInputTensor` is 312), in vectors and maps that double as they grow.
        fixed_bytes: fuzz::FIXED_BYTES + geoattn::api::grpc_codec::MAX_LENGTH_DELIMITED * 1024,
    });
}

/// The memory bound above is only as good as the counting: a known allocation must show.
#[test]
fn the_allocator_counts_this_threads_peak() {
    let (len, peak) = fuzz::counting_alloc::peak_bytes_of(|| {
        let big = vec![1u8; 1 << 20];
        drop(vec![0u8; 1 << 10]);
        big.len()
    });
    assert!(peak >= len && peak < len + 4096, "peak {peak} for a 1 MiB vector");
}

/// The densest JSON tensor a client can send, one-digit numbers: its heap must stay proportional to its
/// bytes with the same bound the fuzz target holds.
#[test]
fn v2_json_tensor_of_one_digit_numbers_is_decoded_within_the_bound() {
    for nested in [false, true] {
        let m = 100_000;
        let data = if nested { vec!["[0,0,0]"; m].join(",") } else { vec!["0"; 3 * m].join(",") };
        let body =
            format!(r#"{{"inputs": [{{"name": "points", "datatype": "FP32", "shape": [{m}, 3], "data": [{data}]}}]}}"#);
        let (points, peak) = fuzz::counting_alloc::peak_bytes_of(|| v2_http(&Case::from(body.clone().into_bytes())));
        assert_eq!(points.unwrap(), m);
        let per_byte = peak as f64 / body.len() as f64;
        eprintln!("nested {nested}: {} bytes, peak {peak} ({per_byte:.1} per byte)", body.len());
        assert!(peak <= 8 * body.len() + fuzz::FIXED_BYTES, "nested {nested}: {per_byte:.1} heap bytes per input byte");
    }
}

/// A `/v1` body whose `outputs` list repeats an empty string: each 3-byte `"",` would be a 24-byte String.
#[test]
fn v1_outputs_list_is_refused_past_its_bound_while_reading() {
    let outputs = vec!["\"\""; 100_000].join(",");
    let body = format!(r#"{{"points": [[0, 0, 0]], "outputs": [{outputs}]}}"#);
    let (parsed, peak) = fuzz::counting_alloc::peak_bytes_of(|| {
        serde_json::from_slice::<geoattn::api::http::PredictBody>(body.as_bytes()).map(|_| ())
    });
    assert!(parsed.unwrap_err().to_string().contains("more than 16 items"));
    assert!(peak < fuzz::FIXED_BYTES, "{peak} heap bytes to refuse it");
}

/// Empty `inputs`, 2 bytes each on the wire, were each a few hundred heap bytes once decoded by prost.
#[test]
fn kserve_grpc_message_of_empty_inputs_is_refused_within_the_bound() {
    let case = Case::from([0x2a, 0x00].repeat(100_000));
    let (answer, peak) = fuzz::counting_alloc::peak_bytes_of(|| kserve_grpc(&case));
    assert!(matches!(answer, Err(Error::InvalidParameter { .. })), "{answer:?}");
    assert!(peak < fuzz::FIXED_BYTES, "{peak} heap bytes to refuse a {}-byte message", case.bytes.len());
}

/// A `/v1` `orient` of many one-digit numbers: serde's untagged enum copied it into a tree of ~40 heap
/// bytes per input byte before finding it was not an orientation.
#[test]
fn v1_long_orient_is_refused_without_copying_it() {
    let zeros = vec!["0"; 300_000].join(",");
    for orient in [format!(r#"{{"viewpoint": [{zeros}]}}"#), format!("[{zeros}]"), format!(r#"{{"a": [{zeros}]}}"#)] {
        let body = format!(r#"{{"points": [[0, 0, 0]], "orient": {orient}}}"#);
        let (parsed, peak) = fuzz::counting_alloc::peak_bytes_of(|| {
            serde_json::from_slice::<geoattn::api::http::PredictBody>(body.as_bytes()).map(|_| ())
        });
        assert!(parsed.is_err(), "{}", &orient[..20]);
        assert!(peak < fuzz::FIXED_BYTES, "{peak} heap bytes to refuse a {}-byte body", body.len());
    }
}
