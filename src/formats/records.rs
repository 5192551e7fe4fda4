//! Files whose points are fixed-size records — binary PLY whose vertices hold scalars only, C-order NPY — read a
//! range of points at a time, so that a cloud larger than memory streams through (`geoattn predict` out of core).

use std::fs::File;
use std::os::unix::fs::FileExt as _;
use std::path::{Path, PathBuf};

use rayon::prelude::*;

use super::ply::Scalar;
use super::{Format, npy, ply};
use crate::error::{Error, Result};
use crate::geometry::Point;

/// A file's header is read from at most this many bytes at its start.
const HEADER_BYTES: usize = 1 << 20;
/// Records read at a time by [`RecordFile::for_each_block`].
pub const BLOCK_POINTS: usize = 1 << 18;

/// Where a file's points lie: `count` records of `stride` bytes from byte `first`, each with its x, y and z at
/// an offset and of a type.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FixedRecords {
    pub(crate) first: u64,
    pub(crate) stride: usize,
    pub count: usize,
    pub(crate) fields: [(usize, Scalar); 3],
    pub(crate) little_endian: bool,
}

impl FixedRecords {
    fn point(&self, record: &[u8]) -> Point {
        self.fields.map(|(offset, ty)| ty.read(&record[offset..], self.little_endian) as f32)
    }
}

/// An open file of fixed records.
pub struct RecordFile {
    file: File,
    path: PathBuf,
    layout: FixedRecords,
}

impl RecordFile {
    /// Opens `path` as `format`; `None` where its points are not fixed records (a text format, an ASCII or
    /// Fortran-order file, a scanner format): those are read whole.
    pub fn open(path: &Path, format: Format) -> Result<Option<Self>> {
        let io =
            |e: std::io::Error| Error::InvalidParameter { name: "input", message: format!("{}: {e}", path.display()) };
        if !matches!(format, Format::Ply | Format::Npy) {
            return Ok(None);
        }
        let file = File::open(path).map_err(io)?;
        let length = file.metadata().map_err(io)?.len();
        let mut prefix = vec![0u8; HEADER_BYTES.min(length as usize)];
        file.read_exact_at(&mut prefix, 0).map_err(io)?;
        let layout = match format {
            Format::Ply => ply::fixed_records(&prefix)?,
            _ => npy::fixed_records(&prefix)?,
        };
        let Some(layout) = layout else { return Ok(None) };
        let need = (layout.count as u64).checked_mul(layout.stride as u64).and_then(|b| b.checked_add(layout.first));
        if need.is_none_or(|need| need > length) {
            return Err(Error::malformed(
                if format == Format::Ply { "PLY" } else { "npy" },
                format!("the header declares {} points, more than the {length}-byte file holds", layout.count),
            ));
        }
        Ok(Some(Self { file, path: path.to_path_buf(), layout }))
    }

    pub fn len(&self) -> usize {
        self.layout.count
    }

    pub fn is_empty(&self) -> bool {
        self.layout.count == 0
    }

    /// Points `start..end` (in f32, as the in-memory readers give them) appended to `out`, each checked finite.
    pub fn read(&self, start: usize, end: usize, out: &mut Vec<Point>) -> Result<()> {
        let FixedRecords { first, stride, .. } = self.layout;
        let mut bytes = vec![0u8; (end - start) * stride];
        self.file
            .read_exact_at(&mut bytes, first + (start * stride) as u64)
            .map_err(|e| Error::Internal(format!("{}: {e}", self.path.display())))?;
        let at = out.len();
        out.par_extend(bytes.par_chunks_exact(stride).map(|r| self.layout.point(r)));
        if let Some((i, p)) = out[at..].iter().enumerate().find(|(_, p)| !p.iter().all(|c| c.is_finite())) {
            let value = *p.iter().find(|c| !c.is_finite()).expect("one is not finite");
            return Err(Error::NonFinite { index: start + i, value });
        }
        Ok(())
    }

    /// Every point in the file's order, [`BLOCK_POINTS`] at a time: `each(index of the block's first point,
    /// its points)`. A read's error is the file's name and what went wrong.
    pub fn for_each_block(
        &self,
        mut each: impl FnMut(usize, &[Point]) -> std::result::Result<(), String>,
    ) -> std::result::Result<(), String> {
        let mut block = Vec::with_capacity(BLOCK_POINTS);
        for start in (0..self.len()).step_by(BLOCK_POINTS) {
            block.clear();
            self.read(start, (start + BLOCK_POINTS).min(self.len()), &mut block)
                .map_err(|e| format!("{}: {e}", self.path.display()))?;
            each(start, &block)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::formats::{Annotated, FileContext};

    fn scratch(name: &str, bytes: &[u8]) -> PathBuf {
        let path = std::env::temp_dir().join(format!("geoattn-records-{}-{name}", std::process::id()));
        std::fs::write(&path, bytes).unwrap();
        path
    }

    fn cloud(n: usize) -> Vec<Point> {
        (0..n).map(|i| [i as f32, (i * 7 % 13) as f32 * 0.5, -(i as f32) * 0.25]).collect()
    }

    fn plain(points: &[Point]) -> Annotated<'_> {
        Annotated {
            points,
            normals: None,
            sharp: None,
            sharp_probability: None,
            orient_confidence: None,
            file: &FileContext::PLAIN,
        }
    }

    #[test]
    fn binary_ply_and_npy_read_back_by_range_as_the_whole_file_decodes() {
        let points = cloud(1000);
        let normals = vec![[0.0, 0.0, 1.0]; 1000];
        let with_normals = Annotated { normals: Some(&normals), ..plain(&points) };
        for (format, bytes) in [
            (Format::Ply, ply::encode(&with_normals)),
            (Format::Npy, npy::encode(&with_normals)),
            (
                Format::Npy,
                npy::header("<f8", 1000, 3)
                    .into_iter()
                    .chain(points.iter().flatten().flat_map(|&c| (c as f64).to_le_bytes()))
                    .collect(),
            ),
        ] {
            let path = scratch("ranges", &bytes);
            let file = RecordFile::open(&path, format).unwrap().expect("fixed records");
            assert_eq!(file.len(), 1000);
            let mut got = Vec::new();
            file.read(990, 1000, &mut got).unwrap();
            file.read(0, 3, &mut got).unwrap();
            assert_eq!(got[..10], points[990..]);
            assert_eq!(got[10..], points[..3]);
            let mut all = Vec::new();
            file.for_each_block(|start, block| {
                assert_eq!(start, all.len());
                all.extend_from_slice(block);
                Ok(())
            })
            .unwrap();
            assert_eq!(all, points);
        }
    }

    #[test]
    fn ascii_and_fortran_files_are_not_records_and_short_or_non_finite_files_are_errors() {
        let ascii = b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\n0 0 0\n";
        assert!(RecordFile::open(&scratch("ascii", ascii), Format::Ply).unwrap().is_none());
        let mut fortran = npy::header("<f4", 2, 3);
        let at = fortran.windows(5).position(|w| w == b"False").unwrap();
        fortran[at..at + 5].copy_from_slice(b"True ");
        assert!(
            RecordFile::open(&scratch("fortran", &[fortran, vec![0; 24]].concat()), Format::Npy).unwrap().is_none()
        );
        let mut short = ply::encode(&plain(&cloud(10)));
        short.truncate(short.len() - 1);
        assert!(matches!(RecordFile::open(&scratch("short", &short), Format::Ply), Err(Error::Malformed { .. })));
        let mut bad = cloud(10);
        bad[7][1] = f32::NAN;
        let file = RecordFile::open(&scratch("nan", &ply::encode(&plain(&bad))), Format::Ply).unwrap().unwrap();
        assert!(matches!(file.read(0, 10, &mut Vec::new()), Err(Error::NonFinite { index: 7, .. })));
    }
}
