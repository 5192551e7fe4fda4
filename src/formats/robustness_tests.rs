//! Mutated inputs for every decoder: whatever the bytes, a decoder answers (points or a typed error) without
//! panicking, and a header's claims never make it loop beyond what the bytes hold.

use std::time::Duration;

use super::*;

/// xorshift64*: deterministic, so that a failing case replays from its index.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545F4914F6CDD1D)
    }

    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
}

/// Numbers a lying header likes: zero, the edges of the integer types, negatives, more digits than fit.
const ODD_NUMBERS: [&str; 7] =
    ["0", "1", "-1", "4294967295", "18446744073709551615", "99999999999999999999999", "1e308"];

fn mutate(rng: &mut Rng, seed: &[u8]) -> Vec<u8> {
    let mut b = seed.to_vec();
    for _ in 0..1 + rng.below(4) {
        match rng.below(5) {
            0 if !b.is_empty() => {
                let i = rng.below(b.len());
                b[i] ^= 1 << rng.below(8);
            }
            1 => b.truncate(rng.below(b.len() + 1)),
            2 => {
                // Replace a run of digits (a count, a size, a coordinate) with an odd number.
                let starts: Vec<usize> =
                    (0..b.len()).filter(|&i| b[i].is_ascii_digit() && (i == 0 || !b[i - 1].is_ascii_digit())).collect();
                if let Some(&start) = starts.get(rng.below(starts.len())) {
                    let end = (start..b.len()).find(|&i| !b[i].is_ascii_digit()).unwrap_or(b.len());
                    let odd = ODD_NUMBERS[rng.below(ODD_NUMBERS.len())].as_bytes();
                    b.splice(start..end, odd.iter().copied());
                }
            }
            3 => {
                let at = rng.below(b.len() + 1);
                let junk: Vec<u8> = (0..1 + rng.below(8)).map(|_| rng.next() as u8).collect();
                b.splice(at..at, junk);
            }
            _ if !b.is_empty() => {
                // Repeat a slice: more elements, properties or lines than declared.
                let start = rng.below(b.len());
                let end = start + rng.below(b.len() - start + 1);
                let copy = b[start..end].to_vec();
                b.splice(end..end, copy);
            }
            _ => {}
        }
    }
    b
}

fn seeds() -> Vec<(Format, Vec<u8>)> {
    let points = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.5], [0.0, 1.0, -2.0], [0.25, 0.75, 1.0]];
    let normals = [[0.0, 0.0, 1.0]; 4];
    let sharp = [false, true, false, true];
    let prob = [0.1, 0.9, 0.2, 0.8];
    let cloud = Annotated {
        points: &points,
        normals: Some(&normals),
        sharp: Some(&sharp),
        sharp_probability: Some(&prob),
        orient_confidence: Some(&prob),
        file: &crate::formats::FileContext::PLAIN,
    };
    let ascii_ply = "ply\nformat ascii 1.0\nelement face 1\nproperty list uchar int vertex_indices\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nproperty uchar red\nend_header\n3 0 1 2\n0 0 0 255\n1 0 0 0\n0 1 0.5 7\n";
    vec![
        (Format::Ply, ply::encode(&cloud)),
        (Format::Ply, ascii_ply.as_bytes().to_vec()),
        // An element without properties before the vertices, whose count the mutations inflate.
        (Format::Ply, ascii_ply.replace("element face 1\n", "element empty 2\nelement face 1\n").into_bytes()),
        (Format::Npy, npy::encode(&cloud)),
        (Format::Xyz, xyz::encode(&cloud)),
        (Format::RawF32, raw::encode(&points)),
        (Format::Json, br#"{"points": [[0, 0, 0], [1, 0, 0.5], [0, 1, -2]]}"#.to_vec()),
    ]
}

#[test]
fn mutated_inputs_never_panic_or_spin() {
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let mut rng = Rng(0x9E3779B97F4A7C15);
        for (format, seed) in seeds() {
            assert!(decode(format, seed.clone(), 1000).is_ok(), "{format:?}: the seed itself decodes");
            for case in 0..4000 {
                let bytes = mutate(&mut rng, &seed);
                let answer = std::panic::catch_unwind(|| decode(format, bytes.clone(), 1000));
                assert!(answer.is_ok(), "{format:?} case {case} panicked on {:?}", String::from_utf8_lossy(&bytes));
            }
        }
        tx.send(()).unwrap();
    });
    // 28 000 decodes of inputs under 1 kB: a minute means one of them loops over a count it was not given.
    match rx.recv_timeout(Duration::from_secs(60)) {
        Ok(()) => {}
        Err(std::sync::mpsc::RecvTimeoutError::Timeout) => panic!("a mutated input made a decoder spin"),
        Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => panic!("a mutated input failed a check (see above)"),
    }
}
