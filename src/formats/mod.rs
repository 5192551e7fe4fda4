//! Point-cloud readers and writers. Pure functions over bytes: every reader validates what it reads and
//! returns an error naming the problem, never panics.
//!
//! The scanner formats (E57, LAS/LAZ, PCD) carry more than positions: their readers keep the file beside the
//! points ([`FileContext`]), and their writers give it back whole with the predictions added.

pub mod e57;
pub mod json;
pub mod las;
pub mod npy;
pub mod pcd;
pub mod ply;
pub mod raw;
pub mod records;
pub mod stream;
pub mod xyz;

use std::sync::Arc;

#[cfg(test)]
mod robustness_tests;

use crate::error::{Error, Result};
use crate::geometry::Point;

/// Input encodings the pipeline decodes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    /// `{"points": [[x, y, z], ...]}`
    Json,
    /// ASCII or binary (little/big endian) PLY with `x`, `y`, `z` vertex properties.
    Ply,
    /// Little-endian f32 `x, y, z` triples, nothing else.
    RawF32,
    /// NumPy `.npy`, float32 or float64, shape `[M, 3]`.
    Npy,
    /// Text, one `x y z` per line (PCPNet `.xyz`).
    Xyz,
    /// ASTM E57: one or more scans, each with its pose.
    E57,
    /// ASPRS LAS 1.0–1.4, any point format.
    Las,
    /// LAS compressed with LASzip.
    Laz,
    /// PCL's PCD 0.7: ascii, binary or binary_compressed.
    Pcd,
}

impl Format {
    pub fn from_content_type(content_type: &str) -> Option<Self> {
        let mime = content_type.split(';').next().unwrap_or("").trim().to_ascii_lowercase();
        match mime.as_str() {
            "application/json" => Some(Format::Json),
            "application/x-ply" | "application/ply" | "model/x-ply" => Some(Format::Ply),
            "application/octet-stream" => Some(Format::RawF32),
            "application/x-npy" | "application/npy" => Some(Format::Npy),
            "text/plain" | "text/x-xyz" | "chemical/x-xyz" => Some(Format::Xyz),
            E57_MIME => Some(Format::E57),
            LAS_MIME => Some(Format::Las),
            LAZ_MIME => Some(Format::Laz),
            PCD_MIME => Some(Format::Pcd),
            _ => None,
        }
    }

    pub fn from_extension(path: &std::path::Path) -> Option<Self> {
        let ext = path.extension()?.to_str()?.to_ascii_lowercase();
        match ext.as_str() {
            "ply" => Some(Format::Ply),
            "xyz" | "txt" | "pts" => Some(Format::Xyz),
            "npy" => Some(Format::Npy),
            "json" => Some(Format::Json),
            "bin" | "f32" | "raw" => Some(Format::RawF32),
            "e57" => Some(Format::E57),
            "las" => Some(Format::Las),
            "laz" => Some(Format::Laz),
            "pcd" => Some(Format::Pcd),
            _ => None,
        }
    }

    /// The media type an answer in this format is sent as (JSON's is the API's own).
    pub fn media_type(self) -> &'static str {
        match self {
            Format::Json => "application/json",
            Format::Ply => "application/x-ply",
            Format::RawF32 => "application/octet-stream",
            Format::Npy => "application/x-npy",
            Format::Xyz => "text/plain",
            Format::E57 => E57_MIME,
            Format::Las => LAS_MIME,
            Format::Laz => LAZ_MIME,
            Format::Pcd => PCD_MIME,
        }
    }

    /// The format's name, as its users write it.
    pub fn name(self) -> &'static str {
        match self {
            Format::Json => "JSON",
            Format::Ply => "PLY",
            Format::RawF32 => "raw float32",
            Format::Npy => "NPY",
            Format::Xyz => "xyz",
            Format::E57 => "E57",
            Format::Las => "LAS",
            Format::Laz => "LAZ",
            Format::Pcd => "PCD",
        }
    }

    /// The formats a file holds more in than positions: a cloud read from one is answered in it by default,
    /// everything it held given back.
    pub fn is_scanner_file(self) -> bool {
        matches!(self, Format::E57 | Format::Las | Format::Laz | Format::Pcd)
    }
}

pub const E57_MIME: &str = "model/e57";
pub const LAS_MIME: &str = "application/vnd.las";
pub const LAZ_MIME: &str = "application/vnd.laszip";
/// PCD has no registered type; this is the one geoattn reads and answers.
pub const PCD_MIME: &str = "application/x-pcd";

/// A decoded cloud: its points, and what its file said besides.
#[derive(Debug, Clone, Default)]
pub struct Cloud {
    /// In the file's frame less [`FileContext::origin`].
    pub points: Vec<Point>,
    pub file: FileContext,
}

impl Cloud {
    /// A cloud that is positions only, already in f32.
    pub fn plain(points: Vec<Point>) -> Self {
        Self { points, file: FileContext::PLAIN }
    }
}

/// What a file held beside the points the models read.
#[derive(Debug, Clone, Default)]
pub struct FileContext {
    /// Added back to every position written out: a file's coordinates (a geo-referenced LAS, a scan pose far from
    /// the file's origin) can be too large for f32 to keep their millimetres, so the points are read less this.
    pub origin: [f64; 3],
    /// Where each point was seen from, when the file says (E57 scan poses, a PCD `VIEWPOINT`).
    pub sensors: Option<Arc<Sensors>>,
    /// The file as it came, for a writer of its format to give back everything in it.
    pub source: Option<Arc<Source>>,
}

impl FileContext {
    /// Positions only: nothing to add back, no sensors, no file.
    pub const PLAIN: FileContext = FileContext { origin: [0.0; 3], sensors: None, source: None };
}

/// The sensor positions of a cloud's scans, in the points' frame (less the origin), and which scan each point
/// came from.
#[derive(Debug, Clone, PartialEq)]
pub struct Sensors {
    pub positions: Vec<Point>,
    /// One entry per point, an index into `positions`; empty when there is one scan.
    pub scan_of_point: Vec<u32>,
}

impl Sensors {
    /// The sensor point `i` was seen from.
    pub fn of(&self, i: usize) -> Point {
        self.positions[self.scan_of_point.get(i).map_or(0, |&s| s as usize)]
    }
}

/// A file read, kept for its writer.
#[derive(Debug)]
pub struct Source {
    pub format: Format,
    pub bytes: Vec<u8>,
}

/// Decode `bytes` as `format`, refusing clouds over `max_points` before allocating for them. A scanner file's
/// bytes are kept in the cloud's [`FileContext`] for its writer.
pub fn decode(format: Format, bytes: Vec<u8>, max_points: usize) -> Result<Cloud> {
    let cloud = match format {
        Format::Json => Cloud::plain(json::decode(&bytes)?),
        Format::Ply => Cloud::plain(ply::decode(&bytes, max_points)?),
        Format::RawF32 => Cloud::plain(raw::decode(&bytes, max_points)?),
        Format::Npy => Cloud::plain(npy::decode(&bytes, max_points)?),
        Format::Xyz => Cloud::plain(xyz::decode(&bytes, max_points)?),
        Format::E57 => e57::decode(bytes, max_points)?,
        Format::Las | Format::Laz => las::decode(bytes, max_points)?,
        Format::Pcd => pcd::decode(bytes, max_points)?,
    };
    validate(&cloud.points, max_points)?;
    Ok(cloud)
}

/// The positions only, for callers that need nothing else of the file.
pub fn decode_points(format: Format, bytes: Vec<u8>, max_points: usize) -> Result<Vec<Point>> {
    decode(format, bytes, max_points).map(|cloud| cloud.points)
}

/// Encode a cloud and its predictions as `format`. A scanner format written over a file of its own kind gives
/// that file back with the predictions added; over anything else it writes a new file of positions and
/// predictions.
pub fn encode(format: Format, cloud: &Annotated<'_>) -> Result<Vec<u8>> {
    Ok(match format {
        Format::Ply => ply::encode(cloud),
        Format::Xyz => xyz::encode(cloud),
        Format::Npy => npy::encode(cloud),
        Format::RawF32 | Format::Json => {
            return Err(Error::InvalidParameter {
                name: "output",
                message: format!("{} is an input format only here", format.media_type()),
            });
        }
        Format::E57 => e57::encode(cloud)?,
        Format::Las => las::encode(cloud, false)?,
        Format::Laz => las::encode(cloud, true)?,
        Format::Pcd => pcd::encode(cloud)?,
    })
}

/// The checks every cloud passes, whatever it came from: not empty, within the limit, all finite.
pub fn validate(points: &[Point], max_points: usize) -> Result<()> {
    if points.is_empty() {
        return Err(Error::EmptyCloud);
    }
    if points.len() > max_points {
        return Err(Error::TooManyPoints { count: points.len(), max: max_points });
    }
    check_finite(points, 0)
}

/// Every coordinate of `points` finite, or the first that is not: `first` is the index of `points[0]` in its cloud.
pub(crate) fn check_finite(points: &[Point], first: usize) -> Result<()> {
    for (i, p) in points.iter().enumerate() {
        if let Some(&value) = p.iter().find(|c| !c.is_finite()) {
            return Err(Error::NonFinite { index: first + i, value });
        }
    }
    Ok(())
}

/// A file of `bytes` in the temporary directory, named for the test (`what`) and this process.
#[cfg(test)]
pub(crate) fn test_file(what: &str, bytes: &[u8]) -> std::path::PathBuf {
    let path = std::env::temp_dir().join(format!("geoattn-{what}-{}", std::process::id()));
    std::fs::write(&path, bytes).unwrap();
    path
}

/// A cloud with its predictions, as the writers see it.
#[derive(Debug, Clone, Copy)]
pub struct Annotated<'a> {
    pub points: &'a [Point],
    pub normals: Option<&'a [Point]>,
    pub sharp: Option<&'a [bool]>,
    pub sharp_probability: Option<&'a [f32]>,
    pub orient_confidence: Option<&'a [f32]>,
    pub file: &'a FileContext,
}

impl<'a> Annotated<'a> {
    /// `points` of `file` with no predictions.
    pub fn positions(points: &'a [Point], file: &'a FileContext) -> Self {
        Self { points, normals: None, sharp: None, sharp_probability: None, orient_confidence: None, file }
    }

    /// Point `i` in the file's own coordinates.
    pub fn position(&self, i: usize) -> [f64; 3] {
        let p = self.points[i];
        [0, 1, 2].map(|k| p[k] as f64 + self.file.origin[k])
    }

    /// The file this cloud was read from, when it was of `format`'s kind.
    pub(crate) fn source_of(&self, kinds: &[Format]) -> Option<&Arc<Source>> {
        self.file.source.as_ref().filter(|s| kinds.contains(&s.format))
    }
}

/// Where a position far from zero is read less its origin: the first point, whole metres, so that what is
/// subtracted is exact and the rest fits f32's 24 bits with room.
pub(crate) fn origin_near(p: [f64; 3]) -> [f64; 3] {
    p.map(|c| if c.is_finite() && c.abs() > 1024.0 { c.round() } else { 0.0 })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn validation_names_the_problem() {
        assert!(matches!(validate(&[], 10), Err(Error::EmptyCloud)));
        assert!(matches!(validate(&[[0.0; 3]; 11], 10), Err(Error::TooManyPoints { count: 11, max: 10 })));
        let bad = [[0.0, 0.0, 0.0], [1.0, f32::NAN, 0.0]];
        assert!(matches!(validate(&bad, 10), Err(Error::NonFinite { index: 1, .. })));
        let inf = [[f32::INFINITY, 0.0, 0.0]];
        assert!(matches!(validate(&inf, 10), Err(Error::NonFinite { index: 0, .. })));
    }

    #[test]
    fn content_types() {
        assert_eq!(Format::from_content_type("application/json; charset=utf-8"), Some(Format::Json));
        assert_eq!(Format::from_content_type("application/x-ply"), Some(Format::Ply));
        assert_eq!(Format::from_content_type("image/png"), None);
    }
}
