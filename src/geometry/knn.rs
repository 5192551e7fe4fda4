//! k-nearest-neighbour queries over a cloud (kiddo's immutable k-d tree, f32, 3D).

use std::num::NonZeroUsize;

use kiddo::{ImmutableKdTree, SquaredEuclidean};

use super::Point;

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
}

/// The `k` nearest *other* points of every point, nearest first, as one row-major list of `k` indices per
/// point (ties may order differently from [`KnnIndex::nearest`]). A point with fewer than `k` others
/// pads its row with its own index.
///
/// All-points queries dominate orientation and the PCA model on large clouds, so they get a uniform grid
/// sized to the cloud's typical k-th-neighbour distance: each point scans the 3×3×3 cells around its own,
/// and the answer is exact when its k-th candidate is nearer than the block's boundary. Points where that
/// does not hold (sparse regions) or whose block is crowded (dense clusters, duplicates) ask the k-d tree,
/// so the result is exact for any cloud; only the speed depends on the sampling being roughly even.
pub fn all_nearest(points: &[Point], index: &KnnIndex, k: usize) -> Vec<u32> {
    grid::all_nearest(points, index, k)
}

mod grid {
    use std::collections::HashMap;
    use std::hash::{BuildHasherDefault, Hasher};

    use rayon::prelude::*;

    use super::{KnnIndex, Point};
    use crate::geometry::dist2;

    /// Queries used to estimate the k-th-neighbour distance that sizes the cells.
    const SIZE_SAMPLES: usize = 2048;
    /// Cell edge in units of the median k-th-neighbour distance: large enough that few points fall back
    /// to the tree, small enough to keep the candidate lists short.
    const CELL_PER_RADIUS: f32 = 1.25;
    /// A block holding more candidates than this is answered by the tree (per point: O(k log n)).
    const MAX_CANDIDATES: usize = 512;
    /// Longest row the grid answers; longer ones go to the tree.
    const MAX_K: usize = 32;
    /// Cell coordinates are packed into 21 bits per axis.
    const MAX_CELLS_PER_AXIS: f32 = ((1 << 21) - 2) as f32;

    /// The 27 cell offsets of a block, by how many axes they step along (0, then 1, 2, 3).
    const BLOCK_NEAREST_FIRST: [[i8; 3]; 27] = {
        let mut out = [[0i8; 3]; 27];
        let mut n = 0;
        let mut steps = 0;
        while steps <= 3 {
            let mut i = 0;
            while i < 27 {
                let o = [(i % 3) as i8 - 1, (i / 3 % 3) as i8 - 1, (i / 9) as i8 - 1];
                if (o[0] != 0) as i32 + (o[1] != 0) as i32 + (o[2] != 0) as i32 == steps {
                    out[n] = o;
                    n += 1;
                }
                i += 1;
            }
            steps += 1;
        }
        out
    };

    /// Cell keys are already well mixed by a multiply; SipHash would cost more than the rest of a lookup.
    #[derive(Default)]
    struct KeyHasher(u64);
    impl Hasher for KeyHasher {
        fn finish(&self) -> u64 {
            self.0
        }
        fn write(&mut self, bytes: &[u8]) {
            for &b in bytes {
                self.0 = (self.0 ^ b as u64).wrapping_mul(0x100000001b3);
            }
        }
        fn write_u64(&mut self, key: u64) {
            self.0 = (key ^ (key >> 29)).wrapping_mul(0x9E37_79B9_7F4A_7C15);
        }
    }

    struct Grid {
        lo: Point,
        hi: Point,
        cell: f32,
        /// Point indices sorted by cell, and each cell's range in that list.
        sorted: Vec<u32>,
        sorted_points: Vec<Point>,
        ranges: Vec<(u32, u32)>,
        cell_coords: Vec<[u32; 3]>,
        cell_of_key: HashMap<u64, u32, BuildHasherDefault<KeyHasher>>,
    }

    fn key(c: [u32; 3]) -> u64 {
        (c[2] as u64) << 42 | (c[1] as u64) << 21 | c[0] as u64
    }

    impl Grid {
        fn coords(&self, p: Point) -> [u32; 3] {
            std::array::from_fn(|a| ((p[a] - self.lo[a]) / self.cell) as u32)
        }

        fn build(points: &[Point], cell: f32, lo: Point, hi: Point) -> Self {
            let mut grid = Grid {
                lo,
                hi,
                cell,
                sorted: Vec::new(),
                sorted_points: Vec::new(),
                ranges: Vec::new(),
                cell_coords: Vec::new(),
                cell_of_key: HashMap::default(),
            };
            let mut keyed: Vec<(u64, u32)> =
                points.par_iter().enumerate().map(|(i, &p)| (key(grid.coords(p)), i as u32)).collect();
            keyed.par_sort_unstable();
            let mut start = 0usize;
            while start < keyed.len() {
                let k = keyed[start].0;
                let mut end = start + 1;
                while end < keyed.len() && keyed[end].0 == k {
                    end += 1;
                }
                grid.cell_of_key.insert(k, grid.ranges.len() as u32);
                grid.ranges.push((start as u32, end as u32));
                grid.cell_coords.push([(k & 0x1f_ffff) as u32, (k >> 21 & 0x1f_ffff) as u32, (k >> 42) as u32]);
                start = end;
            }
            grid.sorted = keyed.iter().map(|&(_, i)| i).collect();
            grid.sorted_points = grid.sorted.par_iter().map(|&i| points[i as usize]).collect();
            grid
        }

        /// Ranges (in `sorted`) of the occupied cells of the 3×3×3 block around cell `c`, its own cell
        /// first and the corners last, so that the nearest candidates tend to come first.
        fn block(&self, c: [u32; 3], out: &mut Vec<(u32, u32)>) {
            out.clear();
            for offset in BLOCK_NEAREST_FIRST {
                let n: [i64; 3] = std::array::from_fn(|a| c[a] as i64 + offset[a] as i64);
                if n.iter().any(|&v| v < 0) {
                    continue;
                }
                if let Some(&id) = self.cell_of_key.get(&key([n[0] as u32, n[1] as u32, n[2] as u32])) {
                    out.push(self.ranges[id as usize]);
                }
            }
        }

        /// Distance from `p` (in cell `c`) to the nearest face of the block that still has space beyond it
        /// inside the bounding box: nothing outside the block can be nearer.
        fn margin(&self, p: Point, c: [u32; 3]) -> f32 {
            let mut m = f32::INFINITY;
            for a in 0..3 {
                let below = self.lo[a] + (c[a] as f32 - 1.0) * self.cell;
                let above = self.lo[a] + (c[a] as f32 + 2.0) * self.cell;
                if below > self.lo[a] {
                    m = m.min(p[a] - below);
                }
                if above <= self.hi[a] {
                    m = m.min(above - p[a]);
                }
            }
            m
        }
    }

    /// The `k` nearest candidates seen so far, ascending by squared distance.
    struct Best {
        k: usize,
        len: usize,
        /// Nothing at or beyond this squared distance can enter.
        bound: f32,
        dist: [f32; MAX_K],
        item: [u32; MAX_K],
    }

    impl Best {
        fn new(k: usize) -> Self {
            Self { k, len: 0, bound: f32::INFINITY, dist: [0.0; MAX_K], item: [0; MAX_K] }
        }

        /// Starts over, accepting only candidates nearer than `bound` (squared).
        fn reset(&mut self, bound: f32) {
            self.len = 0;
            self.bound = bound;
        }

        #[inline]
        fn offer(&mut self, d: f32, j: u32) {
            if d >= self.bound {
                return;
            }
            if self.len < self.k {
                self.len += 1;
            }
            // Shift larger entries up by one (the last falls off when full).
            let mut at = self.len - 1;
            while at > 0 && self.dist[at - 1] > d {
                self.dist[at] = self.dist[at - 1];
                self.item[at] = self.item[at - 1];
                at -= 1;
            }
            self.dist[at] = d;
            self.item[at] = j;
            if self.len == self.k {
                self.bound = self.bound.min(self.dist[self.k - 1]);
            }
        }
    }

    pub(super) fn all_nearest(points: &[Point], index: &KnnIndex, k: usize) -> Vec<u32> {
        let n = points.len();
        let mut rows = vec![0u32; n * k];
        if n == 0 || k == 0 {
            return rows;
        }
        let tree_row = |i: usize, row: &mut [u32]| {
            let mut found = index.nearest(&points[i], k + 1).into_iter().map(|(j, _)| j).filter(|&j| j as usize != i);
            for slot in row.iter_mut() {
                // Duplicates can crowd `i` out of its own list; then the k + 1 results hold k others.
                *slot = found.next().unwrap_or(i as u32);
            }
        };
        let grid = if k <= MAX_K { size_grid(points, index, k) } else { None };
        let Some(grid) = grid else {
            rows.par_chunks_mut(k).enumerate().for_each(|(i, row)| tree_row(i, row));
            return rows;
        };

        // Rows in grid order first (consecutive points share a cell and its candidate block), then
        // scattered back.
        let fallbacks = std::sync::atomic::AtomicUsize::new(0);
        let mut by_cell = vec![0u32; n * k];
        let cell_of_sorted: Vec<u32> = {
            let mut v = vec![0u32; n];
            for (c, &(s, e)) in grid.ranges.iter().enumerate() {
                v[s as usize..e as usize].fill(c as u32);
            }
            v
        };
        by_cell.par_chunks_mut(k).enumerate().with_min_len(256).for_each_init(
            || (u32::MAX, Vec::new(), 0usize, Best::new(k)),
            |(cached_cell, block, candidates, best), (s, row)| {
                let cell = cell_of_sorted[s];
                if cell != *cached_cell {
                    grid.block(grid.cell_coords[cell as usize], block);
                    *candidates = block.iter().map(|&(a, b)| (b - a) as usize).sum();
                    *cached_cell = cell;
                }
                let i = grid.sorted[s];
                let p = grid.sorted_points[s];
                if *candidates <= MAX_CANDIDATES {
                    // A candidate beyond the margin could be beaten by a point outside the block, so
                    // a row that needs one goes to the tree anyway: never take one.
                    let margin = grid.margin(p, grid.cell_coords[cell as usize]);
                    best.reset(margin * margin);
                    for &(a, b) in block.iter() {
                        for (t, &q) in (a..b).zip(&grid.sorted_points[a as usize..b as usize]) {
                            if t as usize != s {
                                best.offer(dist2(p, q), t);
                            }
                        }
                    }
                    if best.len == k {
                        for (slot, &t) in row.iter_mut().zip(&best.item[..k]) {
                            *slot = grid.sorted[t as usize];
                        }
                        return;
                    }
                }
                fallbacks.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                tree_row(i as usize, row);
            },
        );
        tracing::debug!(
            points = n,
            k,
            cells = grid.ranges.len(),
            tree_fallbacks = fallbacks.into_inner(),
            "all-points kNN on a grid"
        );
        let mut position = vec![0u32; n];
        for (s, &i) in grid.sorted.iter().enumerate() {
            position[i as usize] = s as u32;
        }
        rows.par_chunks_mut(k).zip(position.par_iter()).for_each(|(row, &s)| {
            row.copy_from_slice(&by_cell[s as usize * k..(s as usize + 1) * k]);
        });
        rows
    }

    /// A grid whose cells are `CELL_PER_RADIUS` times the median k-th-neighbour distance of a sample, or
    /// `None` when the cloud is degenerate for a grid (all points coincide, or too spread out to index).
    fn size_grid(points: &[Point], index: &KnnIndex, k: usize) -> Option<Grid> {
        let n = points.len();
        let (mut lo, mut hi) = ([f32::INFINITY; 3], [f32::NEG_INFINITY; 3]);
        for p in points {
            for a in 0..3 {
                lo[a] = lo[a].min(p[a]);
                hi[a] = hi[a].max(p[a]);
            }
        }
        let stride = n.div_ceil(SIZE_SAMPLES).max(1);
        let mut radii: Vec<f32> = (0..n)
            .step_by(stride)
            .collect::<Vec<_>>()
            .par_iter()
            .filter_map(|&i| index.nearest(&points[i], k + 1).last().map(|&(_, d)| d.sqrt()))
            .collect();
        if radii.is_empty() {
            return None;
        }
        let mid = radii.len() / 2;
        let radius = *radii.select_nth_unstable_by(mid, f32::total_cmp).1;
        let extent = (0..3).map(|a| hi[a] - lo[a]).fold(0.0f32, f32::max);
        let cell = (radius * CELL_PER_RADIUS).max(extent / MAX_CELLS_PER_AXIS);
        (cell > 0.0 && cell.is_finite()).then(|| Grid::build(points, cell, lo, hi))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::dist2;

    fn rng(mut s: u64) -> impl FnMut() -> f32 {
        move || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 40) as f32 / (1u64 << 24) as f32
        }
    }

    /// Every row must hold the k nearest others: the same distances as the tree's answer, nearest first.
    fn assert_exact(points: &[Point], k: usize) {
        let index = KnnIndex::new(points);
        let rows = all_nearest(points, &index, k);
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
        assert_exact(&points, 10);
        assert_exact(&points, 16);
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
        let rows = all_nearest(&same, &KnnIndex::new(&same), 5);
        assert_eq!(rows.len(), 150);
        assert!(rows.chunks(5).enumerate().all(|(i, row)| row.iter().all(|&j| j as usize != i)));
        assert!(all_nearest(&[], &KnnIndex::new(&[]), 4).is_empty());
    }
}
