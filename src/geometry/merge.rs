//! Merging per-patch predictions into one answer per point.
//!
//! A point in several patches gets several votes. Each vote is weighted by a Gaussian of the point's
//! distance to its patch centre, normalised by the patch radius, so predictions made deep inside a patch
//! (where the network saw the whole neighbourhood) dominate those made at its border. Normals are
//! unoriented, so each vote is first flipped to agree with the point's highest-weight vote. Non-finite votes
//! (a network fed a degenerate patch, e.g. one point repeated) are ignored.

use rayon::prelude::*;

use super::{Point, dist2, dot, normalize_or, tiling::Tiling};

/// Gaussian width in units of the patch radius: weight 0.14 at half the radius, 3e-4 at the border. A point's
/// votes from near a patch's border (where the networks err most) count little beside one from deep inside a
/// patch; averaging votes of different depths gains less than the deepest vote alone loses.
pub const WEIGHT_SIGMA: f32 = 0.25;
/// Floor so that a point seen only at patch borders still gets its votes counted.
const MIN_WEIGHT: f32 = 1e-6;

/// Weight of a vote from a point at `distance` from the centre of a patch of `radius`.
pub fn vote_weight(distance: f32, radius: f32) -> f32 {
    if radius <= 0.0 || !radius.is_finite() {
        return 1.0;
    }
    let t = distance / (radius * WEIGHT_SIGMA);
    (-0.5 * t * t).exp().max(MIN_WEIGHT)
}

/// Weights of every real entry of every patch, in patch order.
pub fn patch_weights(points: &[Point], tiling: &Tiling) -> Vec<Vec<f32>> {
    tiling
        .patches
        .par_iter()
        .map(|patch| {
            let c = points[patch.centre as usize];
            patch.indices[..patch.real_len]
                .iter()
                .map(|&i| vote_weight(dist2(points[i as usize], c).sqrt(), patch.radius))
                .collect()
        })
        .collect()
}

/// Every point's votes: the (patch, entry) pairs that name it, in patch order, so that each point's votes are
/// read in the order a pass over the patches would meet them and a point's sums come out the same whichever
/// thread makes them.
struct VotesByPoint {
    /// Point `i`'s votes are `votes[start[i]..start[i + 1]]`.
    start: Vec<usize>,
    votes: Vec<(u32, u32)>,
}

impl VotesByPoint {
    fn of(m: usize, tiling: &Tiling) -> Self {
        let mut start = vec![0usize; m + 1];
        for patch in &tiling.patches {
            for &i in &patch.indices[..patch.real_len] {
                start[i as usize + 1] += 1;
            }
        }
        for i in 0..m {
            start[i + 1] += start[i];
        }
        let mut next = start.clone();
        let mut votes = vec![(0u32, 0u32); start[m]];
        for (p, patch) in tiling.patches.iter().enumerate() {
            for (j, &i) in patch.indices[..patch.real_len].iter().enumerate() {
                votes[next[i as usize]] = (p as u32, j as u32);
                next[i as usize] += 1;
            }
        }
        Self { start, votes }
    }

    fn of_point(&self, i: usize) -> impl Iterator<Item = (usize, usize)> + '_ {
        self.votes[self.start[i]..self.start[i + 1]].iter().map(|&(p, j)| (p as usize, j as usize))
    }
}

/// Merge per-patch normals (`normals[p][j]` for entry `j` of patch `p`) into `m` unit normals: each point's
/// highest-weight finite vote is its sign reference, and the votes, flipped to agree with it, are summed by weight.
/// Points that got no vote (cannot happen with a complete tiling) get `[0, 0, 1]`.
pub fn merge_normals(m: usize, tiling: &Tiling, weights: &[Vec<f32>], normals: &[Vec<Point>]) -> Vec<Point> {
    let by_point = VotesByPoint::of(m, tiling);
    (0..m)
        .into_par_iter()
        .map(|i| {
            let finite = || by_point.of_point(i).filter(|&(p, j)| normals[p][j].iter().all(|c| c.is_finite()));
            let (mut best_w, mut reference) = (-1.0f32, [0.0f32; 3]);
            for (p, j) in finite() {
                if weights[p][j] > best_w {
                    best_w = weights[p][j];
                    reference = normals[p][j];
                }
            }
            let mut acc = [0.0f32; 3];
            for (p, j) in finite() {
                let n = normals[p][j];
                let w = if dot(n, reference) < 0.0 { -weights[p][j] } else { weights[p][j] };
                for k in 0..3 {
                    acc[k] += w * n[k];
                }
            }
            normalize_or(acc, normalize_or(reference, [0.0, 0.0, 1.0]))
        })
        .collect()
}

/// Weighted mean of per-patch scalars (e.g. sharp probabilities). Points without votes get 0.
pub fn merge_scalar(m: usize, tiling: &Tiling, weights: &[Vec<f32>], values: &[Vec<f32>]) -> Vec<f32> {
    let by_point = VotesByPoint::of(m, tiling);
    (0..m)
        .into_par_iter()
        .map(|i| {
            let (mut sum, mut wsum) = (0.0f64, 0.0f64);
            for (p, j) in by_point.of_point(i).filter(|&(p, j)| values[p][j].is_finite()) {
                sum += (weights[p][j] * values[p][j]) as f64;
                wsum += weights[p][j] as f64;
            }
            if wsum > 0.0 { (sum / wsum) as f32 } else { 0.0 }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::tiling::Patch;

    fn tiling(patches: Vec<(u32, Vec<u32>, f32)>) -> Tiling {
        let n = patches[0].1.len();
        Tiling {
            patch_points: n,
            patches: patches
                .into_iter()
                .map(|(centre, indices, radius)| Patch {
                    centre,
                    real_len: indices.len(),
                    cell_len: indices.len(),
                    indices,
                    radius,
                })
                .collect(),
        }
    }

    #[test]
    fn weights_fall_with_distance() {
        assert!((vote_weight(0.0, 1.0) - 1.0).abs() < 1e-6);
        assert!(vote_weight(0.25, 1.0) > vote_weight(0.5, 1.0));
        assert!(vote_weight(1.0, 1.0) > 0.0);
        assert!((vote_weight(WEIGHT_SIGMA, 1.0) - (-0.5f32).exp()).abs() < 1e-6);
    }

    #[test]
    fn opposite_votes_are_sign_aligned_not_cancelled() {
        // Point 0 is in two patches that predict opposite (but equally valid) unoriented normals.
        let t = tiling(vec![(0, vec![0, 1], 1.0), (1, vec![1, 0], 1.0)]);
        let w = vec![vec![1.0, 0.5], vec![1.0, 0.2]];
        let normals = vec![vec![[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]], vec![[0.0, 0.0, -1.0], [0.0, 0.0, -1.0]]];
        let merged = merge_normals(2, &t, &w, &normals);
        // Point 0's best vote (w=1.0) says +z; point 1's best vote (w=1.0 in patch 1) says -z.
        assert_eq!(merged[0], [0.0, 0.0, 1.0]);
        assert_eq!(merged[1], [0.0, 0.0, -1.0]);
    }

    #[test]
    fn heavier_vote_dominates_the_direction() {
        let t = tiling(vec![(0, vec![0], 1.0), (0, vec![0], 1.0)]);
        let s = std::f32::consts::FRAC_1_SQRT_2;
        let w = vec![vec![0.9], vec![0.1]];
        let normals = vec![vec![[0.0, 0.0, 1.0]], vec![[s, 0.0, -s]]]; // second flipped before averaging
        let n = merge_normals(1, &t, &w, &normals)[0];
        assert!((dot(n, n) - 1.0).abs() < 1e-5);
        assert!(n[2] > 0.9 && n[0] < 0.0, "{n:?}");
    }

    #[test]
    fn scalar_is_weighted_mean() {
        let t = tiling(vec![(0, vec![0, 1], 1.0), (1, vec![1, 0], 1.0)]);
        let w = vec![vec![3.0, 1.0], vec![1.0, 1.0]];
        let v = vec![vec![1.0, 0.0], vec![0.0, 0.0]];
        let s = merge_scalar(2, &t, &w, &v);
        assert!((s[0] - 0.75).abs() < 1e-6);
        assert_eq!(s[1], 0.0);
    }

    #[test]
    fn non_finite_votes_are_ignored() {
        let one = tiling(vec![(0, vec![0, 1], 1.0)]);
        let merged = merge_normals(2, &one, &[vec![1.0, 1.0]], &[vec![[f32::NAN; 3], [0.0, 1.0, 0.0]]]);
        assert_eq!(merged, vec![[0.0, 0.0, 1.0], [0.0, 1.0, 0.0]], "no finite vote: the fallback, not NaN");
        let two = tiling(vec![(0, vec![0, 1], 1.0), (1, vec![1, 0], 1.0)]);
        let w = vec![vec![1.0, 1.0], vec![1.0, 1.0]];
        let v = vec![vec![f32::NAN, 0.5], vec![0.25, f32::INFINITY]];
        assert_eq!(merge_scalar(2, &two, &w, &v), vec![0.0, 0.375]);
    }

    #[test]
    fn padding_is_not_counted() {
        let mut t = tiling(vec![(0, vec![0, 1, 0, 1], 1.0)]);
        t.patches[0].real_len = 2;
        let w = vec![vec![1.0, 1.0]];
        let v = vec![vec![0.2, 0.4, 9.0, 9.0]];
        let s = merge_scalar(2, &t, &w, &v);
        assert_eq!(s, vec![0.2, 0.4]);
    }
}
