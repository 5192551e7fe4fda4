//! What the orientation reads of a noisy cloud: each point moved onto its own sheet's local plane, and the offset
//! along the normals that noise alone explains.
//!
//! The edge test and the view from outside read positions along the normals: two neighbours offset along their
//! (parallel) normals lie on two sheets, a walk along the normal leaves its own sheet within a cell or two. On a
//! noisy scan every neighbour is offset along the normal by the noise (σ = 0.5 spacing puts it at about half the
//! offset between neighbours), so every edge reads as two sheets and the reflection test's sign becomes a coin
//! toss, and the sheets are thicker than the walks. Both are read here instead from:
//!
//! - the noise level, measured: the median over the cloud of each point's lower quartile of |n·(p_j − p_i)| over
//!   its neighbours (on a clean surface the few hundredths of a spacing that curvature and the normals' error
//!   give; on a plate thinner than the sampling, the near side's offsets, not the plate's thickness);
//! - each point moved along its normal onto the mean of its neighbours that lie within the noise band of its tangent
//!   plane (3 standard deviations of the offset): a neighbour on the other side of a thin wall, or across an edge,
//!   is outside the band and pulls nothing, so the two sides of a wall stay apart;
//! - the tolerance: the noise band measured again on the moved points, within which an offset along the normals is
//!   noise, not a second sheet.
//!
//! A cloud is read as it is — the points unmoved, no tolerance — where the band is under [`CLEAN_BAND`] sampling
//! distances (a clean surface: curvature and the normals' error), or where moving the points does not thin it
//! (structure, not noise: a plate thinner than the sampling, both of whose sides a neighbourhood holds).

use rayon::prelude::*;

use super::{Vec3, dot, exterior};

/// Standard deviations of the along-normal offset of two noisy points (√2 σ) that the noise band spans.
const BAND_SIGMAS: f32 = 3.0;
/// Points whose neighbourhoods are sampled for the noise level.
const SAMPLE: usize = 8192;
/// The noise band, in sampling distances, below which a cloud is read as it is. A clean surface's band is its
/// curvature and its normals' error (up to about 0.6 sampling distances where PCA or a network mixes the two sides
/// of a plate thinner than the sampling); noise of σ = 0.25 sampling distances gives about 1.06, σ = 0.5 about 2.1.
/// Under σ ≈ 0.35 the edge test still reads the two sides of plates a sampling distance thick, which moving the
/// points within the band would merge (bench/results/orient_noisy.md).
const CLEAN_BAND: f32 = 1.5;
/// Noise is what moving each point onto its neighbours' plane takes off: the band of the moved points is at most
/// this share of the band before (a third to a half of it on noisy clouds).
const NOISE_TAKEN_OFF: f32 = 0.7;

/// The points the orientation reads, and the offset along the normals within which two neighbours are one sheet.
pub(super) struct Denoised {
    pub(super) points: Vec<Vec3>,
    /// Offsets along the normals up to this (a distance) are noise.
    pub(super) tolerance: f32,
    /// The noise band of the cloud as it came (the offset of two points of one sheet stays within it).
    pub(super) band: f32,
}

/// `points` (with their unit or zero `normals` and `k` neighbours each in `knn`) moved onto their local planes, or
/// handed back as they are where the cloud reads as clean.
pub(super) fn denoise(points: Vec<Vec3>, normals: &[Vec3], knn: &[u32], k: usize) -> Denoised {
    let band = noise_band(&points, normals, knn, k);
    let as_is = |points| Denoised { points, tolerance: 0.0, band };
    if !sampling_distance(&points, knn, k).is_some_and(|spacing| band > CLEAN_BAND * spacing) {
        return as_is(points);
    }
    let moved: Vec<Vec3> = (0..points.len())
        .into_par_iter()
        .map(|i| {
            let (p, n) = (points[i], normals[i]);
            // The point itself is one of the sheet's samples, at offset 0.
            let (mut sum, mut count) = (0.0f32, 1.0f32);
            for &j in &knn[i * k..(i + 1) * k] {
                let t = offset(p, n, points[j as usize]);
                if t.abs() <= band {
                    sum += t;
                    count += 1.0;
                }
            }
            let t = sum / count;
            [p[0] + t * n[0], p[1] + t * n[1], p[2] + t * n[2]]
        })
        .collect();
    let tolerance = noise_band(&moved, normals, knn, k);
    if !(tolerance < NOISE_TAKEN_OFF * band) {
        // Moving the points did not thin their sheets: what read as noise is structure (the two sides of a plate
        // thinner than the sampling, whose normals mix both), which the tests must see as it is.
        return as_is(points);
    }
    Denoised { points: moved, tolerance, band }
}

/// The cloud's sampling distance ([`exterior::sampling_distance`]) from the distance of a sample of its points to
/// their k-th nearest (the last of each `knn` row).
fn sampling_distance(points: &[Vec3], knn: &[u32], k: usize) -> Option<f32> {
    if k == 0 {
        return None;
    }
    let stride = points.len().div_ceil(SAMPLE).max(1);
    let reach: Vec<f32> = (0..points.len())
        .step_by(stride)
        .map(|i| {
            let q = points[knn[i * k + k - 1] as usize];
            let d = [q[0] - points[i][0], q[1] - points[i][1], q[2] - points[i][2]];
            dot(d, d).sqrt()
        })
        .collect();
    exterior::sampling_distance(&reach, k)
}

#[inline]
fn offset(p: Vec3, n: Vec3, q: Vec3) -> f32 {
    dot(n, [q[0] - p[0], q[1] - p[1], q[2] - p[2]])
}

/// Three standard deviations of the along-normal offset between two points of one sheet, from the median over a
/// sample of the points of each one's lower quartile of |n·(p_j − p_i)| over its neighbours: for Gaussian noise σ
/// per coordinate the offsets are N(0, 2σ²), whose absolute values' lower quartile is 0.3186 √2 σ. The lower
/// quartile, not the median, because on a plate thinner than the sampling up to half of a point's neighbours lie
/// on the other side, at the plate's thickness: what the quartile reads is still the point's own side.
fn noise_band(points: &[Vec3], normals: &[Vec3], knn: &[u32], k: usize) -> f32 {
    const LOWER_QUARTILE_ABS_NORMAL: f32 = 0.3186;
    if k == 0 || points.is_empty() {
        return 0.0;
    }
    let stride = points.len().div_ceil(SAMPLE).max(1);
    let mut quartiles: Vec<f32> = (0..points.len())
        .into_par_iter()
        .step_by(stride)
        .filter(|&i| dot(normals[i], normals[i]) > 0.0)
        .map(|i| {
            let mut t: Vec<f32> = knn[i * k..(i + 1) * k]
                .iter()
                .map(|&j| offset(points[i], normals[i], points[j as usize]).abs())
                .collect();
            let q = t.len() / 4;
            *t.select_nth_unstable_by(q, f32::total_cmp).1
        })
        .filter(|m| m.is_finite())
        .collect();
    if quartiles.is_empty() {
        return 0.0;
    }
    let mid = quartiles.len() / 2;
    let median = *quartiles.select_nth_unstable_by(mid, f32::total_cmp).1;
    BAND_SIGMAS * median / LOWER_QUARTILE_ABS_NORMAL
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::knn::{KnnIndex, all_nearest};

    /// A square of `side` × `side` points one apart in the plane z = 0, each lifted by `noise(i)` along z.
    fn plane(side: usize, noise: impl Fn(usize) -> f32) -> Vec<Vec3> {
        (0..side * side).map(|i| [(i % side) as f32, (i / side) as f32, noise(i)]).collect()
    }

    /// A fixed pseudo-random Gaussian (Box–Muller over splitmix64 of `i`).
    fn gaussian(i: usize) -> f32 {
        let u = |s: u64| {
            let mut z = s.wrapping_add(0x9E37_79B9_7F4A_7C15);
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64 + 0.5 / (1u64 << 53) as f64
        };
        let (a, b) = (u(2 * i as u64 + 1), u(2 * i as u64 + 2));
        ((-2.0 * a.ln()).sqrt() * (std::f64::consts::TAU * b).cos()) as f32
    }

    fn denoised(points: &[Vec3]) -> Denoised {
        let k = 10;
        let knn = all_nearest(points, &KnnIndex::new(points), k).rows;
        denoise(points.to_vec(), &vec![[0.0, 0.0, 1.0]; points.len()], &knn, k)
    }

    #[test]
    fn the_noise_is_measured_and_taken_off_and_a_clean_plane_stays_put() {
        let sigma = 0.5;
        let noisy = plane(60, |i| sigma * gaussian(i));
        let d = denoised(&noisy);
        // Two noisy points' offset has σ√2; three of those.
        let expected = 3.0 * sigma * std::f32::consts::SQRT_2;
        assert!((d.band / expected - 1.0).abs() < 0.15, "band {} against {expected}", d.band);
        let spread = |p: &[Vec3]| (p.iter().map(|q| q[2] * q[2]).sum::<f32>() / p.len() as f32).sqrt();
        assert!(spread(&d.points) < 0.45 * spread(&noisy), "{} from {}", spread(&d.points), spread(&noisy));
        assert!(d.tolerance < 0.5 * d.band);

        let clean = plane(30, |_| 0.0);
        let d = denoised(&clean);
        assert_eq!((d.band, d.tolerance), (0.0, 0.0));
        assert_eq!(d.points, clean);
        // Noise well under the sampling distance is read as clean: nothing moves.
        let faint = plane(60, |i| 0.05 * gaussian(i));
        let d = denoised(&faint);
        assert!(d.band > 0.0 && d.tolerance == 0.0 && d.points == faint);
    }

    #[test]
    fn the_two_sides_of_a_wall_do_not_pull_each_other() {
        // Two noisy sheets 3 sampling distances apart (a thin wall seen from both sides), beyond the noise band.
        let (sigma, gap) = (0.5, 3.0);
        let mut wall = plane(40, |i| sigma * gaussian(i));
        wall.extend(plane(40, |i| gap + sigma * gaussian(i + 10_000)));
        let d = denoised(&wall);
        let (low, high) = d.points.split_at(1600);
        let mean = |p: &[Vec3]| p.iter().map(|q| q[2]).sum::<f32>() / p.len() as f32;
        assert!(d.band < gap && d.tolerance > 0.0, "band {} tolerance {}", d.band, d.tolerance);
        assert!(mean(low).abs() < 0.1 && (mean(high) - gap).abs() < 0.1, "{} {}", mean(low), mean(high));
    }
}
