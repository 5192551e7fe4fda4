//! A cloud on disk read a block of points at a time, whatever its format streams as: fixed records read by range
//! (binary PLY, NPY, uncompressed LAS), a LAZ decompressed from the start, an E57's scans in order.

use std::path::Path;

use super::records::RecordFile;
use super::{Format, Sensors, e57::E57Stream, las::LasStream};
use crate::error::Result;
use crate::geometry::Point;

/// An open file whose points stream.
#[derive(Debug)]
pub enum PointFile {
    Records(RecordFile),
    Las(LasStream),
    E57(E57Stream),
}

impl PointFile {
    /// Opens `path` as `format`; `None` where its points do not stream (a text format, an ASCII PLY, a
    /// Fortran-order NPY, a PCD): those are read whole.
    pub fn open(path: &Path, format: Format) -> Result<Option<Self>> {
        Ok(Some(match format {
            Format::Ply | Format::Npy => match RecordFile::open(path, format)? {
                Some(records) => Self::Records(records),
                None => return Ok(None),
            },
            // An uncompressed file, whatever its extension, is read by range; a compressed one from the start.
            Format::Las | Format::Laz => match RecordFile::open(path, Format::Las)? {
                Some(records) => Self::Records(records),
                None => Self::Las(LasStream::open(path)?),
            },
            Format::E57 => Self::E57(E57Stream::open(path)?),
            _ => return Ok(None),
        }))
    }

    /// The points the file holds; for an E57 whose scans may mark points invalid, until [`PointFile::count`], the
    /// records it declares (at least as many).
    pub fn len(&self) -> usize {
        match self {
            Self::Records(f) => f.len(),
            Self::Las(f) => f.len(),
            Self::E57(f) => f.len(),
        }
    }

    /// Counts the points where the file's header cannot say (an E57 whose scans may mark points invalid): the
    /// other methods then read them by index. A pass over the file there, nothing elsewhere.
    pub fn count(&mut self) -> Result<()> {
        match self {
            Self::E57(f) => f.count(),
            _ => Ok(()),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn path(&self) -> &Path {
        match self {
            Self::Records(f) => f.path(),
            Self::Las(f) => f.path(),
            Self::E57(f) => f.path(),
        }
    }

    /// The format the file is read as (a LAZ's records are `Laz`, however it is named).
    pub fn format(&self) -> Format {
        match self {
            Self::Records(f) => f.format(),
            Self::Las(_) => Format::Laz,
            Self::E57(_) => Format::E57,
        }
    }

    /// What every point was read less: added back to every position written out.
    pub fn origin(&self) -> [f64; 3] {
        match self {
            Self::Records(f) => f.origin(),
            Self::Las(f) => f.origin(),
            Self::E57(f) => f.origin(),
        }
    }

    /// The scans the file holds (an E57's); 0 for a format without scans.
    pub fn scans(&self) -> usize {
        match self {
            Self::E57(f) => f.scans(),
            _ => 0,
        }
    }

    /// Whether reading the points again costs more than reading a copy of them: a LAZ decompresses, an E57 decodes
    /// packets and turns every point by its pose.
    pub fn is_slow_to_read(&self) -> bool {
        !matches!(self, Self::Records(_))
    }

    /// Whether the file says where its points were seen from (an E57's scans).
    pub fn has_sensors(&self) -> bool {
        self.sensors_of(0, 0).is_some()
    }

    /// The sensors points `start..end` were seen from, as a whole-file read gives them for those points.
    pub fn sensors_of(&self, start: usize, end: usize) -> Option<Sensors> {
        match self {
            Self::E57(f) => f.sensors_of(start, end),
            _ => None,
        }
    }

    /// Every point in the file's order, a block at a time, each checked finite: `each(index of the block's first
    /// point, its points)`. A read's error names the file.
    pub fn for_each_block(
        &self,
        each: impl FnMut(usize, &[Point]) -> std::result::Result<(), String>,
    ) -> std::result::Result<(), String> {
        match self {
            Self::Records(f) => f.for_each_block(each),
            Self::Las(f) => f.for_each_block(each),
            Self::E57(f) => f.for_each_block(each),
        }
    }
}
