//! A LAS or LAZ that was read, written again with the predictions added (see the module's doc): its header, VLRs and
//! EVLRs as they were, each point record byte for byte with the predictions in its extra bytes. The whole-file
//! writer hands it the whole cloud at once; a run out of core, one block of points at a time in the file's order.

use std::io::{Read, Seek, SeekFrom, Write};

use las::{Builder, PointData, PointDataBuilder, Reader, Vlr, Writer};

use super::layout::{Bytes, Layout};
use super::{
    Added, DESCRIPTOR_LEN, EXTRA_BYTES_RECORD, EXTRA_BYTES_USER, WRITE_BYTES, added, bad, chunk_points, crate_error,
    described, value, write_slab, written,
};
use crate::error::{Error, Result};
use crate::formats::Annotated;

/// The header bytes [`keep_header_fields`] reads.
const KEPT_HEADER: usize = 131;

/// The records of a source being written again, with the predictions added.
pub struct Rewrite<W: Write + Seek + Send + Sync + 'static> {
    reader: Reader,
    chunk: PointData,
    writer: Writer<W>,
    format: las::point::Format,
    transforms: las::Vector<las::Transform>,
    /// Each prediction's dimension and its offset in a record's extra bytes.
    places: Vec<(Added, usize)>,
    /// A record's bytes before its extra bytes, and the whole record, as written.
    base_len: usize,
    out_len: usize,
    /// Records written so far, and the slab of records not yet handed to the writer.
    next: u64,
    points: u64,
    bytes: Vec<u8>,
    /// The source's first header bytes, for [`keep_header_fields`].
    head: Vec<u8>,
}

impl<W: Write + Seek + Send + Sync + 'static> Rewrite<W> {
    /// The rewrite of `source` (its bytes, checked and read by `reader`) into `out`, adding the predictions `shape`
    /// has (the dimensions of those it holds), as LAZ where `compressed`.
    pub(crate) fn new(
        source: &(impl Bytes + ?Sized),
        reader: Reader,
        shape: &Annotated<'_>,
        compressed: bool,
        out: W,
    ) -> Result<Self> {
        let layout = Layout::check(source, usize::MAX)?;
        let header = reader.header().clone();
        let mut builder = Builder::from(header.clone());
        // Every EVLR: the crate's header keeps the first only.
        let mut evlrs = Vec::with_capacity(layout.evlrs.len());
        for r in &layout.evlrs {
            let bytes =
                source.range(r.start, (r.end - r.start) as usize)?.ok_or_else(|| bad("an EVLR past the end"))?;
            evlrs.push(las::raw::Vlr::read_from(&bytes[..], true).map(Vlr::new).map_err(crate_error)?);
        }
        builder.evlrs = evlrs;
        let is_extra_bytes = |v: &Vlr| v.user_id == EXTRA_BYTES_USER && v.record_id == EXTRA_BYTES_RECORD;
        let mut descriptors =
            builder.vlrs.iter().find(|v| is_extra_bytes(v)).map(|v| v.data.clone()).unwrap_or_default();
        descriptors.truncate(descriptors.len() / DESCRIPTOR_LEN * DESCRIPTOR_LEN);
        let (existing, described_len) = described(&descriptors)?;
        let old_extra = header.point_format().extra_bytes as usize;
        if described_len > old_extra {
            return Err(bad(format!(
                "the extra-bytes VLR describes {described_len} bytes a point, the records have {old_extra}"
            )));
        }
        if described_len < old_extra {
            // Undescribed bytes before ours: a type-0 descriptor keeps our dimensions where readers look for them.
            let mut d = [0u8; DESCRIPTOR_LEN];
            d[3] = (old_extra - described_len).min(255) as u8;
            d[4..15].copy_from_slice(b"undescribed");
            descriptors.extend_from_slice(&d);
            if old_extra - described_len > 255 {
                return Err(bad("more than 255 undescribed extra bytes a point"));
            }
        }
        // (dimension, offset in the record's extra bytes): in place where the file has it, appended otherwise.
        let mut places = Vec::new();
        let mut new_extra = old_extra;
        for field in added(shape) {
            match existing.iter().find(|d| d.name == field.name) {
                Some(d) if d.data_type == field.data_type => places.push((field, d.offset)),
                Some(d) => {
                    return Err(Error::InvalidParameter {
                        name: "output",
                        message: format!(
                            "the file's `{}` dimension is of type {}, not geoattn's",
                            field.name, d.data_type
                        ),
                    });
                }
                None => {
                    descriptors.extend_from_slice(&field.descriptor());
                    places.push((field, new_extra));
                    new_extra += field.size();
                }
            }
        }
        let mut format = *header.point_format();
        let base_len = format.len() as usize - old_extra;
        format.extra_bytes = u16::try_from(new_extra).map_err(|_| bad("a point record would pass 65,535 bytes"))?;
        format.is_compressed = compressed;
        builder.point_format = format;
        builder.vlrs.retain(|v| !is_extra_bytes(v));
        builder.vlrs.push(Vlr {
            user_id: EXTRA_BYTES_USER.into(),
            record_id: EXTRA_BYTES_RECORD,
            description: "Extra Bytes Record".into(),
            data: descriptors,
        });
        // The crate writes its own LASzip VLR for LAZ; the source's would describe the old records.
        builder.vlrs.retain(|v| !(v.user_id == "laszip encoded" && v.record_id == 22204));
        let out_header = builder.into_header().map_err(written)?;
        let transforms = *out_header.transforms();
        let options = las::WriterOptions::default().with_laz_parallelism(las::LazParallelism::Yes);
        let writer = Writer::with_options(out, out_header, options).map_err(written)?;
        let chunk = PointDataBuilder::new().for_header(&header).build();
        let head = source.range(0, KEPT_HEADER)?.map(|h| h.into_owned()).unwrap_or_default();
        Ok(Self {
            reader,
            chunk,
            writer,
            format,
            transforms,
            places,
            base_len,
            out_len: base_len + new_extra,
            next: 0,
            points: layout.points,
            bytes: Vec::new(),
            head,
        })
    }

    /// The next `block.points.len()` records of the source, written with `block`'s predictions.
    pub fn write(&mut self, block: &Annotated<'_>) -> Result<()> {
        let m = block.points.len();
        if self.next + m as u64 > self.points {
            return Err(Error::Internal("the LAS file holds fewer points than were predicted".into()));
        }
        let old_len = self.chunk.record_len();
        let step = chunk_points(old_len) as usize;
        let mut done = 0;
        let mut value_bytes = Vec::with_capacity(8);
        while done < m {
            let n = self.reader.fill_points(step.min(m - done) as u64, &mut self.chunk).map_err(crate_error)? as usize;
            if n == 0 {
                return Err(Error::Internal("the LAS file holds fewer points than were predicted".into()));
            }
            for (r, record) in self.chunk.raw_bytes().chunks_exact(old_len).enumerate() {
                let start = self.bytes.len();
                self.bytes.extend_from_slice(record);
                self.bytes.resize(start + self.out_len, 0);
                for (field, at) in &self.places {
                    value_bytes.clear();
                    value(block, field, done + r, &mut value_bytes);
                    let at = start + self.base_len + at;
                    self.bytes[at..at + value_bytes.len()].copy_from_slice(&value_bytes);
                }
            }
            done += n;
            if self.bytes.len() >= WRITE_BYTES {
                write_slab(&mut self.writer, self.format, self.transforms, &mut self.bytes)?;
            }
        }
        self.next += m as u64;
        Ok(())
    }

    /// The file written out, with the header fields the crate rewrites as the source had them.
    pub fn finish(mut self) -> Result<W>
    where
        W: Read,
    {
        write_slab(&mut self.writer, self.format, self.transforms, &mut self.bytes)?;
        if self.next != self.points {
            return Err(Error::Internal("the LAS file holds more points than were predicted".into()));
        }
        let mut out = self.writer.into_inner().map_err(written)?;
        let io = |e: std::io::Error| Error::Internal(format!("writing LAS: {e}"));
        let mut head = vec![0u8; KEPT_HEADER];
        out.seek(SeekFrom::Start(0)).map_err(io)?;
        out.read_exact(&mut head).map_err(io)?;
        keep_header_fields(&self.head, &mut head);
        out.seek(SeekFrom::Start(0)).map_err(io)?;
        out.write_all(&head).map_err(io)?;
        out.seek(SeekFrom::End(0)).map_err(io)?;
        Ok(out)
    }
}

/// What the `las` crate rewrites in a header it was given, as the file had it: its version (the crate lifts a
/// 1.1 file with GPS standard time to 1.2) and the legacy point counts (which it fills in where LAS 1.4's point
/// formats 6 to 10 have them zero). The points and their returns are the file's, so the counts are too.
fn keep_header_fields(source: &[u8], out: &mut [u8]) {
    let same_layout = source.len() >= KEPT_HEADER && out.len() >= KEPT_HEADER && source[94..96] == out[94..96];
    if same_layout {
        out[24..26].copy_from_slice(&source[24..26]);
        out[107..KEPT_HEADER].copy_from_slice(&source[107..KEPT_HEADER]);
    }
}
