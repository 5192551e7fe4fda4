//! Scanner files: real E57 and LAS/LAZ files (libE57Format's and las-rs's test sets, in `../shared`) with their
//! header fields set to edge values, and PCD files made here in their three kinds with edge counts and sizes.

use std::sync::OnceLock;

use super::rng::{EDGE_COUNTS, Rng, count_text};

fn shared(path: &str) -> Vec<u8> {
    let at = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/scanner_files").join(path);
    std::fs::read(&at).unwrap_or_else(|e| panic!("{}: {e} (the scanner files live in ../shared)", at.display()))
}

fn seeds(files: &'static [&'static str], cell: &'static OnceLock<Vec<Vec<u8>>>) -> &'static [Vec<u8>] {
    cell.get_or_init(|| files.iter().map(|f| shared(f)).collect())
}

/// Overwrite `width` bytes at `at` with an edge count (or a small one), little-endian.
fn set(rng: &mut Rng, b: &mut [u8], at: usize, width: usize) {
    if at + width > b.len() {
        return;
    }
    let v = if rng.chance(70) { rng.pick(EDGE_COUNTS) } else { rng.below(64) as u64 };
    b[at..at + width].copy_from_slice(&v.to_le_bytes()[..width]);
}

pub fn e57(rng: &mut Rng) -> Vec<u8> {
    static SEEDS: OnceLock<Vec<Vec<u8>>> = OnceLock::new();
    let files =
        &["e57/tiny_spherical.e57", "e57/integer_intensity.e57", "e57/tiny_pc_and_images.e57", "e57/empty_pc.e57"];
    let mut b = rng.pick(&seeds(files, &SEEDS).iter().collect::<Vec<_>>()).clone();
    // The header: file length, XML offset and length, page size.
    for _ in 0..rng.below(3) {
        let field = rng.pick(&[16usize, 24, 32, 40]);
        set(rng, &mut b, field, 8);
    }
    b
}

pub fn las(rng: &mut Rng) -> Vec<u8> {
    static SEEDS: OnceLock<Vec<Vec<u8>>> = OnceLock::new();
    let files = &["las/autzen.las", "las/autzen.laz"];
    let mut b = rng.pick(&seeds(files, &SEEDS).iter().collect::<Vec<_>>()).clone();
    // Header size, offset to points, VLR count, point format, record length, legacy count; a VLR's length.
    for _ in 0..rng.below(3) {
        let (at, width) =
            rng.pick(&[(94usize, 2usize), (96, 4), (100, 4), (104, 1), (105, 2), (107, 4), (247, 8), (227 + 20, 2)]);
        set(rng, &mut b, at, width);
    }
    b
}

pub fn pcd(rng: &mut Rng) -> Vec<u8> {
    let kind = rng.pick(&["ascii", "binary", "binary_compressed"]);
    let points = if rng.chance(80) { rng.below(40) } else { rng.pick(EDGE_COUNTS) as usize };
    let written = if rng.chance(80) { points.min(40) } else { rng.below(40) };
    let count = if rng.chance(90) { "1".to_string() } else { count_text(rng) };
    let declared = if rng.chance(85) { points.to_string() } else { count_text(rng) };
    let mut b = format!(
        "# .PCD v0.7\nVERSION 0.7\nFIELDS x y z rgb\nSIZE 4 4 4 4\nTYPE F F F {}\nCOUNT 1 1 1 {count}\nWIDTH {declared}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {declared}\nDATA {kind}\n",
        rng.pick(&["F", "U", "I", "X"])
    )
    .into_bytes();
    let value = |rng: &mut Rng| rng.float() as f32;
    match kind {
        "ascii" => {
            for _ in 0..written {
                let line: Vec<String> = (0..4).map(|_| value(rng).to_string()).collect();
                b.extend_from_slice(line.join(" ").as_bytes());
                b.push(b'\n');
            }
        }
        "binary" => {
            for _ in 0..written * 4 {
                let v = value(rng);
                b.extend_from_slice(&v.to_le_bytes());
            }
        }
        _ => {
            let raw: Vec<u8> = (0..written * 4).flat_map(|_| value(rng).to_le_bytes()).collect();
            let mut packed = Vec::new();
            for run in raw.chunks(32) {
                packed.push((run.len() - 1) as u8);
                packed.extend_from_slice(run);
            }
            let compressed = if rng.chance(85) { packed.len() as u64 } else { rng.pick(EDGE_COUNTS) };
            let uncompressed = if rng.chance(85) { raw.len() as u64 } else { rng.pick(EDGE_COUNTS) };
            b.extend_from_slice(&(compressed as u32).to_le_bytes());
            b.extend_from_slice(&(uncompressed as u32).to_le_bytes());
            b.extend_from_slice(&packed);
        }
    }
    b
}
