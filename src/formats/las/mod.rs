//! ASPRS LAS 1.0–1.4 and LAZ over the `las` crate (LASzip through `laz`), every point format.
//!
//! Reading: the points' coordinates with the header's scales and offsets applied, less one origin
//! ([`origin_near`], from the first point) so that f32 keeps their millimetres. Before the crate reads
//! anything, [`Layout::check`] walks the header, every VLR and EVLR and the point records against the bytes
//! received, so that no size a header declares is allocated before the body is known to hold it.
//!
//! Writing over a LAS or LAZ that was read: the same header (version, point format, scales, offsets, GUID, CRS
//! and every VLR and EVLR), each point record byte for byte, with the predictions appended as extra-byte
//! dimensions described in the `LASF_Spec` extra-bytes VLR (record 4) under the names PDAL reads: `NormalX`,
//! `NormalY`, `NormalZ` (float), `Sharp` (uint8), `SharpProbability` and `OrientConfidence` (float). Dimensions
//! of those names already in the file, of the same type, are overwritten in place. Writing any other cloud: a
//! LAS 1.2, point format 0, millimetre-or-finer scale, offset at the cloud's origin, the scan of a multi-scan
//! source in `point_source_id`, and the same dimensions.

use std::io::Cursor;
use std::sync::Arc;

use las::{Builder, PointDataBuilder, Reader, Vlr, Writer};

use crate::error::{Error, Result};
use crate::formats::ply::Scalar;
use crate::formats::records::FixedRecords;
use crate::formats::{Annotated, Cloud, FileContext, Format, Source, origin_near};
use layout::{Layout, le_u16, le_u32, le_u64};

mod layout;
mod rewrite;
mod stream;

pub use rewrite::Rewrite;
pub use stream::LasStream;

const FORMAT: &str = "LAS";
const EXTRA_BYTES_USER: &str = "LASF_Spec";
const EXTRA_BYTES_RECORD: u16 = 4;
const DESCRIPTOR_LEN: usize = 192;
/// The bytes of point records handed to the writer at once: LASzip compresses a slab's whole chunks (50,000
/// points each) on every core, so a slab holds a few dozen of them.
const WRITE_BYTES: usize = 32 << 20;

/// A writer into memory, compressing on every core where the header says LAZ.
fn writer(header: las::Header) -> Result<Writer<Cursor<Vec<u8>>>> {
    let options = las::WriterOptions::default().with_laz_parallelism(las::LazParallelism::Yes);
    Writer::with_options(Cursor::new(Vec::new()), header, options).map_err(written)
}

/// Hands `bytes` (whole records of `format`, uncompressed) to `writer`, and empties it.
fn write_slab<W: std::io::Write + std::io::Seek + Send + Sync + 'static>(
    writer: &mut Writer<W>,
    mut format: las::point::Format,
    transforms: las::Vector<las::Transform>,
    bytes: &mut Vec<u8>,
) -> Result<()> {
    if bytes.is_empty() {
        return Ok(());
    }
    format.is_compressed = false;
    let data = PointDataBuilder::new()
        .with_format(format)
        .with_transforms(transforms)
        .build_from_bytes(std::mem::take(bytes))
        .map_err(written)?;
    writer.write_points(&data).map_err(written)
}

/// The bytes of point records read from the file and written back per step: a LAZ's count cannot be checked
/// against its compressed body, so a step is sized by this, not by the count.
const CHUNK_BYTES: usize = 1 << 20;

/// Points per step for records of `record_len` bytes.
fn chunk_points(record_len: usize) -> u64 {
    (CHUNK_BYTES / record_len.max(1)).max(1) as u64
}

fn bad(message: impl Into<String>) -> Error {
    Error::malformed(FORMAT, message)
}

fn crate_error(e: las::Error) -> Error {
    bad(e.to_string())
}

fn written(e: las::Error) -> Error {
    Error::Internal(format!("writing LAS: {e}"))
}

/// A source's bytes as the `las` reader wants them: owned and `'static`, shared rather than copied.
struct Shared(Arc<Source>);

impl AsRef<[u8]> for Shared {
    fn as_ref(&self) -> &[u8] {
        &self.0.bytes
    }
}

/// A reader decompressing on one thread: the parallel decompressor panics on damaged files the one-thread one
/// refuses (tests/fuzz_decoders.rs found one), and reading is a small part of a prediction.
fn reader(source: &Arc<Source>) -> Result<Reader> {
    Reader::with_options(Cursor::new(Shared(source.clone())), reader_options()).map_err(crate_error)
}

fn reader_options() -> las::ReaderOptions {
    las::ReaderOptions::default().with_laz_parallelism(las::LazParallelism::No)
}

/// The origin a cloud is read less: near its first point's coordinates (not the header's bounds, which may be
/// stale).
fn origin_of_first(chunk: &las::PointData) -> [f64; 3] {
    let first = |c: Option<f64>| c.unwrap_or(0.0);
    origin_near([first(chunk.x().next()), first(chunk.y().next()), first(chunk.z().next())])
}

/// The points of `chunk` less `origin`, in f32, appended to `out`.
fn extend_less(chunk: &las::PointData, origin: [f64; 3], out: &mut Vec<crate::geometry::Point>) {
    out.extend(
        chunk
            .x()
            .zip(chunk.y())
            .zip(chunk.z())
            .map(|((x, y), z)| [(x - origin[0]) as f32, (y - origin[1]) as f32, (z - origin[2]) as f32]),
    );
}

/// A LAS or LAZ on disk opened as [`decode`] opens a request's bytes: its sizes checked (reading only its header,
/// VLRs, EVLRs and LASzip tables), then read by the crate up to its first point. The file, its length, its layout
/// and the reader.
pub(crate) fn open_checked(path: &std::path::Path) -> Result<(std::fs::File, u64, Layout, Reader)> {
    let io = |e: std::io::Error| Error::InvalidParameter { name: "input", message: format!("{}: {e}", path.display()) };
    let file = std::fs::File::open(path).map_err(io)?;
    let len = file.metadata().map_err(io)?.len();
    let layout = Layout::check(&layout::OnDisk { file: &file, len }, usize::MAX)?;
    let read = std::io::BufReader::with_capacity(1 << 20, file.try_clone().map_err(io)?);
    let reader = Reader::with_options(read, reader_options()).map_err(crate_error)?;
    Ok((file, len, layout, reader))
}

/// Where the points of an uncompressed LAS file lie, for a reader that streams the file: every point format keeps
/// X, Y and Z as i32 in units of the header's scale from its offset, in the first 12 bytes of its record. `prefix` is
/// the file's start, header included; `None` for a compressed file (LAZ: read whole).
pub(crate) fn fixed_records(prefix: &[u8]) -> Result<Option<FixedRecords>> {
    let b = prefix;
    if b.len() < 227 || &b[..4] != b"LASF" {
        return Err(bad("not a LAS file: no `LASF` signature and 227-byte header"));
    }
    let (major, minor) = (b[24], b[25]);
    if major != 1 || minor > 4 {
        return Err(bad(format!("version {major}.{minor} is not LAS 1.0 to 1.4")));
    }
    if b[104] & 0xc0 != 0 {
        return Ok(None);
    }
    let header_size = le_u16(b, 94) as usize;
    let first = le_u32(b, 96) as u64;
    let stride = le_u16(b, 105) as usize;
    if header_size < 227 || first < header_size as u64 {
        return Err(bad(format!("a header of {header_size} bytes with the points at byte {first}")));
    }
    if stride < 12 {
        return Err(bad(format!("point records of {stride} bytes, under the 12 of X, Y and Z")));
    }
    let f64_at = |at: usize| f64::from_le_bytes(b[at..at + 8].try_into().expect("eight bytes"));
    let scale = [f64_at(131), f64_at(139), f64_at(147)];
    let shift = [f64_at(155), f64_at(163), f64_at(171)];
    if !scale.iter().chain(&shift).all(|v| v.is_finite()) || scale.contains(&0.0) {
        return Err(bad(format!("scale {scale:?} and offset {shift:?}: not finite, non-zero numbers")));
    }
    let mut count = le_u32(b, 107) as u64;
    if minor >= 4 {
        if header_size < 375 || b.len() < 375 {
            return Err(bad(format!("a LAS 1.4 header of {header_size} bytes (it has 375)")));
        }
        let extended = le_u64(b, 247);
        if extended != 0 {
            count = extended;
        }
    }
    let count = usize::try_from(count).map_err(|_| bad(format!("{count} points")))?;
    let fields = [(0, Scalar::I32), (4, Scalar::I32), (8, Scalar::I32)];
    Ok(Some(FixedRecords { first, stride, count, fields, little_endian: true, scale, shift }))
}

pub fn decode(bytes: Vec<u8>, max_points: usize) -> Result<Cloud> {
    let layout = Layout::check(&bytes[..], max_points)?;
    let source = Arc::new(Source { format: Format::Las, bytes });
    let mut reader = reader(&source)?;
    let mut origin = None;
    let mut points = Vec::new();
    let mut chunk = PointDataBuilder::new().for_header(reader.header()).build();
    let step = chunk_points(chunk.record_len());
    loop {
        let n = reader.fill_points(step, &mut chunk).map_err(crate_error)?;
        if n == 0 {
            break;
        }
        let origin = *origin.get_or_insert_with(|| origin_of_first(&chunk));
        extend_less(&chunk, origin, &mut points);
    }
    if points.len() as u64 != layout.points {
        return Err(bad(format!("{} points declared, {} present", layout.points, points.len())));
    }
    let origin = origin.unwrap_or([0.0; 3]);
    Ok(Cloud { points, file: FileContext { origin, sensors: None, source: Some(source) } })
}

/// An extra-bytes dimension geoattn adds.
#[derive(Debug, Clone, Copy)]
struct Added {
    name: &'static str,
    /// The LAS extra-bytes data type: 1 uint8, 9 float.
    data_type: u8,
    description: &'static str,
}

impl Added {
    fn size(self) -> usize {
        if self.data_type == 1 { 1 } else { 4 }
    }

    fn descriptor(self) -> [u8; DESCRIPTOR_LEN] {
        let mut d = [0u8; DESCRIPTOR_LEN];
        d[2] = self.data_type;
        d[4..4 + self.name.len()].copy_from_slice(self.name.as_bytes());
        let description = &self.description.as_bytes()[..self.description.len().min(32)];
        d[160..160 + description.len()].copy_from_slice(description);
        d
    }
}

fn added(cloud: &Annotated<'_>) -> Vec<Added> {
    let f = |name, description| Added { name, data_type: 9, description };
    let mut out = Vec::new();
    if cloud.normals.is_some() {
        out.push(f("NormalX", "unit normal, x (geoattn)"));
        out.push(f("NormalY", "unit normal, y (geoattn)"));
        out.push(f("NormalZ", "unit normal, z (geoattn)"));
    }
    if cloud.sharp.is_some() {
        out.push(Added { name: "Sharp", data_type: 1, description: "sharp-feature label (geoattn)" });
    }
    if cloud.sharp_probability.is_some() {
        out.push(f("SharpProbability", "sharp probability (geoattn)"));
    }
    if cloud.orient_confidence.is_some() {
        out.push(f("OrientConfidence", "normal sign confidence (geoattn)"));
    }
    out
}

/// The byte size of an extra-bytes data type (LAS 1.4 R15 table 24; 11–30 are the deprecated 2- and 3-arrays).
fn type_size(data_type: u8, options: u8) -> Option<usize> {
    const SIZES: [usize; 10] = [1, 1, 2, 2, 4, 4, 8, 8, 4, 8];
    match data_type {
        0 => Some(options as usize),
        1..=10 => Some(SIZES[data_type as usize - 1]),
        11..=20 => Some(2 * SIZES[data_type as usize - 11]),
        21..=30 => Some(3 * SIZES[data_type as usize - 21]),
        _ => None,
    }
}

/// An extra-bytes dimension the file describes.
struct Described {
    name: String,
    data_type: u8,
    /// Where it lies in a record's extra bytes.
    offset: usize,
}

/// The file's described extra-bytes dimensions, and the bytes they take together.
fn described(descriptors: &[u8]) -> Result<(Vec<Described>, usize)> {
    let mut out = Vec::new();
    let mut at = 0;
    for d in descriptors.chunks_exact(DESCRIPTOR_LEN) {
        let size = type_size(d[2], d[3]).ok_or_else(|| bad(format!("unknown extra-bytes data type {}", d[2])))?;
        let name = String::from_utf8_lossy(&d[4..36]).trim_end_matches('\0').to_string();
        out.push(Described { name, data_type: d[2], offset: at });
        at += size;
    }
    Ok((out, at))
}

/// The value bytes of point `i`'s predictions for one dimension, zero where it has none.
fn value(cloud: &Annotated<'_>, field: &Added, i: usize, out: &mut Vec<u8>) {
    let float = match field.name {
        "Sharp" => return out.push(cloud.sharp.is_some_and(|s| s[i]) as u8),
        "NormalX" | "NormalY" | "NormalZ" => {
            let axis = (field.name.as_bytes()[6] - b'X') as usize;
            cloud.normals.map_or(0.0, |n| n[i][axis])
        }
        "SharpProbability" => cloud.sharp_probability.map_or(0.0, |s| s[i]),
        _ => cloud.orient_confidence.map_or(0.0, |s| s[i]),
    };
    out.extend_from_slice(&float.to_le_bytes());
}

pub fn encode(cloud: &Annotated<'_>, compressed: bool) -> Result<Vec<u8>> {
    match cloud.source_of(&[Format::Las, Format::Laz]) {
        Some(source) => encode_over(source, cloud, compressed),
        None => encode_new(cloud, compressed),
    }
}

fn encode_over(source: &Arc<Source>, cloud: &Annotated<'_>, compressed: bool) -> Result<Vec<u8>> {
    let mut rewrite = Rewrite::new(&source.bytes[..], reader(source)?, cloud, compressed, Cursor::new(Vec::new()))?;
    rewrite.write(cloud)?;
    Ok(rewrite.finish()?.into_inner())
}

/// The rewrite of the LAS or LAZ at `input` (checked as [`decode`] checks a request's bytes) into `output`, adding
/// the predictions `shape` has: a block of points at a time, in the file's order.
pub fn rewrite_file(
    input: &std::path::Path,
    shape: &Annotated<'_>,
    compressed: bool,
    output: std::fs::File,
) -> Result<Rewrite<std::fs::File>> {
    let (file, len, _, reader) = open_checked(input)?;
    Rewrite::new(&layout::OnDisk { file: &file, len }, reader, shape, compressed, output)
}

fn encode_new(cloud: &Annotated<'_>, compressed: bool) -> Result<Vec<u8>> {
    let m = cloud.points.len();
    let (mut low, mut high) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
    for i in 0..m {
        let p = cloud.position(i);
        for k in 0..3 {
            low[k] = low[k].min(p[k]);
            high[k] = high[k].max(p[k]);
        }
    }
    let origin = if m == 0 { [0.0; 3] } else { [0, 1, 2].map(|k| ((low[k] + high[k]) / 2.0).round()) };
    let reach = (0..3).map(|k| (high[k] - origin[k]).abs().max((low[k] - origin[k]).abs())).fold(0.0f64, f64::max);
    // The finest power of ten from a micrometre at which the farthest coordinate fits an i32.
    let mut scale = 1e-6;
    while reach / scale > 2.0e9 {
        scale *= 10.0;
    }
    let fields = added(cloud);
    let mut builder = Builder::from((1, 2));
    builder.generating_software = "geoattn".into();
    builder.point_format.extra_bytes = fields.iter().map(|f| f.size() as u16).sum();
    builder.point_format.is_compressed = compressed;
    builder.transforms = las::Vector {
        x: las::Transform { scale, offset: origin[0] },
        y: las::Transform { scale, offset: origin[1] },
        z: las::Transform { scale, offset: origin[2] },
    };
    builder.vlrs.push(Vlr {
        user_id: EXTRA_BYTES_USER.into(),
        record_id: EXTRA_BYTES_RECORD,
        description: "Extra Bytes Record".into(),
        data: fields.iter().flat_map(|f| f.descriptor()).collect(),
    });
    let header = builder.into_header().map_err(written)?;
    let mut writer = writer(header)?;
    let scans = cloud.file.sensors.as_deref().map(|s| &s.scan_of_point[..]).filter(|s| s.len() == m);
    for i in 0..m {
        let p = cloud.position(i);
        let mut extra_bytes = Vec::new();
        for field in &fields {
            value(cloud, field, i, &mut extra_bytes);
        }
        let point = las::Point {
            x: p[0],
            y: p[1],
            z: p[2],
            point_source_id: scans.map_or(0, |s| s[i].min(u16::MAX as u32) as u16),
            extra_bytes,
            ..Default::default()
        };
        writer.write_point(point).map_err(written)?;
    }
    writer.into_inner().map(Cursor::into_inner).map_err(written)
}
