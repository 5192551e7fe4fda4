//! k-nearest-neighbour queries over a cloud (kiddo's immutable k-d tree, f32, 3D).

use std::num::NonZeroUsize;

use kiddo::{ImmutableKdTree, SquaredEuclidean};

use super::Point;
use crate::cancel::{Cancel, Cancelled};

pub struct KnnIndex {
    tree: ImmutableKdTree<f32, 3>,
    len: usize,
}

impl KnnIndex {
    pub fn new(points: &[Point]) -> Self {
        Self { tree: ImmutableKdTree::new_from_slice(points), len: points.len() }
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Indices of the `k` nearest points to `query` (itself included when it is in the cloud), nearest first,
    /// with their squared distances. Returns fewer when the cloud has fewer than `k` points.
    pub fn nearest(&self, query: &Point, k: usize) -> Vec<(u32, f32)> {
        let Some(k) = NonZeroUsize::new(k.min(self.len)) else {
            return Vec::new();
        };
        self.tree.nearest_n::<SquaredEuclidean>(query, k).into_iter().map(|n| (n.item as u32, n.distance)).collect()
    }

    /// The nearest point to `query` and its squared distance, without the allocation of `nearest(query, 1)`
    /// (which may pick another of several equally near points); `None` for an empty cloud.
    pub fn nearest_one(&self, query: &Point) -> Option<(u32, f32)> {
        if self.len == 0 {
            return None;
        }
        let n = self.tree.nearest_one::<SquaredEuclidean>(query);
        Some((n.item as u32, n.distance))
    }

    /// The (at most) `max` nearest points within squared distance `r2` of `query` (inclusive), in no
    /// particular order, with their squared distances.
    pub fn nearest_within(&self, query: &Point, r2: f32, max: usize) -> Vec<(u32, f32)> {
        let Some(max) = NonZeroUsize::new(max) else {
            return Vec::new();
        };
        self.tree
            .nearest_n_within::<SquaredEuclidean>(query, r2, max, false)
            .into_iter()
            .map(|n| (n.item as u32, n.distance))
            .collect()
    }

    /// Every point within squared distance `r2` of `query` (inclusive), in no particular order, with its
    /// squared distance.
    pub fn within(&self, query: &Point, r2: f32) -> Vec<(u32, f32)> {
        self.tree
            .within_unsorted::<SquaredEuclidean>(query, r2)
            .into_iter()
            .map(|n| (n.item as u32, n.distance))
            .collect()
    }
}

/// The `k` nearest other points of every point, nearest first: row `i` is `rows[i * k..(i + 1) * k]`.
#[derive(Debug, Clone, Default)]
pub struct NearestRows {
    pub rows: Vec<u32>,
    pub k: usize,
}

/// The `k` nearest *other* points of every point, nearest first (ties may order differently from
/// [`KnnIndex::nearest`]). A point with fewer than `k` others pads its row with its own index.
///
/// All-points queries dominate orientation and the PCA model on large clouds, so they get a uniform grid
/// sized to the cloud's typical k-th-neighbour distance: each point scans the 3×3×3 cells around its own,
/// and the answer is exact when its k-th candidate is nearer than the block's boundary. Points where that
/// does not hold (sparse regions) or whose block is crowded (dense clusters, duplicates) ask the k-d tree,
/// so the result is exact for any cloud; only the speed depends on the sampling being roughly even.
pub fn all_nearest(points: &[Point], index: &KnnIndex, k: usize) -> NearestRows {
    NearestRows { rows: grid::all_nearest(points, index, k, &Cancel::never()).0, k }
}

/// [`all_nearest`], stopping with [`Cancelled`] once `stop` is set: every row looks at the flag first (one relaxed
/// load against a row's neighbour search), so a cancelled request leaves the search within a few rows.
pub fn all_nearest_cancellable(
    points: &[Point],
    index: &KnnIndex,
    k: usize,
    stop: &Cancel,
) -> Result<NearestRows, Cancelled> {
    stop.check()?;
    let rows = grid::all_nearest(points, index, k, stop).0;
    stop.check()?;
    Ok(NearestRows { rows, k })
}

mod grid;
pub mod growing;
mod patch;

pub use patch::patch_neighbours;

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::dist2;

    fn rng(seed: u64) -> impl FnMut() -> f32 {
        let mut rng = crate::test_rng::Rng(seed);
        move || rng.next()
    }

    #[test]
    fn a_cancelled_search_stops_and_says_so() {
        let mut r = rng(11);
        let points: Vec<Point> = (0..50_000).map(|_| [r(), r(), r()]).collect();
        let index = KnnIndex::new(&points);
        let stop = Cancel::new();
        assert!(all_nearest_cancellable(&points, &index, 8, &stop).is_ok());
        stop.cancel();
        assert_eq!(all_nearest_cancellable(&points, &index, 8, &stop).unwrap_err(), Cancelled);
        // Rows that see the flag leave without searching, on the grid and on the tree path (k past the grid's).
        let (rows, fallbacks) = grid::all_nearest(&points, &index, 8, &stop);
        assert!(rows.iter().all(|&j| j == 0) && fallbacks == 0);
        let (rows, _) = grid::all_nearest(&points, &index, grid::MAX_K + 1, &stop);
        assert!(rows.iter().all(|&j| j == 0));
    }

    /// Every row must hold the k nearest others: the same distances as the tree's answer, nearest first.
    /// Returns the fraction of rows the grid left to the tree.
    fn assert_exact(points: &[Point], k: usize) -> f64 {
        let index = KnnIndex::new(points);
        let (rows, fallbacks) = grid::all_nearest(points, &index, k, &Cancel::never());
        for (i, row) in rows.chunks(k).enumerate() {
            let mut want: Vec<f32> =
                index.nearest(&points[i], k + 1).iter().filter(|&&(j, _)| j as usize != i).map(|&(_, d)| d).collect();
            want.truncate(k);
            let got: Vec<f32> = row.iter().map(|&j| dist2(points[i], points[j as usize])).collect();
            assert!(row.iter().all(|&j| j as usize != i), "point {i} lists itself: {row:?}");
            for (g, w) in got.iter().zip(&want) {
                assert!((g - w).abs() <= 1e-6 * w.max(1e-12), "point {i}: got {got:?}, want {want:?}");
            }
            assert!(got.windows(2).all(|w| w[0] <= w[1]), "point {i}: not nearest first: {got:?}");
        }
        fallbacks as f64 / points.len().max(1) as f64
    }

    #[test]
    fn grid_answer_is_exact_on_a_surface() {
        let mut r = rng(7);
        let points: Vec<Point> = (0..20_000)
            .map(|_| {
                let face = (r() * 6.0) as usize % 6;
                let mut p = [r(), r(), r()];
                p[face / 2] = (face % 2) as f32;
                p
            })
            .collect();
        // Evenly spread: the grid answers nearly every row itself (the tree is only the safety net).
        for k in [10, 16] {
            let to_tree = assert_exact(&points, k);
            assert!(to_tree < 0.1, "k={k}: {:.1}% of rows went to the tree", 100.0 * to_tree);
        }
        assert_eq!(assert_exact(&points, grid::MAX_K + 1), 1.0, "rows longer than MAX_K are the tree's");
    }

    #[test]
    fn grid_answer_is_exact_on_uneven_clouds() {
        let mut r = rng(11);
        // A dense cluster, a sparse scatter, a line and exact duplicates in one cloud.
        let mut points: Vec<Point> = (0..6000).map(|_| [r() * 1e-3, r() * 1e-3, r() * 1e-3]).collect();
        points.extend((0..500).map(|_| [r() * 50.0, r() * 50.0, r() * 50.0]));
        points.extend((0..2000).map(|i| [5.0 + i as f32 * 0.01, 5.0, 5.0]));
        points.extend(std::iter::repeat_n([2.0, 2.0, 2.0], 40));
        assert_exact(&points, 10);
    }

    #[test]
    fn tiny_and_degenerate_clouds() {
        assert_exact(&[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 2.0, 0.0]], 2);
        let same = vec![[1.0, 1.0, 1.0]; 30];
        let rows = all_nearest(&same, &KnnIndex::new(&same), 5).rows;
        assert_eq!(rows.len(), 150);
        assert!(rows.chunks(5).enumerate().all(|(i, row)| row.iter().all(|&j| j as usize != i)));
        assert!(all_nearest(&[], &KnnIndex::new(&[]), 4).rows.is_empty());
    }
}
