//! A chunk's neighbour lists, kept on disk between the two passes that orient it: the view from outside finds them
//! (`splat_chunk`), the orientation reads them back (`orient_chunk`) instead of searching the same points again.
//! Little-endian u32: the row length `k`, then `k` indices a point in the chunk's order.

use std::path::{Path, PathBuf};

use super::scratch::ScratchDir;
use crate::geometry::knn::NearestRows;

pub fn path(dir: &ScratchDir, chunk: usize) -> PathBuf {
    dir.file(&format!("chunk-{chunk}.neighbours"))
}

pub fn write(path: &Path, rows: &NearestRows) -> Result<(), String> {
    let mut bytes = Vec::with_capacity(4 * (rows.rows.len() + 1));
    bytes.extend_from_slice(&(rows.k as u32).to_le_bytes());
    bytes.extend(rows.rows.iter().flat_map(|i| i.to_le_bytes()));
    std::fs::write(path, bytes).map_err(|e| format!("{}: {e}", path.display()))
}

/// The lists of a chunk of `points` points, `None` where none were kept (a chunk too small to splat).
pub fn read(path: &Path, points: usize) -> Result<Option<NearestRows>, String> {
    let bytes = match std::fs::read(path) {
        Ok(bytes) => bytes,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(format!("{}: {e}", path.display())),
    };
    let words: Vec<u32> = bytes.chunks_exact(4).map(|w| u32::from_le_bytes(w.try_into().expect("4 bytes"))).collect();
    let Some((&k, rows)) = words.split_first() else { return Ok(None) };
    if rows.len() != k as usize * points || rows.iter().any(|&j| j as usize >= points) {
        return Err(format!("{}: neighbour lists that do not fit the chunk's {points} points", path.display()));
    }
    let _ = std::fs::remove_file(path);
    Ok(Some(NearestRows { rows: rows.to_vec(), k: k as usize }))
}
