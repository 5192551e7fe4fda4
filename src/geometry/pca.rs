//! The classical model: normals from the covariance of each point's k nearest neighbours, and the
//! surface variation λ0 / (λ0 + λ1 + λ2) (Pauly et al.) as a sharp-feature score. Needs no network; it is
//! the fast option and the comparator in every benchmark.

use rayon::prelude::*;

use super::{
    Cancel, Cancelled, Point,
    eigen::symmetric_eigen3,
    knn::{KnnIndex, NearestRows, all_nearest_cancellable},
};

#[derive(Debug, Clone, Copy)]
pub struct PcaParams {
    /// Neighbourhood size, the query point included.
    pub k: usize,
    /// Surface variation at which a point of a clean cloud is called sharp (probability 0.5).
    pub sharp_threshold: f32,
    /// Multiple of the cloud's noise floor added to the threshold (0: a fixed threshold); see
    /// [`noise_aware_threshold`].
    pub noise_factor: f32,
}

impl Default for PcaParams {
    fn default() -> Self {
        // The clean threshold and the noise factor are chosen on the 12 training ABC models, clean and noisy
        // (models/experiments/pca_threshold.py, models/eval/pca_threshold.md): they maximise balanced accuracy there.
        Self { k: 16, sharp_threshold: 0.0062, noise_factor: 2.0 }
    }
}

/// Share of a cloud's points taken to lie on smooth faces: the surface variation at this quantile is its noise floor.
pub const NOISE_FLOOR_QUANTILE: f64 = 0.25;

/// The sharp threshold for one cloud: `sharp_threshold + noise_factor × q`, `q` the cloud's
/// [`NOISE_FLOOR_QUANTILE`] of surface variation. Noise adds about the same amount to every point's variation
/// (σ = 0.5 × spacing puts a flat face near 0.05, eight times the clean threshold), and on a CAD part at least
/// a quarter of the points lie on flat or gently curved faces, whose variation is that floor; on a clean cloud
/// the floor is near zero and the threshold is the clean one.
pub fn noise_aware_threshold(variations: &[f32], params: &PcaParams) -> f32 {
    if variations.is_empty() || params.noise_factor <= 0.0 {
        return params.sharp_threshold;
    }
    let mut v = variations.to_vec();
    let at = ((v.len() - 1) as f64 * NOISE_FLOOR_QUANTILE).round() as usize;
    let (_, floor, _) = v.select_nth_unstable_by(at, f32::total_cmp);
    params.sharp_threshold + params.noise_factor * floor.max(0.0)
}

#[derive(Debug, Clone, Default)]
pub struct PcaOutput {
    /// Unit normals, unoriented.
    pub normals: Vec<Point>,
    /// λ0 / (λ0 + λ1 + λ2) in [0, 1/3].
    pub surface_variation: Vec<f32>,
    /// The k − 1 nearest other points of every point (see [`all_nearest`]): orientation reuses them instead
    /// of searching again.
    pub neighbours: NearestRows,
}

pub fn pca(points: &[Point], index: &KnnIndex, k: usize) -> PcaOutput {
    pca_cancellable(points, index, k, &Cancel::never()).expect("never cancelled")
}

/// [`pca`], stopping with [`Cancelled`] once `stop` is set: the neighbour search looks at it on every row
/// ([`all_nearest_cancellable`]), the covariances once per chunk.
pub fn pca_cancellable(points: &[Point], index: &KnnIndex, k: usize, stop: &Cancel) -> Result<PcaOutput, Cancelled> {
    // Small enough that a cloud of a few thousand points still spreads over the threads.
    const CHUNK: usize = 1024;
    // Each neighbourhood is the point itself and its k − 1 nearest others.
    let others = k.max(3).min(points.len()).saturating_sub(1);
    let neighbours = all_nearest_cancellable(points, index, others, stop)?;
    let rows = &neighbours.rows;
    let mut normals = vec![[0.0f32; 3]; points.len()];
    let mut surface_variation = vec![0.0f32; points.len()];
    normals.par_chunks_mut(CHUNK).zip(surface_variation.par_chunks_mut(CHUNK)).enumerate().try_for_each(
        |(c, (normals, variations))| {
            stop.check()?;
            for (j, (normal, variation)) in normals.iter_mut().zip(variations).enumerate() {
                let i = c * CHUNK + j;
                let row = &rows[i * others..(i + 1) * others];
                (*normal, *variation) = local_frame(points, std::iter::once(i as u32).chain(row.iter().copied()));
            }
            Ok(())
        },
    )?;
    Ok(PcaOutput { normals, surface_variation, neighbours })
}

/// Smallest-eigenvalue eigenvector and surface variation of the neighbourhood `indices`.
fn local_frame(points: &[Point], indices: impl Iterator<Item = u32> + Clone) -> (Point, f32) {
    let mut n = 0.0f64;
    let mut mean = [0.0f64; 3];
    for i in indices.clone() {
        let p = points[i as usize];
        n += 1.0;
        for k in 0..3 {
            mean[k] += p[k] as f64;
        }
    }
    if n < 3.0 {
        return ([0.0, 0.0, 1.0], 0.0);
    }
    mean = mean.map(|x| x / n);
    let mut c = [[0.0f64; 3]; 3];
    for i in indices {
        let p = points[i as usize];
        let d = [p[0] as f64 - mean[0], p[1] as f64 - mean[1], p[2] as f64 - mean[2]];
        for r in 0..3 {
            for s in r..3 {
                c[r][s] += d[r] * d[s];
            }
        }
    }
    c[1][0] = c[0][1];
    c[2][0] = c[0][2];
    c[2][1] = c[1][2];
    let e = symmetric_eigen3(c);
    let trace: f64 = e.values.iter().map(|v| v.max(0.0)).sum();
    let variation = if trace > 0.0 { (e.values[0].max(0.0) / trace) as f32 } else { 0.0 };
    let v = e.vectors[0];
    (super::normalize_or([v[0] as f32, v[1] as f32, v[2] as f32], [0.0, 0.0, 1.0]), variation)
}

/// Map a surface variation to a probability that is 0.5 exactly at `threshold` (a logistic whose width is a
/// fifth of the threshold), so `probability >= 0.5` is the thresholded classifier.
pub fn sharp_probability(variation: f32, threshold: f32) -> f32 {
    let threshold = threshold.max(1e-6);
    let z = (variation - threshold) / (0.2 * threshold);
    1.0 / (1.0 + (-z).exp())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::dot;

    struct Lcg(u64);
    impl Lcg {
        fn next(&mut self) -> f32 {
            self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (self.0 >> 40) as f32 / (1u64 << 24) as f32
        }
    }

    #[test]
    fn noisy_plane_normal_within_two_degrees() {
        let mut r = Lcg(1);
        // Plane through the origin with normal (1, 2, 2)/3, sampled on a jittered grid (spacing 0.02) with
        // normal noise of ±0.001 (5% of the spacing).
        let n = [1.0f32 / 3.0, 2.0 / 3.0, 2.0 / 3.0];
        let u = [2.0f32 / 3.0, 1.0 / 3.0, -2.0 / 3.0];
        let v = [2.0f32 / 3.0, -2.0 / 3.0, 1.0 / 3.0];
        let mut pts = Vec::new();
        for i in 0..50 {
            for j in 0..50 {
                let (a, b) = ((i as f32 + r.next()) / 50.0, (j as f32 + r.next()) / 50.0);
                let h = (r.next() - 0.5) * 0.002;
                pts.push([0, 1, 2].map(|k| a * u[k] + b * v[k] + h * n[k]));
            }
        }
        let index = KnnIndex::new(&pts);
        let out = pca(&pts, &index, 16);
        let worst = out.normals.iter().map(|m| dot(*m, n).abs().min(1.0).acos().to_degrees()).fold(0.0, f32::max);
        assert!(worst < 2.0, "worst angle {worst}°");
        assert!(out.surface_variation.iter().all(|&s| s < 0.01));
    }

    #[test]
    fn cube_edges_score_higher_than_faces() {
        let pts = crate::geometry::pca::tests::cube_surface(24);
        let index = KnnIndex::new(&pts);
        let out = pca(&pts, &index, 16);
        let params = PcaParams::default();
        let step = 1.0 / 24.0;
        let (mut edge, mut face) = (Vec::new(), Vec::new());
        for (p, &sv) in pts.iter().zip(&out.surface_variation) {
            let near = p.iter().filter(|&&c| c < 0.5 * step || c > 1.0 - 0.5 * step).count();
            let prob = sharp_probability(sv, params.sharp_threshold);
            let interior = p.iter().all(|&c| c > 3.0 * step && c < 1.0 - 3.0 * step)
                || p.iter().filter(|&&c| c > 3.0 * step && c < 1.0 - 3.0 * step).count() == 2;
            if near >= 2 {
                edge.push(prob);
            } else if interior {
                face.push(prob);
            }
        }
        assert!(!edge.is_empty() && !face.is_empty());
        let edge_sharp = edge.iter().filter(|&&p| p >= 0.5).count() as f32 / edge.len() as f32;
        let face_sharp = face.iter().filter(|&&p| p >= 0.5).count() as f32 / face.len() as f32;
        assert!(edge_sharp > 0.9, "edges called sharp: {edge_sharp}");
        assert!(face_sharp < 0.01, "face centres called sharp: {face_sharp}");
    }

    #[test]
    fn noise_raises_the_threshold_and_a_clean_cloud_keeps_the_fixed_one() {
        let params = PcaParams::default();
        let clean = cube_surface(60);
        let index = KnnIndex::new(&clean);
        let out = pca(&clean, &index, params.k);
        let t_clean = noise_aware_threshold(&out.surface_variation, &params);
        assert!((t_clean - params.sharp_threshold).abs() < 1e-3 * params.sharp_threshold, "{t_clean}");

        // The same cube with Gaussian-like noise of half the spacing: the fixed threshold calls nearly every point
        // sharp, the noise-aware one keeps the faces' centres smooth and the edges sharp.
        let spacing = 1.0 / 60.0;
        let mut rng = Lcg(3);
        let noisy: Vec<Point> = clean
            .iter()
            .map(|p| p.map(|x| x + 0.5 * spacing * (rng.next() + rng.next() + rng.next() - 1.5) * 2.0))
            .collect();
        let index = KnnIndex::new(&noisy);
        let out = pca(&noisy, &index, params.k);
        let t = noise_aware_threshold(&out.surface_variation, &params);
        assert!(t > 3.0 * params.sharp_threshold, "{t}");
        let near_edge = |p: &Point| p.iter().filter(|&&x| !(0.03..=0.97).contains(&x)).count() >= 2;
        let far_from_edges = |p: &Point| p.iter().all(|&x| x > 0.15 && x < 0.85 || !(0.01..=0.99).contains(&x));
        let share = |pick: &dyn Fn(&Point) -> bool, threshold: f32| {
            let chosen: Vec<f32> =
                clean.iter().zip(&out.surface_variation).filter(|(p, _)| pick(p)).map(|(_, &s)| s).collect();
            chosen.iter().filter(|&&s| s > threshold).count() as f32 / chosen.len() as f32
        };
        assert!(share(&far_from_edges, params.sharp_threshold) > 0.9, "the fixed threshold calls noise sharp");
        assert!(share(&far_from_edges, t) < 0.2, "faces called sharp: {}", share(&far_from_edges, t));
        assert!(share(&near_edge, t) > 0.5, "edges called smooth: {}", share(&near_edge, t));
    }

    #[test]
    fn probability_is_half_at_threshold_and_monotone() {
        assert!((sharp_probability(0.05, 0.05) - 0.5).abs() < 1e-6);
        assert!(sharp_probability(0.1, 0.05) > 0.99);
        assert!(sharp_probability(0.0, 0.05) < 0.01);
    }

    #[test]
    fn degenerate_neighbourhoods_do_not_panic() {
        let pts = vec![[1.0f32, 1.0, 1.0]; 40];
        let index = KnnIndex::new(&pts);
        let out = pca(&pts, &index, 16);
        assert!(out.normals.iter().all(|n| (dot(*n, *n) - 1.0).abs() < 1e-5));
        let line: Vec<Point> = (0..40).map(|i| [i as f32, 0.0, 0.0]).collect();
        let out = pca(&line, &KnnIndex::new(&line), 16);
        assert!(out.normals.iter().all(|n| n[0].abs() < 1e-5));
    }

    /// Points on the surface of the unit cube, a regular grid of `n` x `n` per face.
    pub(crate) fn cube_surface(n: usize) -> Vec<Point> {
        let mut pts = Vec::new();
        for face in 0..6 {
            let (axis, side) = (face / 2, (face % 2) as f32);
            for i in 0..=n {
                for j in 0..=n {
                    let (a, b) = (i as f32 / n as f32, j as f32 / n as f32);
                    let mut p = [0.0; 3];
                    p[axis] = side;
                    p[(axis + 1) % 3] = a;
                    p[(axis + 2) % 3] = b;
                    pts.push(p);
                }
            }
        }
        pts.sort_by(|a, b| a.partial_cmp(b).unwrap());
        pts.dedup();
        pts
    }
}
