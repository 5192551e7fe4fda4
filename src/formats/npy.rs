//! NumPy `.npy`: read float32/float64 `[M, 3]` (C or Fortran order, either byte order; extra columns after
//! x, y, z are ignored, so this server's own `[M, 7]` output reads back); write float32 `[M, 7]`
//! (`x y z nx ny nz sharp_probability`).
//!
//! The format is a magic string, a Python-literal header dict and raw data. Only the three keys NumPy
//! writes are needed, so the header is parsed here rather than with a general Python-literal parser
//! (which would bring a grammar generator into the build).

use crate::error::{Error, Result};
use crate::formats::Annotated;
use crate::formats::ply::Scalar;
use crate::formats::records::FixedRecords;
use crate::geometry::Point;

const FORMAT: &str = "npy";
const MAGIC: &[u8] = b"\x93NUMPY";

fn bad(message: impl Into<String>) -> Error {
    Error::malformed(FORMAT, message)
}

#[derive(Debug, PartialEq)]
struct Header {
    /// 4 or 8 bytes per value.
    width: usize,
    little_endian: bool,
    fortran: bool,
    shape: Vec<u64>,
}

fn parse_header(bytes: &[u8]) -> Result<(Header, usize)> {
    if !bytes.starts_with(MAGIC) || bytes.len() < 10 {
        return Err(bad("not a .npy file (no \\x93NUMPY magic)"));
    }
    let (len, start) = match bytes[6] {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        2 | 3 if bytes.len() >= 12 => (u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize, 12),
        v => return Err(bad(format!("unsupported format version {v}"))),
    };
    let text = bytes.get(start..start + len).ok_or_else(|| bad("truncated header"))?;
    let text = std::str::from_utf8(text).map_err(|_| bad("the header is not text"))?;

    let value_of = |key: &str| -> Result<&str> {
        let at = text.find(&format!("'{key}'")).ok_or_else(|| bad(format!("the header has no '{key}'")))?;
        let rest = text[at + key.len() + 2..].trim_start();
        rest.strip_prefix(':').map(str::trim_start).ok_or_else(|| bad(format!("no value for '{key}'")))
    };
    let descr = value_of("descr")?;
    let descr =
        descr.strip_prefix('\'').and_then(|d| d.split('\'').next()).ok_or_else(|| bad("'descr' is not a string"))?;
    let (little_endian, width) = match descr {
        "<f4" | "|f4" | "=f4" => (true, 4),
        "<f8" | "|f8" | "=f8" => (true, 8),
        ">f4" => (false, 4),
        ">f8" => (false, 8),
        other => return Err(bad(format!("dtype {other} is not float32 or float64"))),
    };
    let fortran = match value_of("fortran_order")? {
        v if v.starts_with("True") => true,
        v if v.starts_with("False") => false,
        _ => return Err(bad("'fortran_order' is not True or False")),
    };
    let shape = value_of("shape")?;
    let shape =
        shape.strip_prefix('(').and_then(|s| s.split(')').next()).ok_or_else(|| bad("'shape' is not a tuple"))?;
    let shape = shape
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| s.trim_end_matches('L').parse::<u64>().map_err(|_| bad(format!("bad shape entry `{s}`"))))
        .collect::<Result<Vec<_>>>()?;
    Ok((Header { width, little_endian, fortran, shape }, start + len))
}

/// Where the rows of a C-order `[M, 3+]` array lie, for a reader that streams the file; `None` for a
/// Fortran-order one (its columns are not records). `prefix` is the file's start, header included.
pub(crate) fn fixed_records(prefix: &[u8]) -> Result<Option<FixedRecords>> {
    let (header, offset) = parse_header(prefix)?;
    let shape = &header.shape;
    if shape.len() != 2 || !(3..=64).contains(&shape[1]) {
        return Err(bad(format!("expected shape [M, 3], found {shape:?}")));
    }
    if header.fortran {
        return Ok(None);
    }
    let count = usize::try_from(shape[0]).map_err(|_| bad("too many rows"))?;
    let ty = if header.width == 4 { Scalar::F32 } else { Scalar::F64 };
    let w = header.width;
    Ok(Some(FixedRecords::plain(
        offset as u64,
        shape[1] as usize * w,
        count,
        [(0, ty), (w, ty), (2 * w, ty)],
        header.little_endian,
    )))
}

pub fn decode(bytes: &[u8], max_points: usize) -> Result<Vec<Point>> {
    let (header, offset) = parse_header(bytes)?;
    let shape = &header.shape;
    if shape.len() != 2 || !(3..=64).contains(&shape[1]) {
        return Err(bad(format!("expected shape [M, 3], found {shape:?}")));
    }
    let m = usize::try_from(shape[0]).map_err(|_| bad("too many rows"))?;
    if m > max_points {
        return Err(Error::TooManyPoints { count: m, max: max_points });
    }
    let cols = shape[1] as usize;
    let data = &bytes[offset..];
    let need = m.checked_mul(cols * header.width).ok_or_else(|| bad("too many rows"))?;
    if data.len() < need {
        return Err(bad(format!("the header declares {need} bytes of data, the file has {}", data.len())));
    }
    let value = |row: usize, col: usize| -> f32 {
        let i = if header.fortran { col * m + row } else { row * cols + col };
        let b = &data[i * header.width..(i + 1) * header.width];
        match (header.width, header.little_endian) {
            (4, true) => f32::from_le_bytes(b.try_into().unwrap()),
            (4, false) => f32::from_be_bytes(b.try_into().unwrap()),
            (_, true) => f64::from_le_bytes(b.try_into().unwrap()) as f32,
            (_, false) => f64::from_be_bytes(b.try_into().unwrap()) as f32,
        }
    };
    Ok((0..m).map(|i| [value(i, 0), value(i, 1), value(i, 2)]).collect())
}

/// The preamble of a version-1.0 `.npy` file holding a C-order `[rows, cols]` array of `descr` (e.g. `<f4`):
/// magic, version, header length and the header dict, padded so that the data start 64-byte aligned.
pub fn header(descr: &str, rows: usize, cols: usize) -> Vec<u8> {
    let mut dict = format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': ({rows}, {cols}), }}");
    while (MAGIC.len() + 4 + dict.len() + 1) % 64 != 0 {
        dict.push(' ');
    }
    dict.push('\n');
    let mut out = Vec::with_capacity(MAGIC.len() + 4 + dict.len());
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&[1, 0]);
    out.extend_from_slice(&(dict.len() as u16).to_le_bytes());
    out.extend_from_slice(dict.as_bytes());
    out
}

pub fn encode(cloud: &Annotated<'_>) -> Vec<u8> {
    let mut out = header("<f4", cloud.points.len(), COLUMNS);
    encode_rows(cloud, &mut out);
    out
}

/// Columns of the array [`encode`] writes.
pub(crate) const COLUMNS: usize = 7;

/// Every row of `cloud` appended to `out` (after a [`header`] of `("<f4", rows, COLUMNS)`).
pub(crate) fn encode_rows(cloud: &Annotated<'_>, out: &mut Vec<u8>) {
    let m = cloud.points.len();
    out.reserve(m * 4 * COLUMNS);
    for i in 0..m {
        // float32 columns: a cloud read less a large origin keeps f32's precision of its coordinates only.
        let p = cloud.position(i).map(|c| c as f32);
        let n = cloud.normals.map_or([0.0; 3], |n| n[i]);
        let s = cloud.sharp_probability.map_or(0.0, |s| s[i]);
        for v in [p[0], p[1], p[2], n[0], n[1], n[2], s] {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn npy(descr: &str, fortran: bool, shape: &str, data: &[u8]) -> Vec<u8> {
        let mut header = format!(
            "{{'descr': '{descr}', 'fortran_order': {}, 'shape': {shape}, }}",
            if fortran { "True" } else { "False" }
        );
        while (10 + header.len() + 1) % 64 != 0 {
            header.push(' ');
        }
        header.push('\n');
        let mut b = b"\x93NUMPY\x01\x00".to_vec();
        b.extend((header.len() as u16).to_le_bytes());
        b.extend(header.as_bytes());
        b.extend(data);
        b
    }

    #[test]
    fn float32_and_float64_c_and_fortran_both_byte_orders() {
        let vals = [1.0f32, 2.0, 3.0, 4.0, 5.0, 6.0];
        let f32s: Vec<u8> = vals.iter().flat_map(|v| v.to_le_bytes()).collect();
        let f32be: Vec<u8> = vals.iter().flat_map(|v| v.to_be_bytes()).collect();
        let f64s: Vec<u8> = vals.iter().flat_map(|&v| (v as f64).to_le_bytes()).collect();
        let want = vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]];
        assert_eq!(decode(&npy("<f4", false, "(2, 3)", &f32s), 10).unwrap(), want);
        assert_eq!(decode(&npy(">f4", false, "(2, 3)", &f32be), 10).unwrap(), want);
        assert_eq!(decode(&npy("<f8", false, "(2, 3)", &f64s), 10).unwrap(), want);
        assert_eq!(decode(&npy("<f4", true, "(2, 3)", &f32s), 10).unwrap(), vec![[1.0, 3.0, 5.0], [2.0, 4.0, 6.0]]);
        let wide: Vec<u8> = [1.0f32, 2.0, 3.0, 9.0, 4.0, 5.0, 6.0, 9.0].iter().flat_map(|v| v.to_le_bytes()).collect();
        assert_eq!(decode(&npy("<f4", false, "(2, 4)", &wide), 10).unwrap(), want);
    }

    #[test]
    fn malformed() {
        let f32s: Vec<u8> = [1.0f32; 6].iter().flat_map(|v| v.to_le_bytes()).collect();
        for (descr, shape) in [
            ("<f4", "(3, 2)"),
            ("<f4", "(6,)"),
            ("<i4", "(2, 3)"),
            ("<f4", "(4, 3)"),
            ("<f4", "(x, 3)"),
            ("<f4", "2, 3"),
        ] {
            assert!(
                matches!(decode(&npy(descr, false, shape, &f32s), 10), Err(Error::Malformed { .. })),
                "{descr} {shape}"
            );
        }
        assert!(matches!(decode(&npy("<f4", false, "(2, 3)", &f32s), 1), Err(Error::TooManyPoints { .. })));
        assert!(matches!(decode(b"not numpy", 10), Err(Error::Malformed { .. })));
        let good = npy("<f4", false, "(2, 3)", &f32s);
        for cut in 0..good.len() {
            let _ = decode(&good[..cut], 10);
        }
        let huge = npy("<f4", false, "(99999999999, 3)", &f32s);
        assert!(decode(&huge, usize::MAX).is_err(), "a lying header allocates nothing");
    }

    #[test]
    fn writes_m_by_7_that_reads_back() {
        let pts = [[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]];
        let normals = [[0.0, 0.0, 1.0], [0.0, 1.0, 0.0]];
        let bytes = encode(&Annotated {
            points: &pts,
            normals: Some(&normals),
            sharp: None,
            sharp_probability: None,
            orient_confidence: None,
            file: &crate::formats::FileContext::PLAIN,
        });
        let (header, offset) = parse_header(&bytes).unwrap();
        assert_eq!(header, Header { width: 4, little_endian: true, fortran: false, shape: vec![2, 7] });
        assert_eq!(offset % 64, 0);
        assert_eq!(bytes.len() - offset, 2 * 7 * 4);
        assert_eq!(decode(&bytes, 10).unwrap(), pts.to_vec());
    }
}
