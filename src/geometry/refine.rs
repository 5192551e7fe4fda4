//! Feature-preserving smoothing of a cloud's unoriented normals: a bilateral filter on their directions.
//!
//! Each pass replaces a point's normal n by the principal axis of Σ w_j m_j m_jᵀ over itself and its
//! [`NEIGHBOURS`] nearest points, w_j = exp(−(1 − (n·m_j)²) / [`SIN2_SCALE`]). A neighbour whose normal is
//! within a few degrees of n counts fully and one across a sharp edge (sin² of the dihedral ≫ 0.05) not at
//! all, so the noise each network answer carries on its own averages out over the point's face while the
//! faces meeting at an edge stay apart. The outer products make it blind to sign: the two sides of a thin plate
//! and normals not yet oriented agree. The constants were chosen on the validation parts' served normals
//! (models/training/refine_sweep.py, models/eval/refine_sweep.md).

use rayon::prelude::*;

use super::eigen::symmetric_eigen3;
use super::knn::NearestRows;
use super::{Point, dot};
use crate::cancel::{Cancel, Cancelled};

/// Neighbours a point's normal is averaged with, besides its own (the grid kNN's widest row).
pub const NEIGHBOURS: usize = 32;
/// The sin² of the angle between two normals at which a neighbour's weight falls to 1/e (about 13°).
pub const SIN2_SCALE: f32 = 0.05;
/// The most passes a configuration may ask for: each is one more sweep over the cloud.
pub const MAX_PASSES: usize = 8;

/// Points per parallel chunk, each chunk one look at the cancellation flag.
const CHUNK: usize = 1024;

/// `passes` rounds of the filter over `normals`, each point's neighbours the rows of `neighbours` (as
/// [`all_nearest`](super::knn::all_nearest) gives them). A normal keeps its sign (the result points to the
/// same side as the input); a zero normal (a point nobody answered) stays zero and counts for nothing.
pub fn refine_normals(
    normals: &mut [Point],
    neighbours: &NearestRows,
    passes: usize,
    stop: &Cancel,
) -> Result<(), Cancelled> {
    let k = neighbours.k;
    assert_eq!(neighbours.rows.len(), k * normals.len(), "one neighbour row per normal");
    let mut next = vec![[0.0f32; 3]; normals.len()];
    for _ in 0..passes {
        let current: &[Point] = normals;
        next.par_chunks_mut(CHUNK).enumerate().try_for_each(|(c, out)| {
            stop.check()?;
            for (j, refined) in out.iter_mut().enumerate() {
                let i = c * CHUNK + j;
                *refined = filtered(current, i, &neighbours.rows[i * k..(i + 1) * k]);
            }
            Ok(())
        })?;
        normals.copy_from_slice(&next);
    }
    Ok(())
}

/// Point `i`'s normal after one pass, from its own and its neighbours' `row`.
fn filtered(normals: &[Point], i: usize, row: &[u32]) -> Point {
    let n = normals[i];
    if dot(n, n) == 0.0 {
        return n;
    }
    let mut t = [[0.0f64; 3]; 3];
    for m in std::iter::once(n).chain(row.iter().map(|&j| normals[j as usize])) {
        let c = dot(n, m);
        let w = f64::from((-(1.0 - c * c).max(0.0) / SIN2_SCALE).exp());
        for (r, tr) in t.iter_mut().enumerate() {
            for (s, trs) in tr.iter_mut().enumerate() {
                *trs += w * f64::from(m[r]) * f64::from(m[s]);
            }
        }
    }
    let axis = symmetric_eigen3(t).vectors[2];
    let side = if axis[0] * f64::from(n[0]) + axis[1] * f64::from(n[1]) + axis[2] * f64::from(n[2]) < 0.0 {
        -1.0
    } else {
        1.0
    };
    let refined = axis.map(|a| (side * a) as f32);
    if refined.iter().all(|v| v.is_finite()) && dot(refined, refined) > 0.5 { refined } else { n }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::knn::{KnnIndex, all_nearest};
    use crate::geometry::normalize_or;

    fn rng(seed: u64) -> impl FnMut() -> f32 {
        let mut rng = crate::test_rng::Rng(seed);
        move || rng.next()
    }

    /// A dihedral of two unit squares meeting at x = 0 at a right angle (the floor z = 0 and the wall x = 0),
    /// on a jittered grid of spacing 1/40, with each point's exact normal.
    fn right_angle_edge() -> (Vec<Point>, Vec<Point>) {
        let mut r = rng(3);
        let (mut points, mut normals) = (Vec::new(), Vec::new());
        for a in 0..40 {
            for b in 0..40 {
                let (u, v) = ((a as f32 + 0.5 + 0.3 * (r() - 0.5)) / 40.0, (b as f32 + 0.5 + 0.3 * (r() - 0.5)) / 40.0);
                points.push([u, v, 0.0]);
                normals.push([0.0, 0.0, 1.0]);
                points.push([0.0, v, u]);
                normals.push([1.0, 0.0, 0.0]);
            }
        }
        (points, normals)
    }

    fn rows(points: &[Point]) -> NearestRows {
        all_nearest(points, &KnnIndex::new(points), NEIGHBOURS)
    }

    fn loss(normals: &[Point], truth: &[Point]) -> f32 {
        normals.iter().zip(truth).map(|(n, t)| 1.0 - dot(*n, *t).powi(2)).sum::<f32>() / normals.len() as f32
    }

    #[test]
    fn exact_normals_at_a_sharp_edge_stay_exact() {
        let (points, truth) = right_angle_edge();
        let mut normals = truth.clone();
        refine_normals(&mut normals, &rows(&points), 2, &Cancel::never()).unwrap();
        // The other face's normals weigh e^-20 each: nothing leaks across the edge.
        assert!(loss(&normals, &truth) < 1e-7, "loss {}", loss(&normals, &truth));
    }

    #[test]
    fn noise_on_the_faces_averages_out_and_the_edge_stays_sharp() {
        let (points, truth) = right_angle_edge();
        let mut r = rng(5);
        // Each normal tilted by about 5° at random, its sign at random (the filter is blind to sign).
        let noisy: Vec<Point> = truth
            .iter()
            .map(|t| {
                let tilted = normalize_or(std::array::from_fn(|k| t[k] + 0.09 * (2.0 * r() - 1.0)), *t);
                if r() < 0.5 { tilted.map(|v| -v) } else { tilted }
            })
            .collect();
        let mut normals = noisy.clone();
        refine_normals(&mut normals, &rows(&points), 2, &Cancel::never()).unwrap();
        let (before, after) = (loss(&noisy, &truth), loss(&normals, &truth));
        assert!(after < 0.1 * before, "loss {before} -> {after}");
        // Within two spacings of the edge too: the filter does not round it.
        let near: Vec<usize> = (0..points.len()).filter(|&i| points[i][0].min(points[i][2]) < 0.05).collect();
        let near_loss = |n: &[Point]| near.iter().map(|&i| 1.0 - dot(n[i], truth[i]).powi(2)).sum::<f32>();
        assert!(near_loss(&normals) < 0.2 * near_loss(&noisy), "{} -> {}", near_loss(&noisy), near_loss(&normals));
        // Each normal still points to the side it was given.
        assert!(normals.iter().zip(&noisy).all(|(a, b)| dot(*a, *b) > 0.0));
    }

    #[test]
    fn zero_normals_stay_zero_and_count_for_nothing() {
        let (points, truth) = right_angle_edge();
        let mut normals = truth.clone();
        for i in (0..normals.len()).step_by(3) {
            normals[i] = [0.0; 3];
        }
        refine_normals(&mut normals, &rows(&points), 1, &Cancel::never()).unwrap();
        for (i, (n, t)) in normals.iter().zip(&truth).enumerate() {
            if i % 3 == 0 {
                assert_eq!(*n, [0.0; 3]);
            } else {
                assert!(1.0 - dot(*n, *t).powi(2) < 1e-7, "point {i}: {n:?}");
            }
        }
    }

    #[test]
    fn a_cancelled_refinement_stops_and_says_so() {
        let (points, truth) = right_angle_edge();
        let stop = Cancel::new();
        stop.cancel();
        let mut normals = truth.clone();
        assert_eq!(refine_normals(&mut normals, &rows(&points), 2, &stop), Err(Cancelled));
        assert_eq!(refine_normals(&mut normals, &rows(&points), 0, &stop), Ok(()));
    }
}
