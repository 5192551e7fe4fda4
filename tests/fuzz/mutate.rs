//! Byte-level mutations applied on top of the structured generators: they break what the grammar made in
//! the ways real corruption and hostile clients do.

use super::rng::{EDGE_COUNTS, Rng};

pub fn mutate(rng: &mut Rng, mut b: Vec<u8>) -> Vec<u8> {
    for _ in 0..1 + rng.below(4) {
        match rng.below(7) {
            0 if !b.is_empty() => {
                let i = rng.below(b.len());
                b[i] ^= 1 << rng.below(8);
            }
            1 => b.truncate(rng.below(b.len() + 1)),
            2 => replace_a_number(rng, &mut b),
            3 => {
                let at = rng.below(b.len() + 1);
                let n = 1 + rng.below(16);
                let junk = rng.bytes(n);
                b.splice(at..at, junk);
            }
            4 if !b.is_empty() => {
                // Repeat a slice: more elements, properties, lines or fields than declared.
                let start = rng.below(b.len());
                let end = start + rng.below((b.len() - start).min(256) + 1);
                let copy = b[start..end].to_vec();
                b.splice(end..end, copy);
            }
            5 if !b.is_empty() => {
                // Overwrite up to 8 bytes with an edge count in binary (a length field, a list count).
                let at = rng.below(b.len());
                let v = rng.pick(EDGE_COUNTS).to_le_bytes();
                for (k, byte) in v.iter().take(1 + rng.below(8)).enumerate() {
                    if let Some(slot) = b.get_mut(at + k) {
                        *slot = *byte;
                    }
                }
            }
            _ if !b.is_empty() => {
                let start = rng.below(b.len());
                b.drain(start..(start + 1 + rng.below(16)).min(b.len()));
            }
            _ => {}
        }
    }
    b
}

/// Replace a run of ASCII digits (a count, a size, a coordinate) with an edge count.
fn replace_a_number(rng: &mut Rng, b: &mut Vec<u8>) {
    let starts: Vec<usize> =
        (0..b.len()).filter(|&i| b[i].is_ascii_digit() && (i == 0 || !b[i - 1].is_ascii_digit())).collect();
    if let Some(&start) = starts.get(rng.below(starts.len())) {
        let end = (start..b.len()).find(|&i| !b[i].is_ascii_digit()).unwrap_or(b.len());
        let odd = rng.pick(EDGE_COUNTS).to_string().into_bytes();
        b.splice(start..end, odd);
    }
}
