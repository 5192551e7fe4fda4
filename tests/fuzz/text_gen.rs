//! Text clouds (`.xyz`) and raw f32 bodies.

use super::rng::Rng;

const ODD_TOKENS: &[&str] = &["nan", "inf", "-inf", "1e39", "1e-50", "0x10", "--1", "1e", ".", "+", "٣"];

pub fn xyz(rng: &mut Rng) -> Vec<u8> {
    let mut out = String::new();
    let lines = if rng.chance(5) { 1000 + rng.below(5000) } else { rng.below(40) };
    for _ in 0..lines {
        match rng.below(20) {
            0 => out += "# comment",
            1 => {}
            _ => {
                let fields = if rng.calm || rng.chance(95) { 3 + rng.below(2) } else { rng.below(8) };
                for k in 0..fields {
                    if k > 0 {
                        out += rng.pick(&[" ", "\t", ",", ", ", "  "]);
                    }
                    if rng.odd(3) {
                        out += rng.pick(ODD_TOKENS);
                    } else {
                        out += &rng.float().to_string();
                    }
                }
            }
        }
        out += if rng.chance(10) { "\r\n" } else { "\n" };
    }
    let mut bytes = out.into_bytes();
    if rng.chance(1) {
        let at = rng.below(bytes.len() + 1);
        bytes.insert(at, 0xff);
    }
    bytes
}

pub fn raw(rng: &mut Rng) -> Vec<u8> {
    let len = if rng.chance(5) {
        12 * rng.below(5000)
    } else if rng.chance(70) {
        12 * rng.below(40)
    } else {
        rng.below(500)
    };
    let mut out = Vec::with_capacity(len);
    while out.len() < len {
        out.extend_from_slice(&(rng.float() as f32).to_le_bytes());
    }
    out.truncate(len);
    out
}
