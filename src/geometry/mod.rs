//! Pure geometry: kNN index, tiling into fixed-size patches, merging per-patch votes, orientation and the
//! classical PCA model. No I/O here.

pub mod eigen;
pub mod knn;
pub mod merge;
pub mod orient;
pub mod pca;
pub mod tiling;

/// A point or a vector in 3D.
pub type Point = [f32; 3];

#[inline]
pub(crate) fn dot(a: Point, b: Point) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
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
