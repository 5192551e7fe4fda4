//! Feature-preserving smoothing of a cloud's unoriented normals: a bilateral filter on their directions, first order.
//!
//! Each pass fits the normals of a point and its [`NEIGHBOURS`] nearest points as a linear function of position in the
//! point's tangent plane, m(u, v) ≈ a + b u + c v, by least squares with weights w_j = exp(−(1 − (n·m_j)²) /
//! [`SIN2_SCALE`]), n the point's normal, and takes the fit's value at the point, a, as its new normal. A neighbour
//! whose normal is within a few degrees of n counts fully and one across a sharp edge (sin² of the dihedral ≫ 0.05)
//! not at all, so the noise each network answer carries on its own averages out over the point's face while the faces
//! meeting at an edge stay apart. The linear terms carry the turn of the normal across a curved face: a plain weighted
//! mean (the fit's constant alone) is pulled towards the neighbours that already agree with n, which on a fillet or a
//! small cylinder a few spacings across flattens the face into facets, and towards the inside of a scan's border. Each
//! neighbour's normal is first turned to n's side, so the two sides of a thin plate and normals not yet oriented agree.
//! The constants were chosen on the validation parts' served normals (models/experiments/refine_sweep.py,
//! models/eval/refine_sweep.md).

use rayon::prelude::*;

use super::knn::NearestRows;
use super::{Point, cross, dist2, dot, normalize_or};
use crate::cancel::{Cancel, Cancelled};

/// Neighbours a point's normal is fitted with, besides its own (the grid kNN's widest row).
pub const NEIGHBOURS: usize = 32;
/// The sin² of the angle between two normals at which a neighbour's weight falls to 1/e (about 13°).
pub const SIN2_SCALE: f32 = 0.05;
/// The most passes a configuration may ask for: each is one more sweep over the cloud.
pub const MAX_PASSES: usize = 8;
/// Added to the fit's normal matrix (whose entries are sums of weights up to 1 and of offsets scaled to the
/// neighbourhood's radius): keeps the system solvable when the neighbours lie on a line or all coincide.
const RIDGE: f64 = 1e-3;

/// Points per parallel chunk, each chunk one look at the cancellation flag.
const CHUNK: usize = 1024;

/// `passes` rounds of the filter over the `normals` of `points`, each point's neighbours the rows of `neighbours`
/// (as [`all_nearest`](super::knn::all_nearest) gives them, nearest first). A normal keeps its sign (the result
/// points to the same side as the input); a zero normal (a point nobody answered) stays zero and counts for nothing.
pub fn refine_normals(
    points: &[Point],
    normals: &mut [Point],
    neighbours: &NearestRows,
    passes: usize,
    stop: &Cancel,
) -> Result<(), Cancelled> {
    let k = neighbours.k;
    assert_eq!(points.len(), normals.len(), "one normal per point");
    assert_eq!(neighbours.rows.len(), k * normals.len(), "one neighbour row per normal");
    let mut next = vec![[0.0f32; 3]; normals.len()];
    for _ in 0..passes {
        let current: &[Point] = normals;
        next.par_chunks_mut(CHUNK).enumerate().try_for_each(|(c, out)| {
            stop.check()?;
            for (j, refined) in out.iter_mut().enumerate() {
                let i = c * CHUNK + j;
                *refined = fitted(points, current, i, &neighbours.rows[i * k..(i + 1) * k]);
            }
            Ok(())
        })?;
        normals.copy_from_slice(&next);
    }
    Ok(())
}

/// Point `i`'s normal after one pass, from its own and its neighbours' `row` (nearest first).
fn fitted(points: &[Point], normals: &[Point], i: usize, row: &[u32]) -> Point {
    let (n, p) = (normals[i], points[i]);
    if dot(n, n) == 0.0 {
        return n;
    }
    // Offsets in the tangent plane, in units of the neighbourhood's radius (its farthest point's distance).
    let (t1, t2) = tangent_basis(n);
    let radius = row.last().map_or(0.0, |&j| dist2(points[j as usize], p).sqrt());
    let inverse = if radius > 0.0 && radius.is_finite() { 1.0 / radius } else { 0.0 };
    // Normal equations of the weighted fit: gram = Σ w x xᵀ, moments = Σ w x mᵀ, x = (1, u, v).
    let mut gram = [[0.0f64; 3]; 3];
    let mut moments = [[0.0f64; 3]; 3];
    for j in std::iter::once(i).chain(row.iter().map(|&j| j as usize)) {
        let m = normals[j];
        let c = dot(n, m);
        let w = f64::from((-(1.0 - c * c).max(0.0) / SIN2_SCALE).exp());
        let side = if c < 0.0 { -1.0 } else { 1.0 };
        let d = std::array::from_fn::<f32, 3, _>(|k| points[j][k] - p[k]);
        let x = [1.0, f64::from(dot(d, t1) * inverse), f64::from(dot(d, t2) * inverse)];
        for r in 0..3 {
            for s in 0..3 {
                gram[r][s] += w * x[r] * x[s];
                moments[r][s] += w * x[r] * side * f64::from(m[s]);
            }
        }
    }
    (0..3).for_each(|r| gram[r][r] += RIDGE);
    // The fit's value at the point is the first row of gram⁻¹ times the moments.
    let first = first_row_of_inverse(&gram);
    let a: Point = std::array::from_fn(|s| (0..3).map(|r| first[r] * moments[r][s]).sum::<f64>() as f32);
    let refined = normalize_or(a, [0.0; 3]);
    match dot(refined, n) {
        d if d > 0.0 => refined,
        d if d < 0.0 => refined.map(|v| -v),
        _ => n,
    }
}

/// The first row of the inverse of a symmetric positive-definite 3 × 3 matrix (its cofactors over the determinant).
fn first_row_of_inverse(m: &[[f64; 3]; 3]) -> [f64; 3] {
    let c = [
        m[1][1] * m[2][2] - m[1][2] * m[2][1],
        m[0][2] * m[2][1] - m[0][1] * m[2][2],
        m[0][1] * m[1][2] - m[0][2] * m[1][1],
    ];
    let det = m[0][0] * c[0] + m[1][0] * c[1] + m[2][0] * c[2];
    c.map(|v| v / det)
}

/// Two unit vectors that complete the unit `n` to an orthonormal basis.
fn tangent_basis(n: Point) -> (Point, Point) {
    let helper = if n[0].abs() < 0.9 { [1.0, 0.0, 0.0] } else { [0.0, 1.0, 0.0] };
    let t1 = normalize_or(cross(n, helper), [0.0; 3]);
    (t1, cross(n, t1))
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
        refine_normals(&points, &mut normals, &rows(&points), 2, &Cancel::never()).unwrap();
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
        refine_normals(&points, &mut normals, &rows(&points), 2, &Cancel::never()).unwrap();
        let (before, after) = (loss(&noisy, &truth), loss(&normals, &truth));
        assert!(after < 0.1 * before, "loss {before} -> {after}");
        // Within two spacings of the edge too: the filter does not round it.
        let near: Vec<usize> = (0..points.len()).filter(|&i| points[i][0].min(points[i][2]) < 0.05).collect();
        let near_loss = |n: &[Point]| near.iter().map(|&i| 1.0 - dot(n[i], truth[i]).powi(2)).sum::<f32>();
        assert!(near_loss(&normals) < 0.2 * near_loss(&noisy), "{} -> {}", near_loss(&noisy), near_loss(&normals));
        // Each normal still points to the side it was given.
        assert!(normals.iter().zip(&noisy).all(|(a, b)| dot(*a, *b) > 0.0));
    }

    /// A cylinder of radius 2.5 spacings, 8 spacings long, its ends open, on a jittered grid, with its exact normals.
    fn thin_cylinder() -> (Vec<Point>, Vec<Point>) {
        let mut r = rng(9);
        let (radius, h) = (1.0f32, 0.4f32);
        let around = (std::f32::consts::TAU * radius / h) as usize;
        let (mut points, mut normals) = (Vec::new(), Vec::new());
        for a in 0..around {
            for b in 0..20 {
                let t = (a as f32 + 0.3 * (r() - 0.5)) / around as f32 * std::f32::consts::TAU;
                let z = (b as f32 + 0.3 * (r() - 0.5)) * h;
                points.push([radius * t.cos(), radius * t.sin(), z]);
                normals.push([t.cos(), t.sin(), 0.0]);
            }
        }
        (points, normals)
    }

    #[test]
    fn a_face_curved_within_the_neighbourhood_keeps_its_normals() {
        // 32 neighbours span about 60° of this cylinder: the fit's linear terms follow the turn, at its open ends too.
        let (points, truth) = thin_cylinder();
        let mut normals = truth.clone();
        refine_normals(&points, &mut normals, &rows(&points), 2, &Cancel::never()).unwrap();
        let worst = normals.iter().zip(&truth).map(|(n, t)| dot(*n, *t)).fold(1.0f32, f32::min);
        assert!(worst > 2f32.to_radians().cos(), "the worst normal turned by {:.1}°", worst.acos().to_degrees());
        // And noise on it averages out.
        let mut r = rng(13);
        let noisy: Vec<Point> =
            truth.iter().map(|t| normalize_or(std::array::from_fn(|k| t[k] + 0.09 * (2.0 * r() - 1.0)), *t)).collect();
        let mut normals = noisy.clone();
        refine_normals(&points, &mut normals, &rows(&points), 2, &Cancel::never()).unwrap();
        let (before, after) = (loss(&noisy, &truth), loss(&normals, &truth));
        assert!(after < 0.3 * before, "loss {before} -> {after}");
    }

    #[test]
    fn zero_normals_stay_zero_and_count_for_nothing() {
        let (points, truth) = right_angle_edge();
        let mut normals = truth.clone();
        for i in (0..normals.len()).step_by(3) {
            normals[i] = [0.0; 3];
        }
        refine_normals(&points, &mut normals, &rows(&points), 1, &Cancel::never()).unwrap();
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
        assert_eq!(refine_normals(&points, &mut normals, &rows(&points), 2, &stop), Err(Cancelled));
        assert_eq!(refine_normals(&points, &mut normals, &rows(&points), 0, &stop), Ok(()));
    }
}
