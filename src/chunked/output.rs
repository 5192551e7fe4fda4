//! The answer file of a run out of core, written a block of points at a time in the input's order: PLY, NPY or xyz
//! through the same encoders as a whole run, or the scanner file it read written again with the predictions added
//! (a LAS or LAZ from a LAS or LAZ, an E57 from an E57), losing nothing of it.

use std::fs::File;
use std::io::{BufWriter, Write as _};
use std::path::Path;

use crate::formats::stream::PointFile;
use crate::formats::{self, Annotated, Format};

/// An output being written.
pub(super) enum Output {
    Encoded { out: BufWriter<File>, format: Format, bytes: Vec<u8> },
    // Boxed: a LAS writer's state is a few hundred bytes, the other outputs' a few dozen.
    Las(Box<formats::las::Rewrite<File>>),
    E57(formats::e57::Rewrite),
}

/// Whether `format` can be written out of core from `input`, or why not.
pub fn check(output: &Path, format: Format, input: Format) -> Result<(), String> {
    let rewrites_its_input = match format {
        Format::Ply | Format::Npy | Format::Xyz => return Ok(()),
        Format::Las | Format::Laz => matches!(input, Format::Las | Format::Laz),
        Format::E57 => input == Format::E57,
        _ => false,
    };
    if rewrites_its_input {
        return Ok(());
    }
    Err(format!(
        "{}: a cloud over the memory limit is read in chunks, and out of core writes .ply, .npy or .xyz, or the \
         scanner file it read again with the predictions added (.las or .laz from a LAS or LAZ, .e57 from an E57); \
         or raise --memory-limit to write this format whole",
        output.display()
    ))
}

impl Output {
    /// Creates `path` as `format` for the points of `input`, with the predictions `shape` has.
    pub fn create(path: &Path, format: Format, input: &PointFile, shape: &Annotated<'_>) -> Result<Self, String> {
        check(path, format, input.format())?;
        let io = |e: std::io::Error| format!("{}: {e}", path.display());
        // Read as well as written: the scanner writers read back what they wrote (a header, a page's checksum).
        let file = File::options().read(true).write(true).create(true).truncate(true).open(path).map_err(io)?;
        let failed = |e: crate::Error| format!("{}: {e}", path.display());
        Ok(match format {
            Format::Las | Format::Laz => {
                let rewrite = formats::las::rewrite_file(input.path(), shape, format == Format::Laz, file);
                Self::Las(Box::new(rewrite.map_err(failed)?))
            }
            Format::E57 => {
                Self::E57(formats::e57::rewrite_file(input.path(), shape, input.len(), file).map_err(failed)?)
            }
            _ => {
                let mut out = BufWriter::with_capacity(1 << 20, file);
                match format {
                    Format::Ply => out.write_all(formats::ply::encode_header(shape, input.len()).as_bytes()),
                    Format::Npy => out.write_all(&formats::npy::header("<f4", input.len(), formats::npy::COLUMNS)),
                    _ => Ok(()),
                }
                .map_err(io)?;
                Self::Encoded { out, format, bytes: Vec::new() }
            }
        })
    }

    /// The next block of points, with their predictions.
    pub fn write(&mut self, block: &Annotated<'_>) -> Result<(), String> {
        match self {
            Self::Encoded { out, format, bytes } => {
                bytes.clear();
                match format {
                    Format::Ply => formats::ply::encode_records(block, bytes),
                    Format::Npy => formats::npy::encode_rows(block, bytes),
                    _ => bytes.extend(formats::xyz::encode(block)),
                }
                out.write_all(bytes).map_err(|e| e.to_string())
            }
            Self::Las(rewrite) => rewrite.write(block).map_err(|e| e.to_string()),
            Self::E57(rewrite) => rewrite.write(block).map_err(|e| e.to_string()),
        }
    }

    /// Every block written: the file complete.
    pub fn finish(self) -> Result<(), String> {
        match self {
            Self::Encoded { mut out, .. } => out.flush().map_err(|e| e.to_string()),
            Self::Las(rewrite) => rewrite.finish().map(drop).map_err(|e| e.to_string()),
            Self::E57(rewrite) => rewrite.finish().map_err(|e| e.to_string()),
        }
    }
}
