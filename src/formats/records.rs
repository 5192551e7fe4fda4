//! Files whose points are fixed-size records — binary PLY whose vertices hold scalars only, C-order NPY, uncompressed
//! LAS — read a range of points at a time, so that a cloud larger than memory streams through (`geoattn predict` out
//! of core).

use std::fs::File;
use std::os::unix::fs::FileExt as _;
use std::path::{Path, PathBuf};

use rayon::prelude::*;

use super::ply::Scalar;
use super::{Format, check_finite, las, npy, origin_near, ply};
use crate::error::{Error, Result};
use crate::geometry::Point;

/// A file's header is read from at most this many bytes at its start.
const HEADER_BYTES: usize = 1 << 20;
/// Records read at a time by [`RecordFile::for_each_block`].
pub const BLOCK_POINTS: usize = 1 << 18;

/// Where a file's points lie: `count` records of `stride` bytes from byte `first`, each with its x, y and z at
/// an offset and of a type, and the coordinate each stored value stands for: `value × scale + shift` (LAS stores
/// integers in units of its scale from its offset).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FixedRecords {
    pub(crate) first: u64,
    pub(crate) stride: usize,
    pub count: usize,
    pub(crate) fields: [(usize, Scalar); 3],
    pub(crate) little_endian: bool,
    pub(crate) scale: [f64; 3],
    pub(crate) shift: [f64; 3],
}

impl FixedRecords {
    /// Records whose values are the coordinates themselves.
    pub(crate) fn plain(
        first: u64,
        stride: usize,
        count: usize,
        fields: [(usize, Scalar); 3],
        little_endian: bool,
    ) -> Self {
        Self { first, stride, count, fields, little_endian, scale: [1.0; 3], shift: [0.0; 3] }
    }

    /// A coordinate in the file's frame, in f64.
    fn coordinates(&self, record: &[u8]) -> [f64; 3] {
        std::array::from_fn(|k| {
            let (offset, ty) = self.fields[k];
            ty.read(&record[offset..], self.little_endian) * self.scale[k] + self.shift[k]
        })
    }

    /// The point of `record`, less `origin`, in f32 (as the in-memory readers compute it).
    fn point(&self, record: &[u8], origin: [f64; 3]) -> Point {
        let c = self.coordinates(record);
        [0, 1, 2].map(|k| (c[k] - origin[k]) as f32)
    }
}

/// An open file of fixed records.
#[derive(Debug)]
pub struct RecordFile {
    file: File,
    path: PathBuf,
    format: Format,
    layout: FixedRecords,
    origin: [f64; 3],
}

impl RecordFile {
    /// Opens `path` as `format`; `None` where its points are not fixed records (a text format, an ASCII or
    /// Fortran-order file, a compressed or a scanner format other than LAS).
    pub fn open(path: &Path, format: Format) -> Result<Option<Self>> {
        let io =
            |e: std::io::Error| Error::InvalidParameter { name: "input", message: format!("{}: {e}", path.display()) };
        if !matches!(format, Format::Ply | Format::Npy | Format::Las) {
            return Ok(None);
        }
        let file = File::open(path).map_err(io)?;
        let length = file.metadata().map_err(io)?.len();
        let mut prefix = vec![0u8; HEADER_BYTES.min(length as usize)];
        file.read_exact_at(&mut prefix, 0).map_err(io)?;
        let (layout, name) = match format {
            Format::Ply => (ply::fixed_records(&prefix, length)?, "PLY"),
            Format::Npy => (npy::fixed_records(&prefix)?, "npy"),
            _ => {
                // Checked as a request's bytes are, though only its records' places are read from the header.
                las::open_checked(path)?;
                (las::fixed_records(&prefix)?, "LAS")
            }
        };
        let Some(layout) = layout else { return Ok(None) };
        let need = (layout.count as u64).checked_mul(layout.stride as u64).and_then(|b| b.checked_add(layout.first));
        if need.is_none_or(|need| need > length) {
            return Err(Error::malformed(
                name,
                format!("the header declares {} points, more than the {length}-byte file holds", layout.count),
            ));
        }
        // A cloud far from zero (a geo-referenced LAS) is read less the first point's whole metres, as the
        // in-memory readers read it, so that f32 keeps its millimetres; the writers add it back.
        let mut origin = [0.0; 3];
        if layout.count > 0 && format == Format::Las {
            let mut first = vec![0u8; layout.stride];
            file.read_exact_at(&mut first, layout.first).map_err(io)?;
            origin = origin_near(layout.coordinates(&first));
        }
        Ok(Some(Self { file, path: path.to_path_buf(), format, layout, origin }))
    }

    /// A file of `count` little-endian float32 x, y, z triples another pass wrote: the points of a file whose own
    /// format is slow to read again, already less that file's origin (this one's is zero).
    pub fn raw_points(path: &Path, count: usize) -> Result<Self> {
        let file = File::open(path).map_err(|e| Error::Internal(format!("{}: {e}", path.display())))?;
        let fields = [(0, Scalar::F32), (4, Scalar::F32), (8, Scalar::F32)];
        let layout = FixedRecords::plain(0, 12, count, fields, true);
        Ok(Self { file, path: path.to_path_buf(), format: Format::RawF32, layout, origin: [0.0; 3] })
    }

    /// What every point was read less: added back to every position written out.
    pub fn origin(&self) -> [f64; 3] {
        self.origin
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn format(&self) -> Format {
        self.format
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
        out.par_extend(bytes.par_chunks_exact(stride).map(|r| self.layout.point(r, self.origin)));
        check_finite(&out[at..], start)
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
        crate::formats::test_file(&format!("records-{name}"), bytes)
    }

    fn cloud(n: usize) -> Vec<Point> {
        (0..n).map(|i| [i as f32, (i * 7 % 13) as f32 * 0.5, -(i as f32) * 0.25]).collect()
    }

    fn plain(points: &[Point]) -> Annotated<'_> {
        Annotated::positions(points, &FileContext::PLAIN)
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
    fn an_uncompressed_las_reads_as_the_whole_file_decodes_it_less_the_same_origin() {
        let points: Vec<Point> = cloud(500).iter().map(|p| [p[0] * 0.37, p[1] * 1.1, p[2] * 0.5]).collect();
        let far = FileContext { origin: [512_000.0, 4_100_000.0, 250.0], ..FileContext::PLAIN };
        let bytes = las::encode(&Annotated { file: &far, ..plain(&points) }, false).unwrap();
        let whole = las::decode(bytes.clone(), usize::MAX).unwrap();
        let file = RecordFile::open(&scratch("las", &bytes), Format::Las).unwrap().expect("fixed records");
        assert_eq!(file.origin(), whole.file.origin);
        let mut got = Vec::new();
        file.read(0, 500, &mut got).unwrap();
        assert_eq!(got, whole.points, "the same f32 positions, less the same origin");
        let laz = las::encode(&Annotated { file: &far, ..plain(&points) }, true).unwrap();
        assert!(RecordFile::open(&scratch("laz", &laz), Format::Laz).unwrap().is_none(), "LAZ is read whole");
        assert!(RecordFile::open(&scratch("laz-as-las", &laz), Format::Las).unwrap().is_none());
        let mut broken = bytes.clone();
        broken[105] = 4; // records of 4 bytes: no room for X, Y, Z
        assert!(matches!(
            RecordFile::open(&scratch("short-records", &broken), Format::Las),
            Err(Error::Malformed { .. })
        ));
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
