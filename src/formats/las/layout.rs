//! A LAS file's sizes — header, VLRs, EVLRs, point records, LASzip's items and chunk table — checked against the
//! file before the `las` crate reads anything at their word: the crate allocates what a header declares.
//!
//! The check reads the file through [`Bytes`]: a request's bytes in memory, or a file on disk read by range
//! ([`OnDisk`]) for a cloud streamed from disk, so that neither is trusted further than the other.

use std::borrow::Cow;
use std::fs::File;
use std::os::unix::fs::FileExt as _;

use super::bad;
use crate::error::{Error, Result};

/// The LASzip VLR's user id and record id.
const LASZIP_USER: &[u8] = b"laszip encoded";
const LASZIP_RECORD: u16 = 22204;

/// A file's bytes as the check reads them.
pub(crate) trait Bytes {
    fn len(&self) -> u64;
    /// `n` bytes from byte `at`, `None` where they run past the end.
    fn range(&self, at: u64, n: usize) -> Result<Option<Cow<'_, [u8]>>>;
}

impl Bytes for [u8] {
    fn len(&self) -> u64 {
        <[u8]>::len(self) as u64
    }

    fn range(&self, at: u64, n: usize) -> Result<Option<Cow<'_, [u8]>>> {
        let at = usize::try_from(at).ok();
        Ok(at.and_then(|at| self.get(at..at.checked_add(n)?)).map(Cow::Borrowed))
    }
}

/// A file on disk, read by range.
pub(crate) struct OnDisk<'a> {
    pub file: &'a File,
    pub len: u64,
}

impl Bytes for OnDisk<'_> {
    fn len(&self) -> u64 {
        self.len
    }

    fn range(&self, at: u64, n: usize) -> Result<Option<Cow<'_, [u8]>>> {
        if at.checked_add(n as u64).is_none_or(|end| end > self.len) {
            return Ok(None);
        }
        let mut bytes = vec![0u8; n];
        self.file.read_exact_at(&mut bytes, at).map_err(|e| Error::Internal(format!("reading a LAS file: {e}")))?;
        Ok(Some(Cow::Owned(bytes)))
    }
}

pub(super) fn le_u16(b: &[u8], at: usize) -> u16 {
    u16::from_le_bytes([b[at], b[at + 1]])
}

pub(super) fn le_u32(b: &[u8], at: usize) -> u32 {
    u32::from_le_bytes(b[at..at + 4].try_into().expect("four bytes"))
}

pub(super) fn le_u64(b: &[u8], at: usize) -> u64 {
    u64::from_le_bytes(b[at..at + 8].try_into().expect("eight bytes"))
}

/// The public header's sizes, checked against the file.
pub(crate) struct Layout {
    /// The points the header declares.
    pub points: u64,
    /// Where each EVLR lies, its header included.
    pub evlrs: Vec<std::ops::Range<u64>>,
}

impl Layout {
    /// The file's layout, or why the `las` crate must not read it. A count over `max_points` is refused here, before
    /// anything is read for it.
    pub fn check(b: &(impl Bytes + ?Sized), max_points: usize) -> Result<Layout> {
        let len = b.len();
        let head = b.range(0, 375.min(len) as usize)?.unwrap_or_default();
        if head.len() < 227 || &head[..4] != b"LASF" {
            return Err(bad("not a LAS file: no `LASF` signature and 227-byte header"));
        }
        let (major, minor) = (head[24], head[25]);
        if major != 1 || minor > 4 {
            return Err(bad(format!("version {major}.{minor} is not LAS 1.0 to 1.4")));
        }
        let header_size = le_u16(&head, 94) as u64;
        let offset_to_points = le_u32(&head, 96) as u64;
        let vlr_count = le_u32(&head, 100);
        let point_format = head[104] & 0x3f;
        let compressed = head[104] & 0xc0 != 0;
        let record_len = le_u16(&head, 105) as u64;
        if header_size < 227 || header_size > len {
            return Err(bad(format!("a header size of {header_size} bytes in a file of {len}")));
        }
        if point_format > 10 {
            return Err(bad(format!("unknown point format {point_format} (LAS defines 0 to 10)")));
        }
        let mut points = le_u32(&head, 107) as u64;
        let mut evlrs = Vec::new();
        if minor >= 4 {
            if header_size < 375 {
                return Err(bad(format!("a LAS 1.4 header of {header_size} bytes (it has 375)")));
            }
            let extended = le_u64(&head, 247);
            if extended != 0 {
                points = extended;
            }
            let (mut at, count) = (le_u64(&head, 235), le_u32(&head, 243));
            for n in 0..count {
                let evlr =
                    b.range(at, 60)?.ok_or_else(|| bad(format!("EVLR {n} starts at byte {at}, past the end")))?;
                let length = le_u64(&evlr, 20);
                let end = (at + 60).checked_add(length).filter(|&e| e <= len);
                let end = end.ok_or_else(|| bad(format!("EVLR {n} declares {length} bytes past the end")))?;
                evlrs.push(at..end);
                at = end;
            }
        }
        if offset_to_points > len {
            return Err(bad(format!("points start at byte {offset_to_points}, past the end ({len})")));
        }
        let mut at = header_size;
        let mut laszip = None;
        for n in 0..vlr_count {
            let vlr = b.range(at, 54)?.filter(|_| at + 54 <= offset_to_points);
            let vlr = vlr.ok_or_else(|| bad(format!("VLR {n} of {vlr_count} runs into the point records")))?;
            let length = le_u16(&vlr, 20) as u64;
            if vlr[2..18].starts_with(LASZIP_USER) && le_u16(&vlr, 18) == LASZIP_RECORD && laszip.is_none() {
                laszip = Some((at + 54, length as usize));
            }
            at += 54 + length;
        }
        if at > offset_to_points {
            return Err(bad(format!("the VLRs run {} bytes into the point records", at - offset_to_points)));
        }
        if points > max_points as u64 {
            return Err(Error::TooManyPoints { count: usize::try_from(points).unwrap_or(usize::MAX), max: max_points });
        }
        if compressed {
            let (data_at, length) = laszip.ok_or_else(|| bad("a compressed point format without its LASzip VLR"))?;
            let data = b.range(data_at, length)?.ok_or_else(|| bad("a LASzip VLR past the end"))?;
            Self::check_laszip(&data, record_len)?;
            Self::check_chunk_table(b, offset_to_points)?;
        }
        let body = len - offset_to_points;
        if !compressed && points.saturating_mul(record_len) > body {
            return Err(bad(format!(
                "{points} points of {record_len} bytes declared, {body} bytes of point records present"
            )));
        }
        Ok(Layout { points, evlrs })
    }

    /// The LASzip VLR's items against the header's record length: the decompressor sizes its buffers by the
    /// items, and a header that disagrees with them would have it read records of the wrong size.
    fn check_laszip(data: &[u8], record_len: u64) -> Result<()> {
        if data.len() < 34 {
            return Err(bad("a LASzip VLR shorter than its fixed fields"));
        }
        let items = le_u16(data, 32) as usize;
        if data.len() < 34 + 6 * items {
            return Err(bad(format!("a LASzip VLR of {} bytes for {items} items", data.len())));
        }
        let described: u64 = (0..items).map(|i| le_u16(data, 34 + 6 * i + 2) as u64).sum();
        if described != record_len {
            return Err(bad(format!(
                "the LASzip items describe records of {described} bytes, the header {record_len}"
            )));
        }
        Ok(())
    }

    /// Where LASzip's chunk table is and how many chunks it declares, found as the decompressor finds them
    /// (`laz`'s `ChunkTable::read_offset`), which allocates for that many before it reads one: each chunk is at
    /// least a byte of the file.
    fn check_chunk_table(b: &(impl Bytes + ?Sized), points_start: u64) -> Result<()> {
        let len = b.len();
        let offset_at = |at: u64| -> Result<Option<i64>> { Ok(b.range(at, 8)?.map(|o| le_u64(&o, 0) as i64)) };
        let Some(mut table) = offset_at(points_start)? else {
            return Err(bad("a LAZ without its chunk-table offset"));
        };
        if table <= points_start as i64 {
            table = offset_at(len.saturating_sub(8))?.unwrap_or(0);
            if table <= points_start as i64 {
                // No table: the decompressor reads the chunks in order.
                return Ok(());
            }
        }
        let count = b.range(table as u64 + 4, 4)?.filter(|_| table as u64 + 8 <= len);
        let chunks = count.ok_or_else(|| bad("the LAZ chunk table starts past the end"))?;
        let chunks = le_u32(&chunks, 0) as u64;
        if chunks > len - points_start {
            return Err(bad(format!("the LAZ chunk table declares {chunks} chunks in {} bytes", len - points_start)));
        }
        Ok(())
    }
}
