//! `geoattn tile`: the patches the learned models' pipeline cuts a cloud into, so that training can cut its
//! patches as the server does (models/training/server_patches.py). Part of the binary, not the library.

use geoattn::config::TileArgs;
use geoattn::formats;
use geoattn::geometry::UnitFrame;
use geoattn::geometry::knn::KnnIndex;
use geoattn::geometry::tiling::{Tiling, TilingParams, tile};

use crate::read_input;

pub fn run(args: TileArgs) -> Result<(), String> {
    let (format, bytes) = read_input(&args.input)?;
    let points = formats::decode_points(format, bytes, args.max_points).map_err(|e| e.to_string())?;
    // The pipeline tiles in the cloud's unit frame; the same frame gives the same floating-point decisions.
    let points = UnitFrame::of(&points).apply_all(&points);
    let params = TilingParams::with_cell_fraction(args.patch_points as usize, args.cell_fraction);
    let tiling = tile(&points, &KnnIndex::new(&points), params);
    std::fs::write(&args.output, encode(&tiling)).map_err(|e| format!("{}: {e}", args.output.display()))?;
    eprintln!(
        "{}: {} points, {} patches of {} -> {}",
        args.input.display(),
        points.len(),
        tiling.patches.len(),
        tiling.patch_points,
        args.output.display()
    );
    Ok(())
}

/// `.npy` uint32 [patches, patch points], C order.
fn encode(tiling: &Tiling) -> Vec<u8> {
    let (rows, cols) = (tiling.patches.len(), tiling.patch_points);
    let mut out = formats::npy::header("<u4", rows, cols);
    out.reserve(rows * cols * 4);
    for patch in &tiling.patches {
        for &i in &patch.indices {
            out.extend_from_slice(&i.to_le_bytes());
        }
    }
    out
}
