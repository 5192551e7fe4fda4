//! PCL's PCD (0.5–0.7): `ascii`, `binary` and `binary_compressed` (LZF, fields column by column).
//!
//! A reader and writer of our own rather than `pcd-rs`: that crate allocates what a header declares before it
//! knows the body holds it (a compressed size, an uncompressed size), panics when a writer is dropped after an
//! error, and re-formats every value it reads; writing a user's file back needs its records byte for byte and
//! its ascii lines as they were. The format is a header of text lines and fixed-size records.
//!
//! Reading: `x`, `y`, `z` (any numeric type, count 1), less one origin ([`origin_near`]). A point with a
//! coordinate that is not finite is PCL's invalid point (an organised cloud's hole): it is left out of the
//! prediction. `VIEWPOINT`'s translation is the sensor position.
//!
//! Writing over a PCD that was read: every header line, field and record as read, in the same `DATA` kind, with
//! `normal_x normal_y normal_z` (PCL's `PointNormal` names), `sharp` (U 1), `sharp_probability` and
//! `orient_confidence` (F 4) added; fields of those names already in the file, of the same type, are
//! overwritten. A point left out gets NaN normals and probabilities (PCL's invalid value) and `sharp` 0. Writing
//! any other cloud: a binary PCD of `x y z` (F 4, or F 8 for a cloud read less a large origin) and the same fields.

use std::fmt::Write as _;
use std::sync::Arc;

use crate::error::{Error, Result, clip};
use crate::formats::{Annotated, Cloud, FileContext, Format, Sensors, Source, origin_near};

const FORMAT: &str = "PCD";
/// A record larger than this is no point cloud.
const MAX_RECORD_BYTES: usize = 1 << 16;
/// LZF cannot expand its input more than this (a 3-byte back-reference copies at most 264 bytes).
const LZF_MAX_EXPANSION: usize = 89;

fn bad(message: impl Into<String>) -> Error {
    Error::malformed(FORMAT, message)
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DataKind {
    Ascii,
    Binary,
    BinaryCompressed,
}

#[derive(Debug, Clone, PartialEq)]
struct Field {
    name: String,
    /// `I`, `U` or `F`.
    kind: u8,
    size: usize,
    count: usize,
}

impl Field {
    fn bytes(&self) -> usize {
        self.size * self.count
    }

    fn read(&self, b: &[u8]) -> f64 {
        let a = |n: usize| -> [u8; 8] {
            let mut x = [0u8; 8];
            x[..n].copy_from_slice(&b[..n]);
            x
        };
        match (self.kind, self.size) {
            (b'F', 4) => f32::from_le_bytes(b[..4].try_into().expect("4 bytes")) as f64,
            (b'F', _) => f64::from_le_bytes(a(8)),
            (b'U', 1) => b[0] as f64,
            (b'U', 2) => u16::from_le_bytes([b[0], b[1]]) as f64,
            (b'U', 4) => u32::from_le_bytes(b[..4].try_into().expect("4 bytes")) as f64,
            (b'U', _) => u64::from_le_bytes(a(8)) as f64,
            (_, 1) => b[0] as i8 as f64,
            (_, 2) => i16::from_le_bytes([b[0], b[1]]) as f64,
            (_, 4) => i32::from_le_bytes(b[..4].try_into().expect("4 bytes")) as f64,
            _ => i64::from_le_bytes(a(8)) as f64,
        }
    }
}

#[derive(Debug, Clone)]
struct Header {
    /// Every line up to and including `DATA`, as written.
    lines: Vec<String>,
    fields: Vec<Field>,
    points: usize,
    viewpoint: Option<[f64; 3]>,
    data: DataKind,
    body_offset: usize,
}

impl Header {
    fn record_bytes(&self) -> usize {
        self.fields.iter().map(Field::bytes).sum()
    }

    fn offset_of(&self, name: &str) -> Option<(usize, &Field)> {
        let mut at = 0;
        for f in &self.fields {
            if f.name == name {
                return Some((at, f));
            }
            at += f.bytes();
        }
        None
    }

    /// The index of `name` among the values of an ascii line.
    fn token_of(&self, name: &str) -> Option<usize> {
        let mut at = 0;
        for f in &self.fields {
            if f.name == name {
                return Some(at);
            }
            at += f.count;
        }
        None
    }

    fn parse(bytes: &[u8], max_points: usize) -> Result<Header> {
        let mut lines = Vec::new();
        let mut at = 0;
        let (mut names, mut sizes, mut kinds, mut counts) = (None, None, None, None);
        let (mut width, mut height, mut points, mut viewpoint, mut data) = (None, None, None, None, None);
        while data.is_none() {
            if at >= bytes.len() {
                return Err(bad("the header ends before its DATA line"));
            }
            let end = bytes[at..].iter().position(|&b| b == b'\n').map_or(bytes.len(), |e| at + e + 1);
            let line = std::str::from_utf8(&bytes[at..end]).map_err(|_| bad("the header is not text"))?;
            at = end;
            lines.push(line.trim_end_matches(['\r', '\n']).to_string());
            let content = line.split('#').next().unwrap_or("");
            let words: Vec<&str> = content.split_ascii_whitespace().collect();
            let Some((key, values)) = words.split_first() else { continue };
            let number = |v: &str, what: &str| -> Result<usize> {
                v.parse::<usize>().map_err(|_| bad(format!("{what} `{}` is not a count", clip(v))))
            };
            match key.to_ascii_uppercase().as_str() {
                "FIELDS" | "COLUMNS" => names = Some(values.iter().map(|s| s.to_string()).collect::<Vec<_>>()),
                "SIZE" => sizes = Some(values.iter().map(|v| number(v, "SIZE")).collect::<Result<Vec<_>>>()?),
                "TYPE" => kinds = Some(values.iter().map(|v| v.as_bytes()[0].to_ascii_uppercase()).collect::<Vec<_>>()),
                "COUNT" => counts = Some(values.iter().map(|v| number(v, "COUNT")).collect::<Result<Vec<_>>>()?),
                "WIDTH" => width = Some(number(values.first().copied().unwrap_or(""), "WIDTH")?),
                "HEIGHT" => height = Some(number(values.first().copied().unwrap_or(""), "HEIGHT")?),
                "POINTS" => points = Some(number(values.first().copied().unwrap_or(""), "POINTS")?),
                "VIEWPOINT" => {
                    let v: Vec<f64> = values
                        .iter()
                        .map(|v| v.parse::<f64>())
                        .collect::<std::result::Result<_, _>>()
                        .map_err(|_| bad("VIEWPOINT holds something other than numbers"))?;
                    match v.as_slice() {
                        [tx, ty, tz, ..] if v.len() == 7 && v.iter().all(|c| c.is_finite()) => {
                            viewpoint = Some([*tx, *ty, *tz])
                        }
                        _ => return Err(bad("VIEWPOINT needs seven finite numbers: tx ty tz qw qx qy qz")),
                    }
                }
                "DATA" => {
                    data = Some(match values.first().map(|v| v.to_ascii_lowercase()).as_deref() {
                        Some("ascii") => DataKind::Ascii,
                        Some("binary") => DataKind::Binary,
                        Some("binary_compressed") => DataKind::BinaryCompressed,
                        other => return Err(bad(format!("unknown DATA kind `{}`", clip(other.unwrap_or(""))))),
                    })
                }
                _ => {}
            }
        }
        let names = names.ok_or_else(|| bad("no FIELDS line"))?;
        let sizes = sizes.ok_or_else(|| bad("no SIZE line"))?;
        let kinds = kinds.ok_or_else(|| bad("no TYPE line"))?;
        let counts = counts.unwrap_or_else(|| vec![1; names.len()]);
        if sizes.len() != names.len() || kinds.len() != names.len() || counts.len() != names.len() {
            return Err(bad(format!(
                "{} FIELDS, {} SIZE, {} TYPE and {} COUNT entries",
                names.len(),
                sizes.len(),
                kinds.len(),
                counts.len()
            )));
        }
        let mut fields = Vec::with_capacity(names.len());
        let mut record = 0usize;
        for (((name, size), kind), count) in names.into_iter().zip(sizes).zip(kinds).zip(counts) {
            let valid = match kind {
                b'F' => size == 4 || size == 8,
                b'I' | b'U' => matches!(size, 1 | 2 | 4 | 8),
                _ => false,
            };
            if !valid {
                return Err(bad(format!("field `{}`: TYPE {} SIZE {size} is no PCD type", clip(&name), kind as char)));
            }
            record = record.saturating_add(size.saturating_mul(count));
            fields.push(Field { name, kind, size, count });
        }
        if record == 0 || record > MAX_RECORD_BYTES {
            return Err(bad(format!("a record of {record} bytes")));
        }
        let points = match (points, width.zip(height).map(|(w, h)| w.saturating_mul(h))) {
            (Some(p), Some(grid)) if p != grid => {
                // PCL refuses it too: an organised cloud's rows would not be its points.
                return Err(bad(format!("POINTS {p} is not WIDTH times HEIGHT ({grid})")));
            }
            (Some(p), _) | (None, Some(p)) => p,
            (None, None) => return Err(bad("neither POINTS nor WIDTH and HEIGHT")),
        };
        if points > max_points {
            return Err(Error::TooManyPoints { count: points, max: max_points });
        }
        let header =
            Header { lines, fields, points, viewpoint, data: data.expect("loop ends at DATA"), body_offset: at };
        for axis in ["x", "y", "z"] {
            match header.offset_of(axis) {
                Some((_, f)) if f.count == 1 => {}
                Some(_) => return Err(bad(format!("field `{axis}` has a COUNT other than 1"))),
                None => return Err(bad(format!("no `{axis}` field"))),
            }
        }
        Ok(header)
    }
}

/// The records, row by row, of a binary or compressed body; `None` for ascii.
fn binary_records(header: &Header, bytes: &[u8]) -> Result<Option<Vec<u8>>> {
    let body = &bytes[header.body_offset..];
    let record = header.record_bytes();
    let expected = header.points.checked_mul(record).ok_or_else(|| bad("POINTS times the record size overflows"))?;
    match header.data {
        DataKind::Ascii => Ok(None),
        DataKind::Binary => {
            if body.len() < expected {
                return Err(bad(format!(
                    "{} points of {record} bytes declared, {} bytes present",
                    header.points,
                    body.len()
                )));
            }
            Ok(Some(body[..expected].to_vec()))
        }
        DataKind::BinaryCompressed => {
            if body.len() < 8 {
                return Err(bad("a compressed body without its two sizes"));
            }
            let compressed = u32::from_le_bytes(body[..4].try_into().expect("4 bytes")) as usize;
            let uncompressed = u32::from_le_bytes(body[4..8].try_into().expect("4 bytes")) as usize;
            if compressed > body.len() - 8 {
                return Err(bad(format!("{compressed} compressed bytes declared, {} present", body.len() - 8)));
            }
            if uncompressed != expected {
                return Err(bad(format!(
                    "{uncompressed} uncompressed bytes declared for {} points of {record} bytes",
                    header.points
                )));
            }
            if uncompressed > compressed.saturating_mul(LZF_MAX_EXPANSION).saturating_add(64) {
                return Err(bad(format!("{compressed} compressed bytes cannot hold {uncompressed}")));
            }
            let columns = lzf_decompress(&body[8..8 + compressed], uncompressed)?;
            Ok(Some(transpose(&columns, &header.fields, header.points, false)))
        }
    }
}

/// Between the column-major layout of a compressed body and rows (`to_columns` the other way).
fn transpose(data: &[u8], fields: &[Field], points: usize, to_columns: bool) -> Vec<u8> {
    let record: usize = fields.iter().map(Field::bytes).sum();
    let mut out = vec![0u8; data.len()];
    let (mut column_start, mut in_record) = (0, 0);
    for f in fields {
        let n = f.bytes();
        for i in 0..points {
            let (column, row) = (column_start + i * n, i * record + in_record);
            let (from, to) = if to_columns { (row, column) } else { (column, row) };
            out[to..to + n].copy_from_slice(&data[from..from + n]);
        }
        column_start += n * points;
        in_record += n;
    }
    out
}

/// The data lines of an ascii body, `points` of them.
fn ascii_lines<'a>(header: &Header, bytes: &'a [u8]) -> Result<Vec<&'a str>> {
    let body = std::str::from_utf8(&bytes[header.body_offset..]).map_err(|_| bad("an ascii body that is not text"))?;
    let lines: Vec<&str> =
        body.lines().map(|l| l.trim_end_matches('\r')).filter(|l| !l.trim().is_empty()).take(header.points).collect();
    if lines.len() < header.points {
        return Err(bad(format!("{} points declared, {} lines present", header.points, lines.len())));
    }
    Ok(lines)
}

pub fn decode(bytes: Vec<u8>, max_points: usize) -> Result<Cloud> {
    let header = Header::parse(&bytes, max_points)?;
    let axes = ["x", "y", "z"].map(|a| header.offset_of(a).expect("checked by parse"));
    // Sized by what the body was found to hold, never by what the header declares.
    let mut positions: Vec<[f64; 3]> = Vec::new();
    match binary_records(&header, &bytes)? {
        Some(rows) => {
            positions.reserve_exact(rows.len() / header.record_bytes());
            for r in rows.chunks_exact(header.record_bytes()) {
                positions.push(axes.map(|(at, f)| f.read(&r[at..])));
            }
        }
        None => {
            let tokens = ["x", "y", "z"].map(|a| header.token_of(a).expect("checked by parse"));
            let values: usize = header.fields.iter().map(|f| f.count).sum();
            let lines = ascii_lines(&header, &bytes)?;
            positions.reserve_exact(lines.len());
            for (n, line) in lines.iter().enumerate() {
                let words: Vec<&str> = line.split_ascii_whitespace().collect();
                if words.len() != values {
                    return Err(bad(format!("data line {} has {} values, the fields {values}", n + 1, words.len())));
                }
                let value = |t: usize| -> Result<f64> {
                    words[t]
                        .parse::<f64>()
                        .map_err(|_| bad(format!("data line {}: `{}` is not a number", n + 1, clip(words[t]))))
                };
                positions.push([value(tokens[0])?, value(tokens[1])?, value(tokens[2])?]);
            }
        }
    }
    let first = positions.iter().find(|p| p.iter().all(|c| c.is_finite())).copied().unwrap_or([0.0; 3]);
    let origin = origin_near(first);
    let relative = |p: [f64; 3]| [0, 1, 2].map(|k| (p[k] - origin[k]) as f32);
    let points: Vec<_> = positions.into_iter().filter(|p| p.iter().all(|c| c.is_finite())).map(relative).collect();
    let sensors =
        header.viewpoint.map(|v| Arc::new(Sensors { positions: vec![relative(v)], scan_of_point: Vec::new() }));
    let source = Arc::new(Source { format: Format::Pcd, bytes });
    Ok(Cloud { points, file: FileContext { origin, sensors, source: Some(source) } })
}

/// A field geoattn adds: PCL's type letter and size, and its value for point `i` (`None`: left out).
#[derive(Debug, Clone, Copy)]
struct Added {
    name: &'static str,
    kind: u8,
    size: usize,
}

fn added(cloud: &Annotated<'_>) -> Vec<Added> {
    let float = |name| Added { name, kind: b'F', size: 4 };
    let mut out = Vec::new();
    if cloud.normals.is_some() {
        out.extend(["normal_x", "normal_y", "normal_z"].map(float));
    }
    if cloud.sharp.is_some() {
        out.push(Added { name: "sharp", kind: b'U', size: 1 });
    }
    if cloud.sharp_probability.is_some() {
        out.push(float("sharp_probability"));
    }
    if cloud.orient_confidence.is_some() {
        out.push(float("orient_confidence"));
    }
    out
}

enum Value {
    Float(f32),
    Byte(u8),
}

impl Value {
    fn of(cloud: &Annotated<'_>, field: &Added, i: Option<usize>) -> Value {
        let float = |v: Option<&[f32]>| Value::Float(i.zip(v).map_or(f32::NAN, |(i, v)| v[i]));
        match field.name {
            "normal_x" | "normal_y" | "normal_z" => {
                let axis = (field.name.as_bytes()[7] - b'x') as usize;
                Value::Float(i.zip(cloud.normals).map_or(f32::NAN, |(i, n)| n[i][axis]))
            }
            "sharp" => Value::Byte(i.zip(cloud.sharp).is_some_and(|(i, s)| s[i]) as u8),
            "sharp_probability" => float(cloud.sharp_probability),
            _ => float(cloud.orient_confidence),
        }
    }

    fn bytes(&self, out: &mut [u8]) {
        match self {
            Value::Float(v) => out[..4].copy_from_slice(&v.to_le_bytes()),
            Value::Byte(v) => out[0] = *v,
        }
    }

    fn text(&self) -> String {
        match self {
            Value::Float(v) if v.is_nan() => "nan".into(),
            Value::Float(v) => v.to_string(),
            Value::Byte(v) => v.to_string(),
        }
    }
}

pub fn encode(cloud: &Annotated<'_>) -> Result<Vec<u8>> {
    match cloud.source_of(&[Format::Pcd]) {
        Some(source) => encode_over(&source.bytes, cloud),
        None => Ok(encode_new(cloud)),
    }
}

fn encode_new(cloud: &Annotated<'_>) -> Vec<u8> {
    let m = cloud.points.len();
    let wide = cloud.file.origin != [0.0; 3];
    let fields = added(cloud);
    let (size, position_bytes) = if wide { (8, 24) } else { (4, 12) };
    let mut text = String::from("# .PCD v0.7 - Point Cloud Data file format (geoattn)\nVERSION 0.7\nFIELDS x y z");
    let mut sizes = format!("SIZE {size} {size} {size}");
    let mut kinds = String::from("TYPE F F F");
    for f in &fields {
        let _ = write!(text, " {}", f.name);
        let _ = write!(sizes, " {}", f.size);
        let _ = write!(kinds, " {}", f.kind as char);
    }
    let viewpoint = cloud.file.sensors.as_deref().filter(|s| s.positions.len() == 1).map(|s| s.positions[0]);
    let vp = viewpoint.map_or([0.0; 3], |v| [0, 1, 2].map(|k| v[k] as f64 + cloud.file.origin[k]));
    let counts = vec!["1"; 3 + fields.len()].join(" ");
    let _ = write!(
        text,
        "\n{sizes}\n{kinds}\nCOUNT {counts}\nWIDTH {m}\nHEIGHT 1\nVIEWPOINT {} {} {} 1 0 0 0\nPOINTS {m}\nDATA binary\n",
        vp[0], vp[1], vp[2]
    );
    let record = position_bytes + fields.iter().map(|f| f.size).sum::<usize>();
    let mut out = text.into_bytes();
    let start = out.len();
    out.resize(start + m * record, 0);
    for i in 0..m {
        let row = &mut out[start + i * record..start + (i + 1) * record];
        if wide {
            for (k, c) in cloud.position(i).iter().enumerate() {
                row[8 * k..8 * k + 8].copy_from_slice(&c.to_le_bytes());
            }
        } else {
            for (k, c) in cloud.points[i].iter().enumerate() {
                row[4 * k..4 * k + 4].copy_from_slice(&c.to_le_bytes());
            }
        }
        let mut at = position_bytes;
        for f in &fields {
            Value::of(cloud, f, Some(i)).bytes(&mut row[at..]);
            at += f.size;
        }
    }
    out
}

fn encode_over(bytes: &[u8], cloud: &Annotated<'_>) -> Result<Vec<u8>> {
    let header = Header::parse(bytes, usize::MAX)?;
    let axes = ["x", "y", "z"].map(|a| header.offset_of(a).expect("checked by parse"));
    // Where each added field goes: in place where the file has it with the same type, appended otherwise.
    let mut fields = header.fields.clone();
    let mut places = Vec::new();
    for f in added(cloud) {
        match header.offset_of(f.name) {
            Some((at, existing)) if existing.kind == f.kind && existing.size == f.size && existing.count == 1 => {
                places.push((f, at, header.token_of(f.name).expect("a field has a token")));
            }
            Some(_) => {
                return Err(Error::InvalidParameter {
                    name: "output",
                    message: format!("the file's `{}` field is of another type than geoattn's", f.name),
                });
            }
            None => {
                places.push((f, fields.iter().map(Field::bytes).sum(), fields.iter().map(|f| f.count).sum()));
                fields.push(Field { name: f.name.into(), kind: f.kind, size: f.size, count: 1 });
            }
        }
    }
    let new_fields = &fields[header.fields.len()..];
    let mut out = String::new();
    for line in &header.lines {
        let content = line.split('#').next().unwrap_or("");
        let key = content.split_ascii_whitespace().next().map(|k| k.to_ascii_uppercase());
        let extra: Vec<String> = match key.as_deref() {
            Some("FIELDS") | Some("COLUMNS") => new_fields.iter().map(|f| f.name.clone()).collect(),
            Some("SIZE") => new_fields.iter().map(|f| f.size.to_string()).collect(),
            Some("TYPE") => new_fields.iter().map(|f| (f.kind as char).to_string()).collect(),
            Some("COUNT") => new_fields.iter().map(|_| "1".to_string()).collect(),
            _ => Vec::new(),
        };
        out += content.trim_end();
        for e in extra {
            out.push(' ');
            out += &e;
        }
        if content.len() < line.len() {
            out += &line[content.len()..];
        }
        out.push('\n');
    }
    let mut out = out.into_bytes();
    let finite = |p: [f64; 3]| p.iter().all(|c| c.is_finite());
    let mut next = 0usize;
    let mut take = |seen: bool| -> Result<Option<usize>> {
        if !seen {
            return Ok(None);
        }
        next += 1;
        if next > cloud.points.len() {
            return Err(Error::Internal("the PCD file holds more points than were predicted".into()));
        }
        Ok(Some(next - 1))
    };
    match binary_records(&header, bytes)? {
        Some(rows) => {
            let (old, new) = (header.record_bytes(), fields.iter().map(Field::bytes).sum::<usize>());
            let mut records = vec![0u8; header.points * new];
            for (r, row) in rows.chunks_exact(old).enumerate() {
                let target = &mut records[r * new..(r + 1) * new];
                target[..old].copy_from_slice(row);
                let at = take(finite(axes.map(|(at, f)| f.read(&row[at..]))))?;
                for (f, offset, _) in &places {
                    Value::of(cloud, f, at).bytes(&mut target[*offset..]);
                }
            }
            if header.data == DataKind::Binary {
                out.extend_from_slice(&records);
            } else {
                let columns = lzf_compress(&transpose(&records, &fields, header.points, true));
                out.extend_from_slice(&(columns.len() as u32).to_le_bytes());
                out.extend_from_slice(&(records.len() as u32).to_le_bytes());
                out.extend_from_slice(&columns);
            }
        }
        None => {
            let tokens = ["x", "y", "z"].map(|a| header.token_of(a).expect("checked by parse"));
            for line in ascii_lines(&header, bytes)? {
                let mut words: Vec<String> = line.split_ascii_whitespace().map(str::to_owned).collect();
                let position = tokens.map(|t| words.get(t).and_then(|w| w.parse::<f64>().ok()).unwrap_or(f64::NAN));
                let at = take(finite(position))?;
                for (f, _, token) in &places {
                    let text = Value::of(cloud, f, at).text();
                    if *token < words.len() {
                        words[*token] = text;
                    } else {
                        words.push(text);
                    }
                }
                out.extend_from_slice(words.join(" ").as_bytes());
                out.push(b'\n');
            }
        }
    }
    if next != cloud.points.len() {
        return Err(Error::Internal("the PCD file holds fewer points than were predicted".into()));
    }
    Ok(out)
}

/// LZF as liblzf writes it: a control byte under 32 starts a run of that many plus one literals; above, its top
/// three bits (and a following byte when they are all set) give a back-reference's length less two, its low
/// five bits and the next byte the distance less one.
fn lzf_decompress(input: &[u8], expected: usize) -> Result<Vec<u8>> {
    let corrupt = |what: &str| bad(format!("compressed body: {what}"));
    let mut out = Vec::with_capacity(expected);
    let mut i = 0;
    while i < input.len() {
        let control = input[i] as usize;
        i += 1;
        if control < 32 {
            let run = control + 1;
            let literal = input.get(i..i + run).ok_or_else(|| corrupt("a literal run past the end"))?;
            if out.len() + run > expected {
                return Err(corrupt("more bytes than declared"));
            }
            out.extend_from_slice(literal);
            i += run;
        } else {
            let mut length = control >> 5;
            if length == 7 {
                length += *input.get(i).ok_or_else(|| corrupt("a reference past the end"))? as usize;
                i += 1;
            }
            let low = *input.get(i).ok_or_else(|| corrupt("a reference past the end"))? as usize;
            i += 1;
            let distance = ((control & 0x1f) << 8 | low) + 1;
            let length = length + 2;
            if distance > out.len() {
                return Err(corrupt("a reference before the start"));
            }
            if out.len() + length > expected {
                return Err(corrupt("more bytes than declared"));
            }
            let from = out.len() - distance;
            for k in 0..length {
                out.push(out[from + k]);
            }
        }
    }
    if out.len() != expected {
        return Err(corrupt(&format!("{} bytes where {expected} were declared", out.len())));
    }
    Ok(out)
}

/// Greedy LZF: back-references found through a hash of the next three bytes, literals in runs of up to 32.
fn lzf_compress(input: &[u8]) -> Vec<u8> {
    const HASH_BITS: u32 = 14;
    const MAX_DISTANCE: usize = 1 << 13;
    const MAX_LENGTH: usize = 264;
    let mut out = Vec::with_capacity(input.len() / 2 + 64);
    let mut table = vec![usize::MAX; 1 << HASH_BITS];
    let mut literals = 0usize;
    let flush = |out: &mut Vec<u8>, end: usize, literals: &mut usize| {
        let mut start = end - *literals;
        while start < end {
            let run = (end - start).min(32);
            out.push((run - 1) as u8);
            out.extend_from_slice(&input[start..start + run]);
            start += run;
        }
        *literals = 0;
    };
    let hash = |i: usize| {
        let v = u32::from(input[i]) << 16 | u32::from(input[i + 1]) << 8 | u32::from(input[i + 2]);
        (v.wrapping_mul(2654435761) >> (32 - HASH_BITS)) as usize
    };
    let mut i = 0;
    while i + 2 < input.len() {
        let h = hash(i);
        let candidate = table[h];
        table[h] = i;
        if candidate != usize::MAX
            && i - candidate <= MAX_DISTANCE
            && input[candidate..candidate + 3] == input[i..i + 3]
        {
            let most = MAX_LENGTH.min(input.len() - i);
            let mut length = 3;
            while length < most && input[candidate + length] == input[i + length] {
                length += 1;
            }
            flush(&mut out, i, &mut literals);
            let (code, distance) = (length - 2, i - candidate - 1);
            if code < 7 {
                out.push((code << 5 | distance >> 8) as u8);
            } else {
                out.push((7 << 5 | distance >> 8) as u8);
                out.push((code - 7) as u8);
            }
            out.push((distance & 0xff) as u8);
            i += length;
        } else {
            literals += 1;
            i += 1;
        }
    }
    literals += input.len() - i;
    flush(&mut out, input.len(), &mut literals);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lzf_round_trips() {
        let mut data: Vec<u8> = (0..5000u32).flat_map(|i| ((i / 7) as f32).to_le_bytes()).collect();
        data.extend(std::iter::repeat_n(9u8, 1000));
        data.extend((0..300u32).map(|i| (i.wrapping_mul(2654435761u32) >> 24) as u8));
        let packed = lzf_compress(&data);
        assert!(packed.len() < data.len() / 2, "{} of {}", packed.len(), data.len());
        assert_eq!(lzf_decompress(&packed, data.len()).unwrap(), data);
        assert_eq!(lzf_decompress(&lzf_compress(b"ab"), 2).unwrap(), b"ab");
        assert!(lzf_decompress(&[0x20, 0x05], 10).is_err(), "a reference before the start");
        assert!(lzf_decompress(&[3, 1, 2], 4).is_err(), "a literal run past the end");
    }
}
