//! A LAS or LAZ file on disk read a block of points at a time, for a cloud larger than memory: the file is checked as
//! a request's bytes are ([`Layout::check`], by range), then every pass decompresses it from the start.

use std::path::{Path, PathBuf};

use las::PointDataBuilder;

use super::{bad, chunk_points, crate_error, extend_less, open_checked, origin_of_first};
use crate::error::{Error, Result};
use crate::formats::check_finite;
use crate::formats::records::BLOCK_POINTS;
use crate::geometry::Point;

/// An open LAS or LAZ file whose layout has been checked.
#[derive(Debug)]
pub struct LasStream {
    path: PathBuf,
    count: usize,
    origin: [f64; 3],
}

impl LasStream {
    pub fn open(path: &Path) -> Result<Self> {
        let (_, _, layout, mut reader) = open_checked(path)?;
        let count = usize::try_from(layout.points).map_err(|_| bad(format!("{} points", layout.points)))?;
        // Read less the first point's whole metres, as the whole-file reader reads it.
        let mut first = PointDataBuilder::new().for_header(reader.header()).build();
        let mut origin = [0.0; 3];
        if reader.fill_points(1, &mut first).map_err(crate_error)? > 0 {
            origin = origin_of_first(&first);
        }
        Ok(Self { path: path.to_path_buf(), count, origin })
    }

    pub fn len(&self) -> usize {
        self.count
    }

    pub fn is_empty(&self) -> bool {
        self.count == 0
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// What every point was read less.
    pub fn origin(&self) -> [f64; 3] {
        self.origin
    }

    /// Every point in the file's order, [`BLOCK_POINTS`] at a time, each checked finite: `each(index of the
    /// block's first point, its points)`. A file that holds other than the points its header declares is an error.
    pub fn for_each_block(
        &self,
        mut each: impl FnMut(usize, &[Point]) -> std::result::Result<(), String>,
    ) -> std::result::Result<(), String> {
        let failed = |e: Error| format!("{}: {e}", self.path.display());
        let (_, _, _, mut reader) = open_checked(&self.path).map_err(failed)?;
        let mut chunk = PointDataBuilder::new().for_header(reader.header()).build();
        // Records are read a step at a time (a header's count is not trusted with an allocation), a block handed on.
        let step = chunk_points(chunk.record_len()).min(BLOCK_POINTS as u64);
        let mut block = Vec::with_capacity(BLOCK_POINTS.min(self.count));
        let mut start = 0;
        loop {
            let n = reader.fill_points(step, &mut chunk).map_err(|e| failed(crate_error(e)))?;
            let at = block.len();
            extend_less(&chunk, self.origin, &mut block);
            check_finite(&block[at..], start + at).map_err(failed)?;
            if (n == 0 || block.len() + step as usize > BLOCK_POINTS) && !block.is_empty() {
                each(start, &block)?;
                start += block.len();
                block.clear();
            }
            if n == 0 {
                break;
            }
        }
        if start != self.count {
            return Err(failed(bad(format!("{} points declared, {start} present", self.count))));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::formats::{Annotated, FileContext, las};

    fn scratch(name: &str, bytes: &[u8]) -> PathBuf {
        crate::formats::test_file(&format!("las-stream-{name}"), bytes)
    }

    fn streamed(path: &Path) -> (Vec<Point>, [f64; 3]) {
        let stream = LasStream::open(path).unwrap();
        let mut points = Vec::new();
        stream
            .for_each_block(|start, block| {
                assert_eq!(start, points.len());
                points.extend_from_slice(block);
                Ok(())
            })
            .unwrap();
        assert_eq!(points.len(), stream.len());
        (points, stream.origin())
    }

    #[test]
    fn real_las_and_laz_files_stream_as_the_whole_file_decodes_them() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/scanner_files/las");
        let Ok(entries) = std::fs::read_dir(&dir) else { return };
        let mut read = 0;
        for entry in entries {
            let path = entry.unwrap().path();
            if !matches!(path.extension().and_then(|e| e.to_str()), Some("las" | "laz")) {
                continue;
            }
            let whole = las::decode(std::fs::read(&path).unwrap(), usize::MAX).unwrap();
            let (points, origin) = streamed(&path);
            assert_eq!(points, whole.points, "{}", path.display());
            assert_eq!(origin, whole.file.origin, "{}", path.display());
            read += 1;
        }
        assert!(read >= 3, "{read} files in {}", dir.display());
    }

    #[test]
    fn a_laz_of_several_blocks_streams_in_order_and_a_lying_count_is_an_error() {
        let n = 2 * BLOCK_POINTS + 1234;
        let points: Vec<Point> = (0..n).map(|i| [(i % 1000) as f32 * 0.01, (i / 1000) as f32 * 0.01, 0.5]).collect();
        let far = FileContext { origin: [512_000.0, 4_100_000.0, 250.0], ..FileContext::PLAIN };
        let cloud = Annotated::positions(&points, &far);
        let bytes = las::encode(&cloud, true).unwrap();
        let whole = las::decode(bytes.clone(), usize::MAX).unwrap();
        let (got, origin) = streamed(&scratch("blocks.laz", &bytes));
        assert_eq!(got, whole.points);
        assert_eq!(origin, whole.file.origin);

        // A header that declares twice the points the body holds.
        let mut lying = bytes.clone();
        let count = u32::from_le_bytes(lying[107..111].try_into().unwrap()) * 2;
        lying[107..111].copy_from_slice(&count.to_le_bytes());
        let stream = LasStream::open(&scratch("lying.laz", &lying)).unwrap();
        let err = stream.for_each_block(|_, _| Ok(())).unwrap_err();
        assert!(err.contains("lying.laz"), "{err}");
        let whole = las::decode(lying, usize::MAX).unwrap_err().to_string();
        assert!(err.ends_with(&whole), "the error the whole-file reader gives: {err} / {whole}");

        // Damaged sizes are refused at open, as a request's bytes are.
        let mut damaged = bytes;
        damaged[96..100].copy_from_slice(&u32::MAX.to_le_bytes());
        assert!(matches!(LasStream::open(&scratch("damaged.laz", &damaged)), Err(Error::Malformed { .. })));
    }
}
