//! An E57 file on disk read a block of points at a time, for a cloud larger than memory: every scan in the file's
//! frame by its pose, less the same origin, with the same points left out, as the whole-file reader reads it.
//!
//! A scan's points come from its binary section in order, so each pass reads the file from the start. The points a
//! file holds are its scans' records, less those whose coordinates are marked invalid: where a scan has such a
//! field they are counted in a pass of their own before the others ([`E57Stream::count`]), so that every point
//! keeps one index across passes.

use std::fs::File;
use std::io::BufReader;
use std::path::{Path, PathBuf};

use e57::E57Reader;

use super::{Coordinates, Pose, bad, open_file};
use crate::error::Result;
use crate::formats::records::BLOCK_POINTS;
use crate::formats::{Sensors, check_finite, origin_near};
use crate::geometry::Point;

type Reader = E57Reader<BufReader<File>>;

/// An open E57 file: its scans listed and its first point read.
#[derive(Debug)]
pub struct E57Stream {
    path: PathBuf,
    /// Where each scan's points start in the cloud, and where the last ends: from the records the scans declare
    /// until [`E57Stream::count`] has counted those it holds.
    starts: Vec<usize>,
    counted: bool,
    origin: [f64; 3],
    /// Each scan's sensor, less the origin.
    sensors: Vec<Point>,
}

/// What is done with each valid point: `each(its scan, its position in the file's frame)`.
type Each<'a> = dyn FnMut(usize, [f64; 3]) -> std::result::Result<(), String> + 'a;

impl E57Stream {
    pub fn open(path: &Path) -> Result<Self> {
        let mut reader = open_file(path)?;
        let mut stream =
            Self { path: path.to_path_buf(), starts: vec![0], counted: false, origin: [0.0; 3], sensors: Vec::new() };
        let scans = reader.pointclouds();
        let mut marks_invalid = false;
        for (s, pc) in scans.iter().enumerate() {
            marks_invalid |= Coordinates::of_scan(s, pc)?.marks_invalid();
            let records = usize::try_from(pc.records).map_err(|_| bad(format!("{} records", pc.records)))?;
            let end = stream.starts.last().expect("a start").checked_add(records);
            stream.starts.push(end.ok_or_else(|| bad("more records than an index holds"))?);
        }
        stream.counted = !marks_invalid;
        stream.origin = Self::first_point(&mut reader)?.map_or([0.0; 3], origin_near);
        stream.sensors = scans
            .iter()
            .map(|pc| {
                let at = Pose::of(pc.transform.as_ref()).translation;
                [0, 1, 2].map(|k| (at[k] - stream.origin[k]) as f32)
            })
            .collect();
        Ok(stream)
    }

    /// Counts the points of scans that may mark some invalid, so that every point keeps one index across passes:
    /// one pass over the file where a scan has such a field, nothing otherwise.
    pub fn count(&mut self) -> Result<()> {
        if self.counted {
            return Ok(());
        }
        let mut reader = open_file(&self.path)?;
        let mut counts = vec![0usize; self.starts.len() - 1];
        Self::each_point(&mut reader, &mut |s, _| {
            counts[s] += 1;
            Ok(())
        })
        .map_err(bad)?;
        self.starts.truncate(1);
        for count in counts {
            self.starts.push(self.starts.last().expect("a start") + count);
        }
        self.counted = true;
        Ok(())
    }

    fn reader(&self) -> std::result::Result<Reader, String> {
        open_file(&self.path).map_err(|e| format!("{}: {e}", self.path.display()))
    }

    /// The first point the file holds, read no further than it.
    fn first_point(reader: &mut Reader) -> Result<Option<[f64; 3]>> {
        for (s, pc) in reader.pointclouds().iter().enumerate() {
            let (coordinates, pose) = (Coordinates::of_scan(s, pc)?, Pose::of(pc.transform.as_ref()));
            if let Some(values) = reader.pointcloud_raw(pc).map_err(bad)?.next() {
                let values = values.map_err(bad)?;
                if let Some(p) = coordinates.read(&pc.prototype, &values)? {
                    return Ok(Some(pose.to_file(p)));
                }
            }
        }
        Ok(None)
    }

    /// Every valid point of every scan, in the file's frame: `each(scan, point)`.
    fn each_point(reader: &mut Reader, each: &mut Each<'_>) -> std::result::Result<(), String> {
        for (s, pc) in reader.pointclouds().iter().enumerate() {
            let coordinates = Coordinates::of_scan(s, pc).map_err(|e| e.to_string())?;
            let pose = Pose::of(pc.transform.as_ref());
            for values in reader.pointcloud_raw(pc).map_err(|e| e.to_string())? {
                let values = values.map_err(|e| e.to_string())?;
                if let Some(p) = coordinates.read(&pc.prototype, &values).map_err(|e| e.to_string())? {
                    each(s, pose.to_file(p))?;
                }
            }
        }
        Ok(())
    }

    /// The points the file holds; until [`E57Stream::count`], the records its scans declare (at least as many).
    pub fn len(&self) -> usize {
        *self.starts.last().expect("a start")
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn scans(&self) -> usize {
        self.sensors.len()
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// What every point was read less.
    pub fn origin(&self) -> [f64; 3] {
        self.origin
    }

    /// The sensors of points `start..end` (counted): each scan's pose's translation, less the origin. `None` where
    /// the file has no scan.
    pub fn sensors_of(&self, start: usize, end: usize) -> Option<Sensors> {
        if self.sensors.is_empty() {
            return None;
        }
        let scan_of_point = if self.sensors.len() > 1 {
            (start..end).map(|i| (self.starts.partition_point(|&s| s <= i) - 1) as u32).collect()
        } else {
            Vec::new()
        };
        Some(Sensors { positions: self.sensors.clone(), scan_of_point })
    }

    /// Every point in the file's order, [`BLOCK_POINTS`] at a time, each checked finite: `each(index of the
    /// block's first point, its points)`. Counted first ([`E57Stream::count`]); a scan that then holds other points
    /// than counted is an error.
    pub fn for_each_block(
        &self,
        mut each: impl FnMut(usize, &[Point]) -> std::result::Result<(), String>,
    ) -> std::result::Result<(), String> {
        let failed = |e: String| format!("{}: {e}", self.path.display());
        if !self.counted {
            return Err(failed("read before its points were counted".into()));
        }
        let mut reader = self.reader()?;
        let mut block = Vec::with_capacity(BLOCK_POINTS);
        let (mut start, mut index) = (0, 0);
        // The caller's own error, kept apart from the file's.
        let mut theirs = None;
        let read = Self::each_point(&mut reader, &mut |s, p| {
            let counted = self.starts.get(s..s + 2).is_some_and(|r| (r[0]..r[1]).contains(&index));
            if !counted {
                return Err(format!("scan {s} holds other points than were counted"));
            }
            let p = [0, 1, 2].map(|k| (p[k] - self.origin[k]) as f32);
            check_finite(&[p], index).map_err(|e| e.to_string())?;
            block.push(p);
            index += 1;
            if block.len() == BLOCK_POINTS {
                if let Err(e) = each(start, &block) {
                    theirs = Some(e);
                    return Err(String::new());
                }
                start += block.len();
                block.clear();
            }
            Ok(())
        });
        if let Some(e) = theirs {
            return Err(e);
        }
        read.map_err(failed)?;
        if index != self.len() {
            return Err(failed(format!("{} points counted, {index} read", self.len())));
        }
        if !block.is_empty() {
            each(start, &block)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use std::io::Cursor;

    use ::e57::{E57Writer, Quaternion, Record, RecordDataType, RecordName, RecordValue, Transform, Translation};

    use super::*;
    use crate::formats::e57;

    fn scratch(name: &str, bytes: &[u8]) -> PathBuf {
        crate::formats::test_file(&format!("e57-stream-{name}"), bytes)
    }

    /// The file streamed, counted first, as the whole-file reader reads it: the same points less the same origin,
    /// and the same sensors.
    fn assert_streams_as_whole(path: &Path) {
        let whole = e57::decode(std::fs::read(path).unwrap(), usize::MAX).unwrap();
        let mut stream = E57Stream::open(path).unwrap();
        stream.count().unwrap();
        let mut points = Vec::new();
        stream
            .for_each_block(|start, block| {
                assert_eq!(start, points.len());
                points.extend_from_slice(block);
                Ok(())
            })
            .unwrap();
        assert_eq!(stream.len(), whole.points.len(), "{}", path.display());
        assert_eq!(points, whole.points, "{}", path.display());
        assert_eq!(stream.origin(), whole.file.origin, "{}", path.display());
        let sensors = stream.sensors_of(0, stream.len());
        assert_eq!(sensors.as_ref(), whole.file.sensors.as_deref(), "{}", path.display());
    }

    #[test]
    fn real_e57_files_stream_as_the_whole_file_decodes_them() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/scanner_files/e57");
        let Ok(entries) = std::fs::read_dir(&dir) else { return };
        let mut read = 0;
        for entry in entries {
            let path = entry.unwrap().path();
            let Ok(bytes) = std::fs::read(&path) else { continue };
            if path.extension().is_none_or(|e| e != "e57") || e57::decode(bytes, usize::MAX).is_err() {
                continue;
            }
            assert_streams_as_whole(&path);
            read += 1;
        }
        assert!(read >= 5, "{read} files in {}", dir.display());
    }

    /// Two posed scans that mark some points invalid, the first longer than a block, so that a block spans both.
    fn two_scans_with_invalid_points() -> Vec<u8> {
        let poses = [
            Transform { rotation: Quaternion::default(), translation: Translation { x: 1.0, y: 2.0, z: 0.5 } },
            Transform {
                rotation: Quaternion { w: 0.5f64.sqrt(), x: 0.0, y: 0.0, z: 0.5f64.sqrt() },
                translation: Translation { x: 620_000.0, y: -40.0, z: 3.0 },
            },
        ];
        let mut out = Cursor::new(Vec::new());
        let mut writer = E57Writer::new(&mut out, "{two scans}").unwrap();
        for (s, (pose, n)) in poses.iter().zip([BLOCK_POINTS + 5000, 7000]).enumerate() {
            let double = || RecordDataType::Double { min: None, max: None };
            let mut prototype: Vec<Record> = [RecordName::CartesianX, RecordName::CartesianY, RecordName::CartesianZ]
                .map(|name| Record { name, data_type: double() })
                .to_vec();
            prototype.push(Record {
                name: RecordName::CartesianInvalidState,
                data_type: RecordDataType::Integer { min: 0, max: 2 },
            });
            let mut scan = writer.add_pointcloud(&format!("{{scan {s}}}"), prototype).unwrap();
            scan.set_transform(Some(pose.clone()));
            for i in 0..n {
                let p = [(i % 512) as f64 * 0.01, (i / 512) as f64 * 0.01, 3.0].map(RecordValue::Double);
                let invalid = RecordValue::Integer(i64::from(i % 97 == 3));
                scan.add_point([p.to_vec(), vec![invalid]].concat()).unwrap();
            }
            scan.finalize().unwrap();
        }
        writer.finalize().unwrap();
        drop(writer);
        out.into_inner()
    }

    #[test]
    fn posed_scans_with_invalid_points_stream_as_whole_with_each_point_s_sensor() {
        let path = scratch("two-scans.e57", &two_scans_with_invalid_points());
        assert_streams_as_whole(&path);
        let mut stream = E57Stream::open(&path).unwrap();
        let declared = stream.len();
        assert!(stream.for_each_block(|_, _| Ok(())).unwrap_err().contains("counted"), "counted before it is read");
        stream.count().unwrap();
        assert!(stream.len() < declared, "the invalid points left out");
        let boundary = stream.starts[1];
        let sensors = stream.sensors_of(boundary - 2, boundary + 2).unwrap();
        assert_eq!(sensors.scan_of_point, [0, 0, 1, 1]);
        assert_eq!(sensors.positions.len(), 2);
        // The caller's own error comes back as it was, not as the file's.
        let err = stream.for_each_block(|_, _| Err("full disk".into())).unwrap_err();
        assert_eq!(err, "full disk");
    }
}
