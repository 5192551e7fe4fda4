//! `.npy` files: the magic, a version, a header length that is right or lies, a header dict with the three
//! keys in any order (or missing, or mistyped), shapes near overflow, and data of about the declared size.

use super::rng::{EDGE_COUNTS, Rng};

pub fn generate(rng: &mut Rng) -> Vec<u8> {
    let descr = if rng.chance(95) {
        rng.pick(&["<f4", "<f8", ">f4", ">f8", "|f4", "=f8"])
    } else {
        rng.pick(&["<i4", "<f2", "f4", "", "<f4'"])
    };
    let fortran = if rng.chance(95) { rng.pick(&["True", "False"]) } else { rng.pick(&["true", "1", ""]) };
    let ndim = if rng.chance(85) { 2 } else { rng.below(4) };
    let dims: Vec<String> = (0..ndim)
        .enumerate()
        .map(|(k, _)| match rng.below(20) {
            0..=1 => rng.pick(EDGE_COUNTS).to_string(),
            2 => rng.pick(&["-1", "3L", "x", "", "1e3"]).to_string(),
            _ if k == 1 => (if rng.chance(90) { 3 + rng.below(2) } else { rng.below(70) }).to_string(),
            _ => (if rng.chance(5) { 1000 + rng.below(4000) } else { rng.below(20) }).to_string(),
        })
        .collect();
    let shape = match dims.len() {
        1 => format!("({},)", dims[0]),
        _ => format!("({})", dims.join(", ")),
    };
    let mut entries =
        vec![format!("'descr': '{descr}'"), format!("'fortran_order': {fortran}"), format!("'shape': {shape}")];
    if rng.chance(3) {
        entries.remove(rng.below(entries.len()));
    }
    for i in (1..entries.len()).rev() {
        entries.swap(i, rng.below(i + 1));
    }
    let mut header = format!("{{{}, }}", entries.join(", "));
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');

    let version = if rng.chance(95) { rng.pick(&[1u8, 2, 3]) } else { rng.pick(&[0u8, 4, 255]) };
    let mut out = b"\x93NUMPY".to_vec();
    out.extend_from_slice(&[version, 0]);
    let true_len = header.len() as u64;
    let declared =
        if rng.chance(95) { true_len } else { rng.pick(&[0, true_len + 1, true_len - 1, 0xFFFF, u32::MAX as u64]) };
    if version == 1 {
        out.extend_from_slice(&(declared as u16).to_le_bytes());
    } else {
        out.extend_from_slice(&(declared as u32).to_le_bytes());
    }
    out.extend_from_slice(header.as_bytes());

    // Data for the declared rows when they are few, a little more or less sometimes.
    let rows: usize = dims.first().and_then(|d| d.parse::<usize>().ok()).unwrap_or(1).min(5000);
    let cols: usize = dims.get(1).and_then(|d| d.parse::<usize>().ok()).unwrap_or(3).min(8);
    let width = if descr.ends_with('8') { 8 } else { 4 };
    let mut len = rows * cols * width;
    if rng.chance(10) {
        len = len.saturating_sub(rng.below(8)) + rng.below(8);
    }
    out.extend(rng.bytes(len));
    out
}
