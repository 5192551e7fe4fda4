//! A small deterministic generator: every fuzz case is rebuilt from its seed alone, so that a failure
//! printed by CI replays on any machine.

pub struct Rng {
    state: u64,
    /// A calm case gets no rare oddities in its values, so that large inputs reach the end of the decoder.
    pub calm: bool,
}

/// splitmix64: spreads consecutive case numbers into unrelated seeds.
pub fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

impl Rng {
    pub fn new(seed: u64) -> Self {
        Rng { state: mix(seed) | 1, calm: false }
    }

    pub fn next_u64(&mut self) -> u64 {
        // xorshift64*
        self.state ^= self.state >> 12;
        self.state ^= self.state << 25;
        self.state ^= self.state >> 27;
        self.state.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }

    /// Uniform in `0..n` (0 when `n` is 0).
    pub fn below(&mut self, n: usize) -> usize {
        if n == 0 { 0 } else { (self.next_u64() % n as u64) as usize }
    }

    /// True with probability `percent` / 100.
    pub fn chance(&mut self, percent: usize) -> bool {
        self.below(100) < percent
    }

    pub fn pick<T: Copy>(&mut self, items: &[T]) -> T {
        items[self.below(items.len())]
    }

    pub fn bytes(&mut self, n: usize) -> Vec<u8> {
        (0..n).map(|_| self.next_u64() as u8).collect()
    }

    /// A rare oddity, `per_mille` times in a thousand, never in a calm case.
    pub fn odd(&mut self, per_mille: usize) -> bool {
        !self.calm && self.below(1000) < per_mille
    }

    /// A float that is usually ordinary and sometimes an edge: zero, tiny, huge, infinite or NaN.
    pub fn float(&mut self) -> f64 {
        match if self.calm { 50 } else { self.below(100) } {
            0 => self.pick(&[0.0, -0.0, f64::MIN_POSITIVE, 1e-45, 3.5e38, 1e39, f64::MAX, f64::INFINITY, f64::NAN]),
            1 => f64::from_bits(self.next_u64()),
            2..=9 => self.pick(&[0.0, 1.0, -1.0, 0.5, 255.0, 1e6, 1e-6]),
            _ => (self.next_u64() as i64 as f64) / (1u64 << 60) as f64 * 10.0,
        }
    }
}

/// Counts and sizes that break naive arithmetic: the edges of u8..u64 and i64, and numbers whose product
/// with a small element size wraps 64 bits.
pub const EDGE_COUNTS: &[u64] = &[
    0,
    1,
    2,
    3,
    7,
    255,
    256,
    65_535,
    65_536,
    2_147_483_647,
    2_147_483_648,
    4_294_967_295,
    4_294_967_296,
    1 << 40,
    (1 << 62) + 1,
    6_148_914_691_236_517_206,
    6_148_914_691_236_517_207,
    (u64::MAX / 12) + 1,
    (u64::MAX / 8) + 1,
    (u64::MAX / 4) + 1,
    i64::MAX as u64,
    u64::MAX - 1,
    u64::MAX,
];

/// A count as text: mostly small, sometimes an edge, sometimes not a count at all.
pub fn count_text(rng: &mut Rng) -> String {
    match rng.below(20) {
        0..=13 => rng.below(6).to_string(),
        14..=18 => rng.pick(EDGE_COUNTS).to_string(),
        _ => rng.pick(&["-1", "1e3", "0x10", "", "99999999999999999999999", "3.0", "+2", " 4"]).to_string(),
    }
}
