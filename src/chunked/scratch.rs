//! What a run out of core keeps on disk: each chunk's points, and records by point index that chunks write and
//! read (the models' answers, the orientation's signs). Everything lives in one directory that goes with the run.

use std::fs::File;
use std::io::{BufReader, BufWriter, Read as _, Write as _};
use std::os::unix::fs::FileExt as _;
use std::path::{Path, PathBuf};

use crate::geometry::Point;

/// The run's directory, removed with everything in it when the run ends, however it ends.
pub struct ScratchDir {
    path: PathBuf,
}

impl ScratchDir {
    pub fn new(parent: &Path) -> Result<Self, String> {
        let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.subsec_nanos());
        let path = parent.join(format!("geoattn-chunks-{}-{nanos}", std::process::id()));
        std::fs::create_dir_all(&path).map_err(|e| format!("scratch directory {}: {e}", path.display()))?;
        Ok(Self { path })
    }

    pub fn file(&self, name: &str) -> PathBuf {
        self.path.join(name)
    }

    /// Refuses a run that needs more than `need` bytes of scratch space where the directory has less free, before it
    /// writes any: a run that filled the disk would fail hours in.
    pub fn check_room(&self, need: u64) -> Result<(), String> {
        match free_bytes(&self.path) {
            Some(free) if free < need => Err(format!(
                "the scratch directory {} has {} MiB free and the run needs about {} MiB: free some, or point \
                 --scratch-dir (GEOATTN_SCRATCH_DIR) elsewhere",
                self.path.parent().unwrap_or(&self.path).display(),
                free >> 20,
                need >> 20
            )),
            _ => Ok(()),
        }
    }
}

/// Bytes free to this user on the file system holding `path`; `None` where it cannot be read.
#[cfg(all(target_os = "linux", target_env = "gnu"))]
fn free_bytes(path: &Path) -> Option<u64> {
    use std::os::unix::ffi::OsStrExt as _;
    let c = std::ffi::CString::new(path.as_os_str().as_bytes()).ok()?;
    // SAFETY: statvfs only fills the struct it is given; an all-zero statvfs is a valid value of it.
    let mut s: libc::statvfs = unsafe { std::mem::zeroed() };
    // SAFETY: `c` is a NUL-terminated path and `s` a valid place to write the answer.
    let ok = unsafe { libc::statvfs(c.as_ptr(), &mut s) } == 0;
    // The fields are 32 bits wide on 32-bit targets.
    #[allow(clippy::useless_conversion)]
    let free = u64::from(s.f_bavail).saturating_mul(u64::from(s.f_frsize));
    ok.then_some(free)
}

#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
fn free_bytes(_: &Path) -> Option<u64> {
    None
}

impl Drop for ScratchDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.path);
    }
}

fn io(path: &Path) -> impl Fn(std::io::Error) -> String + '_ {
    move |e| format!("{}: {e}", path.display())
}

/// Marks a point a chunk reads for its halo (another chunk owns it) in its spilled index.
const HALO: u32 = 1 << 31;
/// Points a cloud out of core may have: the halo flag takes the top bit of the index.
pub const MAX_POINTS: usize = HALO as usize - 1;
const SPILLED_BYTES: usize = 16;

/// Every chunk's points, as the distributing pass appends them: index and position, in the file's order.
pub struct Spills {
    writers: Vec<(PathBuf, BufWriter<File>)>,
}

impl Spills {
    pub fn create(dir: &ScratchDir, chunks: usize) -> Result<Self, String> {
        let writers = (0..chunks)
            .map(|c| {
                let path = dir.file(&format!("chunk-{c}.points"));
                let file = File::create(&path).map_err(io(&path))?;
                Ok((path, BufWriter::with_capacity(1 << 16, file)))
            })
            .collect::<Result<_, String>>()?;
        Ok(Self { writers })
    }

    pub fn push(&mut self, chunk: u32, index: usize, p: Point, halo: bool) -> Result<(), String> {
        let (path, w) = &mut self.writers[chunk as usize];
        let mut record = [0u8; SPILLED_BYTES];
        record[..4].copy_from_slice(&(index as u32 | if halo { HALO } else { 0 }).to_le_bytes());
        for (k, c) in p.iter().enumerate() {
            record[4 + 4 * k..8 + 4 * k].copy_from_slice(&c.to_le_bytes());
        }
        w.write_all(&record).map_err(io(path))
    }

    /// The spill files, complete.
    pub fn finish(self) -> Result<Vec<PathBuf>, String> {
        self.writers
            .into_iter()
            .map(|(path, mut w)| {
                w.flush().map_err(io(&path))?;
                Ok(path)
            })
            .collect()
    }
}

/// One chunk's points: its own first, then its halo, each in the file's order, with their indices.
pub struct ChunkPoints {
    pub points: Vec<Point>,
    pub indices: Vec<u32>,
    pub own: usize,
}

impl ChunkPoints {
    pub fn read(path: &Path) -> Result<Self, String> {
        let file = File::open(path).map_err(io(path))?;
        let bytes = file.metadata().map_err(io(path))?.len() as usize;
        let n = bytes / SPILLED_BYTES;
        let mut reader = BufReader::with_capacity(1 << 16, file);
        let (mut own, mut halo) = ((Vec::with_capacity(n), Vec::new()), (Vec::new(), Vec::new()));
        let mut record = [0u8; SPILLED_BYTES];
        for _ in 0..n {
            reader.read_exact(&mut record).map_err(io(path))?;
            let tagged = u32::from_le_bytes(record[..4].try_into().expect("4 bytes"));
            let p = std::array::from_fn(|k| f32::from_le_bytes(record[4 + 4 * k..8 + 4 * k].try_into().expect("4")));
            let to = if tagged & HALO != 0 { &mut halo } else { &mut own };
            to.0.push(tagged & !HALO);
            to.1.push(p);
        }
        let own_count = own.0.len();
        let (mut indices, mut points) = own;
        indices.extend(halo.0);
        points.extend(halo.1);
        Ok(Self { points, indices, own: own_count })
    }
}

/// Fixed-size records by point index, in one file: chunks write their own points' and read any point's.
pub struct ByIndex {
    file: File,
    path: PathBuf,
    record: usize,
}

/// Records this close (in indices) are read or written in one call, the ones between kept as they are.
const GAP: usize = 64;

impl ByIndex {
    pub fn create(path: PathBuf, record: usize, points: usize) -> Result<Self, String> {
        let file = File::options().read(true).write(true).create(true).truncate(true).open(&path).map_err(io(&path))?;
        file.set_len((points * record) as u64).map_err(io(&path))?;
        Ok(Self { file, path, record })
    }

    /// The spans of sorted `indices` that one call reads: `(first index, end index, positions in indices)`.
    fn spans(indices: &[u32]) -> impl Iterator<Item = (usize, usize, std::ops::Range<usize>)> + '_ {
        let mut at = 0;
        std::iter::from_fn(move || {
            if at == indices.len() {
                return None;
            }
            let start = at;
            while at + 1 < indices.len() && (indices[at + 1] as usize) < indices[at] as usize + GAP {
                at += 1;
            }
            at += 1;
            Some((indices[start] as usize, indices[at - 1] as usize + 1, start..at))
        })
    }

    /// `records` (one per index, in the order of `indices`, which are ascending) written at their indices.
    pub fn write(&self, indices: &[u32], records: &[u8]) -> Result<(), String> {
        debug_assert!(indices.is_sorted());
        let r = self.record;
        let mut span = Vec::new();
        for (first, end, at) in Self::spans(indices) {
            span.resize((end - first) * r, 0);
            if end - first > at.len() {
                // Records between belong to other chunks: kept as they are.
                self.file.read_exact_at(&mut span, (first * r) as u64).map_err(io(&self.path))?;
            }
            for k in at {
                let i = indices[k] as usize - first;
                span[i * r..(i + 1) * r].copy_from_slice(&records[k * r..(k + 1) * r]);
            }
            self.file.write_all_at(&span, (first * r) as u64).map_err(io(&self.path))?;
        }
        Ok(())
    }

    /// The records at ascending `indices`, in their order.
    pub fn read(&self, indices: &[u32]) -> Result<Vec<u8>, String> {
        debug_assert!(indices.is_sorted());
        let r = self.record;
        let mut out = vec![0u8; indices.len() * r];
        let mut span = Vec::new();
        for (first, end, at) in Self::spans(indices) {
            span.resize((end - first) * r, 0);
            self.file.read_exact_at(&mut span, (first * r) as u64).map_err(io(&self.path))?;
            for k in at {
                let i = indices[k] as usize - first;
                out[k * r..(k + 1) * r].copy_from_slice(&span[i * r..(i + 1) * r]);
            }
        }
        Ok(out)
    }

    /// The records of indices `start..end`.
    pub fn read_range(&self, start: usize, end: usize) -> Result<Vec<u8>, String> {
        let mut out = vec![0u8; (end - start) * self.record];
        self.file.read_exact_at(&mut out, (start * self.record) as u64).map_err(io(&self.path))?;
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn records_by_index_keep_what_other_writers_wrote_between_them() {
        let dir = ScratchDir::new(&std::env::temp_dir()).unwrap();
        let store = ByIndex::create(dir.file("r"), 2, 1000).unwrap();
        let evens: Vec<u32> = (0..1000).step_by(2).collect();
        let odds: Vec<u32> = (1..1000).step_by(2).chain([]).collect();
        let record = |i: u32| [(i % 251) as u8, (i / 251) as u8];
        store.write(&evens, &evens.iter().flat_map(|&i| record(i)).collect::<Vec<_>>()).unwrap();
        store.write(&odds, &odds.iter().flat_map(|&i| record(i)).collect::<Vec<_>>()).unwrap();
        let all: Vec<u32> = (0..1000).collect();
        assert_eq!(store.read(&all).unwrap(), all.iter().flat_map(|&i| record(i)).collect::<Vec<_>>());
        assert_eq!(store.read(&[3, 500, 999]).unwrap(), [record(3), record(500), record(999)].concat());
        assert_eq!(store.read_range(10, 12).unwrap(), [record(10), record(11)].concat());
        let path = dir.file("r");
        drop(dir);
        assert!(!path.exists(), "the scratch directory goes with the run");
    }

    #[test]
    fn a_run_that_needs_more_scratch_than_the_disk_has_is_refused_before_it_writes() {
        let dir = ScratchDir::new(&std::env::temp_dir()).unwrap();
        assert!(dir.check_room(1 << 20).is_ok());
        let err = dir.check_room(u64::MAX).unwrap_err();
        assert!(err.contains("--scratch-dir") && err.contains("MiB free"), "{err}");
    }

    #[test]
    fn a_chunk_reads_its_own_points_first() {
        let dir = ScratchDir::new(&std::env::temp_dir()).unwrap();
        let mut spills = Spills::create(&dir, 2).unwrap();
        spills.push(1, 0, [0.0, 1.0, 2.0], true).unwrap();
        spills.push(1, 5, [5.0, 1.0, 2.0], false).unwrap();
        spills.push(0, 6, [6.0, 1.0, 2.0], false).unwrap();
        let paths = spills.finish().unwrap();
        let chunk = ChunkPoints::read(&paths[1]).unwrap();
        assert_eq!((chunk.own, chunk.indices), (1, vec![5, 0]));
        assert_eq!(chunk.points, vec![[5.0, 1.0, 2.0], [0.0, 1.0, 2.0]]);
    }
}
