//! Pure geometry: kNN index, tiling into fixed-size patches, merging per-patch votes, orientation and the
//! classical PCA model. No I/O here.

pub mod eigen;
pub mod knn;
pub mod merge;
pub mod orient;
pub mod patch_features;
pub mod pca;
pub mod refine;
pub mod rotation;
pub mod tiling;

use rayon::prelude::*;

pub(crate) use crate::cancel::{Cancel, Cancelled};

/// A point or a vector in 3D.
pub type Point = [f32; 3];

#[inline]
pub(crate) fn dot(a: Point, b: Point) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

#[inline]
pub(crate) fn cross(a: Point, b: Point) -> Point {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

#[inline]
pub(crate) fn dist2(a: Point, b: Point) -> f32 {
    let d = [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
    dot(d, d)
}

/// Unit vector in the direction of `v`, or `fallback` when `v` is (near) zero.
#[inline]
pub(crate) fn normalize_or(v: Point, fallback: Point) -> Point {
    let n = dot(v, v).sqrt();
    if n > 1e-12 && n.is_finite() { [v[0] / n, v[1] / n, v[2] / n] } else { fallback }
}

/// Lower and upper corners of the axis-aligned bounding box (infinite, inverted, for no points).
pub(crate) fn bounding_box(points: &[Point]) -> (Point, Point) {
    let (mut lo, mut hi) = ([f32::INFINITY; 3], [f32::NEG_INFINITY; 3]);
    for p in points {
        for k in 0..3 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    (lo, hi)
}

/// A move and a uniform scale that bring a cloud into the cube [-1, 1]^3 (computed in f64): geometry that squares
/// coordinates (kNN distances, covariances) then neither overflows (1e20) nor underflows (1e-20) in f32, and
/// normals and orientation do not change under it.
#[derive(Debug, Clone, Copy)]
pub struct UnitFrame {
    centre: [f64; 3],
    scale: f64,
}

impl UnitFrame {
    pub fn of(points: &[Point]) -> Self {
        let (lo, hi) = bounding_box(points);
        let centre: [f64; 3] = std::array::from_fn(|k| (lo[k] as f64 + hi[k] as f64) / 2.0);
        let half = (0..3).map(|k| (hi[k] as f64 - lo[k] as f64) / 2.0).fold(0.0f64, f64::max);
        let scale = if half > 0.0 && half.is_finite() { 1.0 / half } else { 1.0 };
        let centre = if centre.iter().all(|c| c.is_finite()) { centre } else { [0.0; 3] };
        Self { centre, scale }
    }

    pub fn apply(&self, p: Point) -> Point {
        std::array::from_fn(|k| ((p[k] as f64 - self.centre[k]) * self.scale) as f32)
    }

    pub fn apply_all(&self, points: &[Point]) -> Vec<Point> {
        points.par_iter().map(|&p| self.apply(p)).collect()
    }
}

/// `m` points spread evenly over the unit sphere (a Fibonacci lattice): a closed test surface.
#[cfg(test)]
pub(crate) fn fibonacci_sphere(m: usize) -> Vec<Point> {
    let golden = std::f32::consts::PI * (3.0 - 5f32.sqrt());
    (0..m)
        .map(|i| {
            let y = 1.0 - 2.0 * (i as f32 + 0.5) / m as f32;
            let r = (1.0 - y * y).sqrt();
            let t = golden * i as f32;
            [r * t.cos(), y, r * t.sin()]
        })
        .collect()
}

/// `values[order[i]]` at position `i`, in parallel.
pub(crate) fn gather<T: Copy + Send + Sync>(order: &[u32], values: &[T]) -> Vec<T> {
    order.par_iter().map(|&i| values[i as usize]).collect()
}

/// `values[i]` moved to position `order[i]`: undoes [`gather`] by the same `order` (a permutation).
pub(crate) fn scatter<T: Copy + Default>(order: &[u32], values: &[T]) -> Vec<T> {
    let mut out = vec![T::default(); values.len()];
    for (&i, &v) in order.iter().zip(values) {
        out[i as usize] = v;
    }
    out
}

/// Point indices sorted along a Morton (Z-order) curve over the bounding box.
pub(crate) fn morton_order(points: &[Point]) -> Vec<u32> {
    let (lo, hi) = bounding_box(points);
    let spread = (0..3).map(|k| hi[k] - lo[k]).fold(0.0f32, f32::max).max(f32::MIN_POSITIVE);
    let spread3 = |mut x: u64| {
        x &= 0x1f_ffff;
        x = (x | x << 32) & 0x1f00000000ffff;
        x = (x | x << 16) & 0x1f0000ff0000ff;
        x = (x | x << 8) & 0x100f00f00f00f00f;
        x = (x | x << 4) & 0x10c30c30c30c30c3;
        (x | x << 2) & 0x1249249249249249
    };
    let mut keyed: Vec<(u64, u32)> = points
        .par_iter()
        .enumerate()
        .map(|(i, p)| {
            let q = |k: usize| (((p[k] - lo[k]) / spread) * 2_097_151.0) as u64;
            (spread3(q(0)) | spread3(q(1)) << 1 | spread3(q(2)) << 2, i as u32)
        })
        .collect();
    keyed.par_sort_unstable();
    keyed.into_par_iter().map(|(_, i)| i).collect()
}
