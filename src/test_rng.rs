//! The tests' deterministic random numbers (xorshift), so that a cloud is the same on every run.

pub struct Rng(pub u64);

impl Rng {
    /// Uniform in [0, 1), 24 bits.
    pub fn next(&mut self) -> f32 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        (self.0 >> 40) as f32 / (1u64 << 24) as f32
    }
}

/// `n` numbers uniform in [-0.5, 0.5) from `seed`: a tensor's worth of test values.
pub fn centred(n: usize, seed: u64) -> Vec<f32> {
    let mut rng = Rng(seed);
    (0..n).map(|_| rng.next() - 0.5).collect()
}
