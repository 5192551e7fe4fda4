//! Merging per-patch predictions into one answer per point.
//!
//! A point in several patches gets several votes. Each vote is weighted by a Gaussian of the point's
//! distance to its patch centre, normalised by the patch radius, so predictions made deep inside a patch
//! (where the network saw the whole neighbourhood) dominate those made at its border. Normals are
//! unoriented, so each vote is first flipped to agree with the point's highest-weight vote. Non-finite votes
//! (a network fed a degenerate patch, e.g. one point repeated) are ignored.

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
        .iter()
        .map(|patch| {
            let c = points[patch.centre as usize];
            patch.indices[..patch.real_len]
                .iter()
                .map(|&i| vote_weight(dist2(points[i as usize], c).sqrt(), patch.radius))
                .collect()
        })
        .collect()
}

/// Merge per-patch normals (`normals[p][j]` for entry `j` of patch `p`) into `m` unit normals.
/// Points that got no vote (cannot happen with a complete tiling) get `[0, 0, 1]`.
pub fn merge_normals(m: usize, tiling: &Tiling, weights: &[Vec<f32>], normals: &[Vec<Point>]) -> Vec<Point> {
    // Pass 1: each point's highest-weight vote is its sign reference.
    let mut best_w = vec![-1.0f32; m];
    let mut reference = vec![[0.0f32; 3]; m];
    for (p, patch) in tiling.patches.iter().enumerate() {
        for j in 0..patch.real_len {
            let i = patch.indices[j] as usize;
            if weights[p][j] > best_w[i] && normals[p][j].iter().all(|c| c.is_finite()) {
                best_w[i] = weights[p][j];
                reference[i] = normals[p][j];
            }
        }
    }
    // Pass 2: weighted sum of sign-aligned votes.
    let mut acc = vec![[0.0f32; 3]; m];
    for (p, patch) in tiling.patches.iter().enumerate() {
        for j in 0..patch.real_len {
            let i = patch.indices[j] as usize;
            let n = normals[p][j];
            if !n.iter().all(|c| c.is_finite()) {
                continue;
            }
            let w = if dot(n, reference[i]) < 0.0 { -weights[p][j] } else { weights[p][j] };
            for k in 0..3 {
                acc[i][k] += w * n[k];
            }
        }
    }
    acc.into_iter().zip(reference).map(|(a, r)| normalize_or(a, normalize_or(r, [0.0, 0.0, 1.0]))).collect()
}

/// Weighted mean of per-patch scalars (e.g. sharp probabilities). Points without votes get 0.
pub fn merge_scalar(m: usize, tiling: &Tiling, weights: &[Vec<f32>], values: &[Vec<f32>]) -> Vec<f32> {
    let mut sum = vec![0.0f64; m];
    let mut wsum = vec![0.0f64; m];
    for (p, patch) in tiling.patches.iter().enumerate() {
        for j in 0..patch.real_len {
            let i = patch.indices[j] as usize;
            if !values[p][j].is_finite() {
                continue;
            }
            sum[i] += (weights[p][j] * values[p][j]) as f64;
            wsum[i] += weights[p][j] as f64;
        }
    }
    sum.into_iter().zip(wsum).map(|(s, w)| if w > 0.0 { (s / w) as f32 } else { 0.0 }).collect()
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
