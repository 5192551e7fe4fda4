//! The rotations of a test-time rotation ensemble: the networks are trained on randomly rotated patches but are
//! not exactly invariant to rotation, so the answers of several passes over the cloud turned (and tiled anew),
//! rotated back and averaged, err less than one pass's.
//!
//! The set is fixed, so that a request gives the same answer every time: the identity first (one rotation is
//! the plain prediction), then rotations drawn uniformly from SO(3) by a seeded stream. Each set is the first
//! `n` of one sequence, so asking for more rotations only adds copies.

use super::Point;

/// The most rotations a request may ask for: the request's inference cost is this many times a plain one's.
pub const MAX_ROTATIONS: usize = 16;

/// A proper rotation, row-major.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rotation([[f32; 3]; 3]);

impl Rotation {
    pub const IDENTITY: Rotation = Rotation([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]);

    /// The rotation of unit quaternion (w, x, y, z), computed in f64.
    fn from_quaternion([w, x, y, z]: [f64; 4]) -> Self {
        let m = [
            [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)],
            [2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x)],
            [2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)],
        ];
        Rotation(m.map(|row| row.map(|v| v as f32)))
    }

    /// `R v`.
    pub fn apply(&self, v: Point) -> Point {
        self.0.map(|row| row[0] * v[0] + row[1] * v[1] + row[2] * v[2])
    }

    /// `Rᵀ v`: a vector of the rotated frame back in the original one.
    pub fn unapply(&self, v: Point) -> Point {
        let m = &self.0;
        std::array::from_fn(|k| m[0][k] * v[0] + m[1][k] * v[1] + m[2][k] * v[2])
    }
}

/// The first `n` rotations of the ensemble sequence (`1 <= n <= MAX_ROTATIONS`): the identity, then uniform
/// random rotations (Shoemake's subgroup algorithm on a SplitMix64 stream of fixed seed).
pub fn ensemble(n: usize) -> Vec<Rotation> {
    let mut state = 0x6765_6f61_7474_6e00u64; // "geoattn\0"
    let mut uniform = move || {
        state = state.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = state;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^= z >> 31;
        (z >> 11) as f64 / (1u64 << 53) as f64
    };
    let tau = std::f64::consts::TAU;
    let mut out = vec![Rotation::IDENTITY];
    while out.len() < n.min(MAX_ROTATIONS) {
        let (u1, u2, u3) = (uniform(), uniform(), uniform());
        let (a, b) = ((1.0 - u1).sqrt(), u1.sqrt());
        out.push(Rotation::from_quaternion([
            b * (tau * u3).cos(),
            a * (tau * u2).sin(),
            a * (tau * u2).cos(),
            b * (tau * u3).sin(),
        ]));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::dot;

    fn columns(r: &Rotation) -> [Point; 3] {
        [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]].map(|e| r.apply(e))
    }

    #[test]
    fn every_rotation_is_proper_and_orthonormal() {
        for r in ensemble(MAX_ROTATIONS) {
            let [a, b, c] = columns(&r);
            for (u, v, want) in [(a, a, 1.0), (b, b, 1.0), (c, c, 1.0), (a, b, 0.0), (a, c, 0.0), (b, c, 0.0)] {
                assert!((dot(u, v) - want).abs() < 1e-6, "{r:?}");
            }
            let det = dot(a, crate::geometry::cross(b, c));
            assert!((det - 1.0).abs() < 1e-6, "det {det} of {r:?}");
        }
    }

    #[test]
    fn unapply_inverts_apply() {
        let v = [0.3, -1.2, 2.5];
        for r in ensemble(MAX_ROTATIONS) {
            let back = r.unapply(r.apply(v));
            assert!(back.iter().zip(v).all(|(x, y)| (x - y).abs() < 1e-5), "{back:?}");
        }
    }

    #[test]
    fn sets_are_prefixes_starting_at_the_identity_and_are_distinct() {
        let all = ensemble(MAX_ROTATIONS);
        assert_eq!(all.len(), MAX_ROTATIONS);
        assert_eq!(ensemble(1), vec![Rotation::IDENTITY]);
        assert_eq!(ensemble(5), all[..5]);
        assert_eq!(ensemble(MAX_ROTATIONS + 10).len(), MAX_ROTATIONS);
        for (i, a) in all.iter().enumerate() {
            for b in &all[..i] {
                // the angle between two rotations: trace(A Bᵀ) = 1 + 2 cos θ; none closer than 10 degrees
                let trace: f32 = columns(a).iter().zip(columns(b)).map(|(x, y)| dot(*x, y)).sum();
                assert!(trace < 1.0 + 2.0 * 10f32.to_radians().cos(), "{a:?} and {b:?} nearly equal");
            }
        }
    }
}
