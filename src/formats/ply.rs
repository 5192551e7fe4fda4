//! PLY reader (ASCII, binary little- and big-endian) and binary little-endian writer.
//!
//! The reader takes the `vertex` element's `x`, `y`, `z` (any scalar type) and ignores every other property
//! and element; elements before `vertex` (rare, but legal) are skipped over, lists included. Every declared
//! count is checked against the body's size before anything is read, so the work done is bounded by the
//! bytes received whatever the header claims. The writer
//! produces what MeshLab and CloudCompare open: `x y z nx ny nz` floats, `sharp` uchar and
//! `sharp_probability` float, the last two only when known.

use crate::error::{Error, Result, clip};
use crate::formats::Annotated;
use crate::formats::records::FixedRecords;
use crate::geometry::Point;

const FORMAT: &str = "PLY";

fn bad(message: impl Into<String>) -> Error {
    Error::malformed(FORMAT, message)
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Encoding {
    Ascii,
    BinaryLe,
    BinaryBe,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Scalar {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl Scalar {
    fn parse(name: &str) -> Result<Self> {
        Ok(match name {
            "char" | "int8" => Scalar::I8,
            "uchar" | "uint8" => Scalar::U8,
            "short" | "int16" => Scalar::I16,
            "ushort" | "uint16" => Scalar::U16,
            "int" | "int32" => Scalar::I32,
            "uint" | "uint32" => Scalar::U32,
            "float" | "float32" => Scalar::F32,
            "double" | "float64" => Scalar::F64,
            other => return Err(bad(format!("unknown property type `{other}`"))),
        })
    }

    pub(crate) fn size(self) -> usize {
        match self {
            Scalar::I8 | Scalar::U8 => 1,
            Scalar::I16 | Scalar::U16 => 2,
            Scalar::I32 | Scalar::U32 | Scalar::F32 => 4,
            Scalar::F64 => 8,
        }
    }

    pub(crate) fn read(self, b: &[u8], le: bool) -> f64 {
        macro_rules! num {
            ($t:ty, $n:expr) => {{
                let a: [u8; $n] = b[..$n].try_into().unwrap();
                (if le { <$t>::from_le_bytes(a) } else { <$t>::from_be_bytes(a) }) as f64
            }};
        }
        match self {
            Scalar::I8 => b[0] as i8 as f64,
            Scalar::U8 => b[0] as f64,
            Scalar::I16 => num!(i16, 2),
            Scalar::U16 => num!(u16, 2),
            Scalar::I32 => num!(i32, 4),
            Scalar::U32 => num!(u32, 4),
            Scalar::F32 => num!(f32, 4),
            Scalar::F64 => num!(f64, 8),
        }
    }
}

#[derive(Debug, Clone)]
enum Property {
    Scalar { name: String, ty: Scalar },
    List { count: Scalar, item: Scalar },
}

#[derive(Debug, Clone)]
struct Element {
    name: String,
    count: usize,
    properties: Vec<Property>,
}

struct Header {
    encoding: Encoding,
    elements: Vec<Element>,
    body_offset: usize,
}

fn parse_header(bytes: &[u8]) -> Result<Header> {
    if !bytes.starts_with(b"ply") {
        return Err(bad("missing the `ply` magic line"));
    }
    let end = find(bytes, b"\nend_header").ok_or_else(|| bad("no `end_header` line"))? + 1;
    let mut body_offset = end + b"end_header".len();
    match bytes.get(body_offset..body_offset + 2) {
        Some([b'\r', b'\n']) => body_offset += 2,
        _ if bytes.get(body_offset) == Some(&b'\n') => body_offset += 1,
        _ if body_offset == bytes.len() => {}
        _ => return Err(bad("`end_header` must end its line")),
    }
    let text = std::str::from_utf8(&bytes[..end]).map_err(|_| bad("the header is not ASCII text"))?;
    let mut encoding = None;
    let mut elements: Vec<Element> = Vec::new();
    for (n, line) in text.lines().enumerate().skip(1) {
        let words: Vec<&str> = line.split_ascii_whitespace().collect();
        let at = |what: &str| bad(format!("header line {}: {what}: `{}`", n + 1, line.trim()));
        match words.as_slice() {
            [] => {}
            ["comment", ..] | ["obj_info", ..] => {}
            ["format", f, _version] => {
                encoding = Some(match *f {
                    "ascii" => Encoding::Ascii,
                    "binary_little_endian" => Encoding::BinaryLe,
                    "binary_big_endian" => Encoding::BinaryBe,
                    _ => return Err(at("unknown format")),
                })
            }
            ["element", name, count] => {
                let count = count.parse().map_err(|_| at("bad element count"))?;
                elements.push(Element { name: name.to_string(), count, properties: Vec::new() });
            }
            ["property", "list", count, item, _name] => {
                let element = elements.last_mut().ok_or_else(|| at("property before any element"))?;
                let (count, item) = (Scalar::parse(count)?, Scalar::parse(item)?);
                if matches!(count, Scalar::F32 | Scalar::F64) {
                    return Err(at("list counts must be integers"));
                }
                element.properties.push(Property::List { count, item });
            }
            ["property", ty, name] => {
                let element = elements.last_mut().ok_or_else(|| at("property before any element"))?;
                element.properties.push(Property::Scalar { name: name.to_string(), ty: Scalar::parse(ty)? });
            }
            _ => return Err(at("unrecognised header line")),
        }
    }
    let encoding = encoding.ok_or_else(|| bad("no `format` line"))?;
    Ok(Header { encoding, elements, body_offset })
}

fn find(haystack: &[u8], needle: &[u8]) -> Option<usize> {
    haystack.windows(needle.len()).position(|w| w == needle)
}

/// Reads values one at a time from either body encoding.
enum Body<'a> {
    Ascii(std::str::SplitAsciiWhitespace<'a>),
    Binary { bytes: &'a [u8], pos: usize, le: bool },
}

impl Body<'_> {
    fn next(&mut self, ty: Scalar) -> Result<f64> {
        match self {
            Body::Ascii(tokens) => {
                let t = tokens.next().ok_or_else(|| bad("the body ends before all elements were read"))?;
                t.parse::<f64>().map_err(|_| bad(format!("`{}` is not a number", clip(t))))
            }
            Body::Binary { bytes, pos, le } => {
                let end = *pos + ty.size();
                let b = bytes.get(*pos..end).ok_or_else(|| bad("the body ends before all elements were read"))?;
                *pos = end;
                Ok(ty.read(b, *le))
            }
        }
    }

    /// Skip a list property; only its length needs reading.
    fn skip_list(&mut self, count: Scalar, item: Scalar) -> Result<()> {
        let n = self.next(count)?;
        if !(0.0..=u32::MAX as f64).contains(&n) || n.fract() != 0.0 {
            return Err(bad(format!("invalid list length {n}")));
        }
        match self {
            Body::Binary { bytes, pos, .. } => {
                let end = (n as usize).checked_mul(item.size()).and_then(|len| pos.checked_add(len));
                *pos = end.filter(|&end| end <= bytes.len()).ok_or_else(|| bad("the body ends inside a list"))?;
            }
            Body::Ascii(_) => {
                for _ in 0..n as usize {
                    self.next(item)?;
                }
            }
        }
        Ok(())
    }

    fn remaining(&self) -> Option<usize> {
        match self {
            Body::Binary { bytes, pos, .. } => Some(bytes.len() - *pos),
            Body::Ascii(_) => None,
        }
    }
}

/// The fewest body bytes one instance of `element` can occupy. Binary: each scalar's size, and each list's
/// length field (an empty list). ASCII: one character and one separator per value, a list counting as its
/// length alone.
fn min_instance_bytes(element: &Element, encoding: Encoding) -> usize {
    element
        .properties
        .iter()
        .map(|p| match (encoding, p) {
            (Encoding::Ascii, _) => 2,
            (_, Property::Scalar { ty, .. }) => ty.size(),
            (_, Property::List { count, .. }) => count.size(),
        })
        .sum()
}

/// Refuse a header whose elements cannot all fit in `body_len` bytes, before any loop runs over a count.
fn check_counts_fit(header: &Header, body_len: usize) -> Result<()> {
    // The last ASCII value needs no separator after it.
    let available = if header.encoding == Encoding::Ascii { body_len + 1 } else { body_len };
    let mut needed = 0usize;
    for element in &header.elements {
        let total = element
            .count
            .checked_mul(min_instance_bytes(element, header.encoding))
            .and_then(|bytes| needed.checked_add(bytes));
        match total {
            Some(total) if total <= available => needed = total,
            _ => {
                return Err(bad(format!(
                    "the header declares {} `{}` elements, more than the {body_len}-byte body can hold",
                    element.count,
                    clip(&element.name)
                )));
            }
        }
    }
    Ok(())
}

/// Where the vertices of a binary PLY lie when every one has the same size (scalar properties only, and whatever
/// precedes them fixed-size too): what a reader that streams the file needs. `prefix` is the file's start, header
/// included; `None` for a file whose vertices cannot be read as fixed records (ASCII, lists among the vertex
/// properties or before them). Every element's count is checked against the `file_len` bytes as the whole-file reader
/// checks it.
pub(crate) fn fixed_records(prefix: &[u8], file_len: u64) -> Result<Option<FixedRecords>> {
    let header = parse_header(prefix)?;
    check_counts_fit(
        &header,
        usize::try_from(file_len.saturating_sub(header.body_offset as u64)).unwrap_or(usize::MAX),
    )?;
    let le = match header.encoding {
        Encoding::Ascii => return Ok(None),
        Encoding::BinaryLe => true,
        Encoding::BinaryBe => false,
    };
    let stride_of = |element: &Element| -> Option<usize> {
        element
            .properties
            .iter()
            .map(|p| match p {
                Property::Scalar { ty, .. } => Some(ty.size()),
                Property::List { .. } => None,
            })
            .sum()
    };
    let mut first = header.body_offset as u64;
    for element in &header.elements {
        let Some(stride) = stride_of(element) else { return Ok(None) };
        if element.name != "vertex" {
            let bytes = (element.count as u64).checked_mul(stride as u64).ok_or_else(|| bad("element too large"))?;
            first = first.checked_add(bytes).ok_or_else(|| bad("element too large"))?;
            continue;
        }
        let mut fields = [None; 3];
        let mut offset = 0;
        for p in &element.properties {
            if let Property::Scalar { name, ty } = p {
                if let Some(axis) = ["x", "y", "z"].iter().position(|a| a == name) {
                    fields[axis].get_or_insert((offset, *ty));
                }
                offset += ty.size();
            }
        }
        let [Some(x), Some(y), Some(z)] = fields else {
            return Err(bad("the vertex element has no scalar `x`, `y` and `z` properties"));
        };
        return Ok(Some(FixedRecords::plain(first, stride, element.count, [x, y, z], le)));
    }
    Err(bad("no `vertex` element"))
}

pub fn decode(bytes: &[u8], max_points: usize) -> Result<Vec<Point>> {
    let header = parse_header(bytes)?;
    let vertex_at =
        header.elements.iter().position(|e| e.name == "vertex").ok_or_else(|| bad("no `vertex` element"))?;
    let vertex = &header.elements[vertex_at];
    let slot = |axis: &str| {
        vertex
            .properties
            .iter()
            .position(|p| matches!(p, Property::Scalar { name, .. } if name == axis))
            .ok_or_else(|| bad(format!("the vertex element has no scalar `{axis}` property")))
    };
    let xyz = [slot("x")?, slot("y")?, slot("z")?];
    if vertex.count > max_points {
        return Err(Error::TooManyPoints { count: vertex.count, max: max_points });
    }

    let body = &bytes[header.body_offset..];
    check_counts_fit(&header, body.len())?;
    let mut reader = match header.encoding {
        Encoding::Ascii => Body::Ascii(
            std::str::from_utf8(body).map_err(|_| bad("an ASCII PLY body must be text"))?.split_ascii_whitespace(),
        ),
        Encoding::BinaryLe => Body::Binary { bytes: body, pos: 0, le: true },
        Encoding::BinaryBe => Body::Binary { bytes: body, pos: 0, le: false },
    };

    let read_instance = |reader: &mut Body, element: &Element, values: &mut [f64]| -> Result<()> {
        for (j, property) in element.properties.iter().enumerate() {
            match property {
                Property::Scalar { ty, .. } => values[j] = reader.next(*ty)?,
                Property::List { count, item, .. } => reader.skip_list(*count, *item)?,
            }
        }
        Ok(())
    };

    let mut scratch = Vec::new();
    // An element without properties has nothing to read, however many instances it declares.
    for element in header.elements[..vertex_at].iter().filter(|e| !e.properties.is_empty()) {
        scratch.resize(element.properties.len(), 0.0);
        for _ in 0..element.count {
            read_instance(&mut reader, element, &mut scratch)?;
        }
    }

    // With only scalars, a binary vertex block has a fixed size: check it before allocating.
    let stride: Option<usize> = vertex
        .properties
        .iter()
        .map(|p| match p {
            Property::Scalar { ty, .. } => Some(ty.size()),
            Property::List { .. } => None,
        })
        .sum();
    if let (Some(stride), Some(remaining)) = (stride, reader.remaining()) {
        if vertex.count.saturating_mul(stride) > remaining {
            return Err(bad(format!(
                "the header declares {} vertices ({} bytes) but the body has {remaining} bytes",
                vertex.count,
                vertex.count.saturating_mul(stride)
            )));
        }
    }

    let mut points = Vec::with_capacity(vertex.count);
    scratch.resize(vertex.properties.len(), 0.0);
    for _ in 0..vertex.count {
        read_instance(&mut reader, vertex, &mut scratch)?;
        points.push(xyz.map(|k| scratch[k] as f32));
    }
    Ok(points)
}

/// Binary little-endian PLY: `x y z` always, `nx ny nz` with normals, `sharp` (uchar) and
/// `sharp_probability` (float) with sharp labels, `orient_confidence` (float) with oriented normals.
pub fn encode(cloud: &Annotated<'_>) -> Vec<u8> {
    let header = encode_header(cloud, cloud.points.len());
    let mut out = Vec::with_capacity(header.len() + cloud.points.len() * record_bytes(cloud));
    out.extend_from_slice(header.as_bytes());
    encode_records(cloud, &mut out);
    out
}

/// Which properties each vertex of `cloud` gets.
struct Layout<'a> {
    wide: bool,
    scans: Option<&'a [u32]>,
    sharp: Option<(&'a [bool], &'a [f32])>,
}

fn layout<'a>(cloud: &Annotated<'a>) -> Layout<'a> {
    let m = cloud.points.len();
    Layout {
        // A cloud read less an origin is written in the file's own coordinates, which f32 may not hold.
        wide: cloud.file.origin != [0.0; 3],
        // Which scan of a multi-scan file each point came from.
        scans: cloud.file.sensors.as_deref().map(|s| &s.scan_of_point[..]).filter(|s| s.len() == m),
        sharp: cloud.sharp.zip(cloud.sharp_probability),
    }
}

/// The header of a file of `vertices` vertices with `cloud`'s properties (a streamed file's blocks all have the
/// same).
pub(crate) fn encode_header(cloud: &Annotated<'_>, vertices: usize) -> String {
    let Layout { wide, scans, sharp } = layout(cloud);
    let mut header =
        String::from("ply\nformat binary_little_endian 1.0\ncomment geoattn point normals and sharp features\n");
    let position = if wide { "double" } else { "float" };
    header +=
        &format!("element vertex {vertices}\nproperty {position} x\nproperty {position} y\nproperty {position} z\n");
    if scans.is_some() {
        header += "property uint scan\n";
    }
    if cloud.normals.is_some() {
        header += "property float nx\nproperty float ny\nproperty float nz\n";
    }
    if sharp.is_some() {
        header += "property uchar sharp\nproperty float sharp_probability\n";
    }
    if cloud.orient_confidence.is_some() {
        header += "property float orient_confidence\n";
    }
    header += "end_header\n";
    header
}

fn record_bytes(cloud: &Annotated<'_>) -> usize {
    let Layout { wide, scans, sharp } = layout(cloud);
    (if wide { 24 } else { 12 })
        + if scans.is_some() { 4 } else { 0 }
        + if cloud.normals.is_some() { 12 } else { 0 }
        + if sharp.is_some() { 5 } else { 0 }
        + if cloud.orient_confidence.is_some() { 4 } else { 0 }
}

/// Every vertex of `cloud`, as [`encode_header`] declares them, appended to `out`.
pub(crate) fn encode_records(cloud: &Annotated<'_>, out: &mut Vec<u8>) {
    let Layout { wide, scans, sharp } = layout(cloud);
    out.reserve(cloud.points.len() * record_bytes(cloud));
    for i in 0..cloud.points.len() {
        if wide {
            for c in cloud.position(i) {
                out.extend_from_slice(&c.to_le_bytes());
            }
        } else {
            for c in cloud.points[i] {
                out.extend_from_slice(&c.to_le_bytes());
            }
        }
        if let Some(scans) = scans {
            out.extend_from_slice(&scans[i].to_le_bytes());
        }
        if let Some(n) = cloud.normals {
            for c in n[i] {
                out.extend_from_slice(&c.to_le_bytes());
            }
        }
        if let Some((labels, prob)) = sharp {
            out.push(labels[i] as u8);
            out.extend_from_slice(&prob[i].to_le_bytes());
        }
        if let Some(confidence) = cloud.orient_confidence {
            out.extend_from_slice(&confidence[i].to_le_bytes());
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const ASCII: &str = "ply\nformat ascii 1.0\ncomment made by hand\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nproperty uchar red\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0 255\n1 0 0 0\n0 1 0.5 7\n3 0 1 2\n";

    #[test]
    fn ascii_with_extra_properties_and_faces() {
        let pts = decode(ASCII.as_bytes(), 100).unwrap();
        assert_eq!(pts, vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.5]]);
    }

    fn binary(le: bool) -> Vec<u8> {
        // A face element *before* the vertices, doubles for coordinates, an int property between them.
        let fmt = if le { "binary_little_endian" } else { "binary_big_endian" };
        let mut b = format!("ply\r\nformat {fmt} 1.0\r\nelement face 1\r\nproperty list uchar int vertex_indices\r\nelement vertex 2\r\nproperty double x\r\nproperty int id\r\nproperty double y\r\nproperty double z\r\nend_header\r\n").into_bytes();
        b.push(3);
        for v in [0i32, 1, 1] {
            b.extend(if le { v.to_le_bytes() } else { v.to_be_bytes() });
        }
        for (p, id) in [([1.5f64, 2.0, -3.0], 7i32), ([4.0, 5.0, 6.25], 8)] {
            b.extend(if le { p[0].to_le_bytes() } else { p[0].to_be_bytes() });
            b.extend(if le { id.to_le_bytes() } else { id.to_be_bytes() });
            for c in &p[1..] {
                b.extend(if le { c.to_le_bytes() } else { c.to_be_bytes() });
            }
        }
        b
    }

    #[test]
    fn binary_both_endians() {
        for le in [true, false] {
            assert_eq!(decode(&binary(le), 100).unwrap(), vec![[1.5, 2.0, -3.0], [4.0, 5.0, 6.25]]);
        }
    }

    #[test]
    fn written_file_reads_back() {
        let pts = [[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]];
        let normals = [[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]];
        let sharp = [false, true];
        let prob = [0.1, 0.9];
        let bytes = encode(&Annotated {
            points: &pts,
            normals: Some(&normals),
            sharp: Some(&sharp),
            sharp_probability: Some(&prob),
            orient_confidence: Some(&[0.5, 1.0]),
            file: &crate::formats::FileContext::PLAIN,
        });
        assert_eq!(decode(&bytes, 10).unwrap(), pts.to_vec());
        let header = String::from_utf8_lossy(&bytes[..bytes.len() - 2 * 33]).to_string();
        assert!(header.contains("property float nx") && header.contains("property uchar sharp"));
        assert!(header.ends_with("property float orient_confidence\nend_header\n"), "{header}");
        assert_eq!(bytes.len() - header.len(), 2 * 33);
        assert_eq!(bytes[bytes.len() - 4..], 1.0f32.to_le_bytes());
    }

    /// `decode` on its own thread, so that a header that makes it loop fails the test instead of hanging it.
    fn decode_within_a_minute(bytes: Vec<u8>) -> Result<Vec<Point>> {
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || tx.send(decode(&bytes, 1_000_000)));
        rx.recv_timeout(std::time::Duration::from_secs(60)).expect("decode loops over a count the body cannot hold")
    }

    fn message(r: Result<Vec<Point>>) -> String {
        match r {
            Err(e @ Error::Malformed { .. }) => e.to_string(),
            other => panic!("expected a malformed-PLY error, got {other:?}"),
        }
    }

    const XYZ: &str = "property float x\nproperty float y\nproperty float z\n";

    #[test]
    fn an_element_without_properties_is_not_looped_over() {
        for format in ["ascii", "binary_little_endian"] {
            let mut b =
                format!("ply\nformat {format} 1.0\nelement nothing {}\nelement vertex 1\n{XYZ}end_header\n", u64::MAX)
                    .into_bytes();
            if format == "ascii" {
                b.extend_from_slice(b"1 2 3\n");
            } else {
                b.extend([1f32, 2.0, 3.0].iter().flat_map(|c| c.to_le_bytes()));
            }
            assert_eq!(decode_within_a_minute(b).unwrap(), vec![[1.0, 2.0, 3.0]], "{format}");
        }
    }

    #[test]
    fn every_declared_count_must_fit_the_body() {
        let huge = 1u64 << 60;
        let cases = [
            // Before the vertices, scalars and lists, both encodings.
            format!(
                "ply\nformat ascii 1.0\nelement face {huge}\nproperty uchar a\nelement vertex 1\n{XYZ}end_header\n1 2 3\n"
            ),
            format!(
                "ply\nformat binary_big_endian 1.0\nelement face {huge}\nproperty list uchar int i\nelement vertex 1\n{XYZ}end_header\n"
            ),
            // The product overflows usize.
            format!(
                "ply\nformat binary_little_endian 1.0\nelement face {}\nproperty double a\nproperty double b\nelement vertex 1\n{XYZ}end_header\n",
                u64::MAX / 3
            ),
            // After the vertices too.
            format!(
                "ply\nformat ascii 1.0\nelement vertex 1\n{XYZ}element face {huge}\nproperty list uchar int i\nend_header\n1 2 3\n3 0 0 0\n"
            ),
        ];
        for case in cases {
            let m = message(decode_within_a_minute(case.clone().into_bytes()));
            assert!(m.contains("`face` elements") && m.contains("body can hold"), "{case:?}: {m}");
        }
        // Six ASCII values need at least 11 bytes: 5 bytes cannot hold two vertices.
        let short = format!("ply\nformat ascii 1.0\nelement vertex 2\n{XYZ}end_header\n1 2 3");
        assert!(message(decode(short.as_bytes(), 10)).contains("`vertex` elements"));
    }

    #[test]
    fn an_ascii_list_longer_than_the_body_ends_at_the_body() {
        let b = format!(
            "ply\nformat ascii 1.0\nelement face 1\nproperty list uint int i\nelement vertex 1\n{XYZ}end_header\n4294967295 1 2 3\n1 2 3\n"
        );
        assert!(message(decode_within_a_minute(b.into_bytes())).contains("ends before"));
    }

    #[test]
    fn errors_do_not_echo_long_tokens() {
        let token = "z".repeat(100_000);
        let b = format!("ply\nformat ascii 1.0\nelement vertex 1\n{XYZ}end_header\n1 2 {token}\n");
        let m = message(decode(b.as_bytes(), 10));
        assert!(m.len() < 200, "{} bytes", m.len());
    }

    #[test]
    fn malformed_inputs_are_errors_not_panics() {
        let good = binary(true);
        let cases: Vec<Vec<u8>> = vec![
            b"".to_vec(),
            b"plx\n".to_vec(),
            b"ply\nformat ascii 1.0\n".to_vec(),
            b"ply\nend_header\n".to_vec(),
            b"ply\nformat weird 1.0\nend_header\n".to_vec(),
            b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nend_header\n1 2\n".to_vec(),
            b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nend_header\n1 2 3\n".to_vec(),
            b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\n1 zz 3\n".to_vec(),
            b"ply\nformat ascii 1.0\nelement vertex 1\nproperty quad x\nend_header\n".to_vec(),
            b"ply\nformat ascii 1.0\nproperty float x\nend_header\n".to_vec(),
            b"ply\nformat binary_little_endian 1.0\nelement vertex 99999999\nproperty float x\nproperty float y\nproperty float z\nend_header\n".to_vec(),
            good[..good.len() - 5].to_vec(),
            good[..40].to_vec(),
        ];
        for (i, case) in cases.iter().enumerate() {
            let r = decode(case, 100_000_000);
            assert!(matches!(r, Err(Error::Malformed { .. })), "case {i}: {r:?}");
        }
        // Truncating anywhere never panics.
        for cut in 0..good.len() {
            let _ = decode(&good[..cut], 100);
        }
        assert!(matches!(decode(&good, 1), Err(Error::TooManyPoints { count: 2, max: 1 })));
    }
}
