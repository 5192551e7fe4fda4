//! All-points kNN on a uniform grid (see [`super::all_nearest`]).
//!
//! Cells are keyed `z·2⁴² + y·2²¹ + x` and sorted, so the three cells `x−1..=x+1` of any row `(y, z)` are
//! one contiguous run of keys and of points. A block is then nine runs, found by cursors that only move
//! forward as cells are visited in key order: no hashing, and memory is touched in order.

use rayon::prelude::*;

use super::{KnnIndex, Point};
use crate::cancel::Cancel;
use crate::geometry::{bounding_box, dist2};

/// Queries used to estimate the k-th-neighbour distance that sizes the cells.
const SIZE_SAMPLES: usize = 2048;
/// The cells are sized to this quantile of the sampled k-th-neighbour distances, so that the sparser
/// parts of an uneven cloud still find their neighbours in the grid (denser parts scan more candidates,
/// which costs less than asking the tree).
const SIZE_QUANTILE: f64 = 0.9;
/// Cell edge in units of that distance: large enough that few points fall back to the tree, small
/// enough to keep the candidate lists short.
const CELL_PER_RADIUS: f32 = 1.0;
/// A block holding more candidates than this is answered by the tree (per point: O(k log n)).
const MAX_CANDIDATES: usize = 512;
/// Longest row the grid answers; longer ones go to the tree.
pub(super) const MAX_K: usize = 32;
/// Cell coordinates are packed into 21 bits per axis (and `x + 1` must still fit).
const MAX_CELLS_PER_AXIS: f32 = ((1 << 21) - 2) as f32;
/// Row offsets `(dy, dz)` of a block, the cell's own row first so that near candidates come early.
const ROWS: [(i64, i64); 9] = [(0, 0), (-1, 0), (1, 0), (0, -1), (0, 1), (-1, -1), (1, -1), (-1, 1), (1, 1)];

fn key(x: u64, y: u64, z: u64) -> u64 {
    z << 42 | y << 21 | x
}

struct Grid {
    lo: Point,
    hi: Point,
    cell: f32,
    /// Point indices sorted by cell key, with their coordinates alongside.
    sorted: Vec<u32>,
    sorted_points: Vec<Point>,
    /// Occupied cells in key order: key, coordinates and the run of `sorted` they hold.
    keys: Vec<u64>,
    coords: Vec<[u32; 3]>,
    starts: Vec<u32>,
}

impl Grid {
    fn build(points: &[Point], cell: f32, lo: Point, hi: Point) -> Self {
        let coords = |p: Point| -> [u64; 3] { std::array::from_fn(|a| ((p[a] - lo[a]) / cell) as u64) };
        let mut keyed: Vec<(u64, u32)> = points
            .par_iter()
            .enumerate()
            .map(|(i, &p)| {
                let [x, y, z] = coords(p);
                (key(x, y, z), i as u32)
            })
            .collect();
        keyed.par_sort_unstable();
        let (mut keys, mut cell_coords, mut starts) = (Vec::new(), Vec::new(), Vec::new());
        for (s, &(k, _)) in keyed.iter().enumerate() {
            if keys.last() != Some(&k) {
                keys.push(k);
                cell_coords.push([(k & 0x1f_ffff) as u32, (k >> 21 & 0x1f_ffff) as u32, (k >> 42) as u32]);
                starts.push(s as u32);
            }
        }
        starts.push(keyed.len() as u32);
        let sorted: Vec<u32> = keyed.into_par_iter().map(|(_, i)| i).collect();
        let sorted_points = sorted.par_iter().map(|&i| points[i as usize]).collect();
        Grid { lo, hi, cell, sorted, sorted_points, keys, coords: cell_coords, starts }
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

/// The block of one cell as runs of `sorted`, found by per-row cursors into `keys`.
struct BlockCursor {
    /// Last cell looked up, and per row the first cell whose key is not below that row's run.
    cell: usize,
    next: [usize; 9],
    runs: Vec<(u32, u32)>,
    candidates: usize,
}

impl BlockCursor {
    fn new() -> Self {
        Self { cell: usize::MAX, next: [0; 9], runs: Vec::with_capacity(9), candidates: 0 }
    }

    fn seek(&mut self, grid: &Grid, cell: usize) {
        if cell == self.cell {
            return;
        }
        // Cursors move forward only; a job that starts elsewhere (or goes back) searches afresh.
        let fresh = self.cell == usize::MAX || cell < self.cell;
        self.cell = cell;
        self.runs.clear();
        self.candidates = 0;
        let [x, y, z] = grid.coords[cell].map(|c| c as i64);
        for (r, &(dy, dz)) in ROWS.iter().enumerate() {
            let (ry, rz) = (y + dy, z + dz);
            if ry < 0 || rz < 0 {
                continue;
            }
            // Keys from (x−1, ry, rz) to (x+1, ry, rz); at x = 0 the run starts at a key of the
            // never-occupied column x = 2²¹ − 1 of the row before, which changes nothing.
            let first = key(x as u64, ry as u64, rz as u64).saturating_sub(1);
            let last = key(x as u64 + 1, ry as u64, rz as u64);
            let at = &mut self.next[r];
            if fresh {
                *at = grid.keys.partition_point(|&k| k < first);
            } else {
                while *at < grid.keys.len() && grid.keys[*at] < first {
                    *at += 1;
                }
            }
            let mut end = *at;
            while end < grid.keys.len() && grid.keys[end] <= last {
                end += 1;
            }
            if end > *at {
                let run = (grid.starts[*at], grid.starts[end]);
                self.candidates += (run.1 - run.0) as usize;
                self.runs.push(run);
            }
        }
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

/// Rows as [`super::all_nearest`] returns them, and how many were answered by the tree.
/// A row that finds `stop` set is left zero: the caller checks the flag and discards the rows.
pub(super) fn all_nearest(points: &[Point], index: &KnnIndex, k: usize, stop: &Cancel) -> (Vec<u32>, usize) {
    let n = points.len();
    let mut rows = vec![0u32; n * k];
    if n == 0 || k == 0 {
        return (rows, 0);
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
        rows.par_chunks_mut(k).enumerate().for_each(|(i, row)| {
            if !stop.is_cancelled() {
                tree_row(i, row);
            }
        });
        return (rows, n);
    };

    // Rows in grid order first (consecutive points share a cell and its block), then scattered back.
    let fallbacks = std::sync::atomic::AtomicUsize::new(0);
    let mut by_cell = vec![0u32; n * k];
    let mut cell_of_sorted = vec![0u32; n];
    for (c, w) in grid.starts.windows(2).enumerate() {
        cell_of_sorted[w[0] as usize..w[1] as usize].fill(c as u32);
    }
    by_cell.par_chunks_mut(k).enumerate().with_min_len(1024).for_each_init(
        || (BlockCursor::new(), Best::new(k)),
        |(block, best), (s, row)| {
            if stop.is_cancelled() {
                return;
            }
            let cell = cell_of_sorted[s] as usize;
            block.seek(&grid, cell);
            let p = grid.sorted_points[s];
            if block.candidates <= MAX_CANDIDATES {
                // A candidate beyond the margin could be beaten by a point outside the block, so a row
                // that needs one goes to the tree anyway: never take one.
                let margin = grid.margin(p, grid.coords[cell]);
                best.reset(margin * margin);
                for &(a, b) in &block.runs {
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
            tree_row(grid.sorted[s] as usize, row);
        },
    );
    drop(cell_of_sorted);
    let fallbacks = fallbacks.into_inner();
    tracing::debug!(points = n, k, cells = grid.keys.len(), tree_fallbacks = fallbacks, "all-points kNN on a grid");
    let mut position = vec![0u32; n];
    for (s, &i) in grid.sorted.iter().enumerate() {
        position[i as usize] = s as u32;
    }
    rows.par_chunks_mut(k).zip(position.par_iter()).for_each(|(row, &s)| {
        row.copy_from_slice(&by_cell[s as usize * k..(s as usize + 1) * k]);
    });
    (rows, fallbacks)
}

/// A grid whose cells are `CELL_PER_RADIUS` times a quantile of the k-th-neighbour distances of a sample, or
/// `None` when the cloud is degenerate for a grid (all points coincide, or too spread out to index).
fn size_grid(points: &[Point], index: &KnnIndex, k: usize) -> Option<Grid> {
    let n = points.len();
    let (lo, hi) = bounding_box(points);
    let stride = n.div_ceil(SIZE_SAMPLES).max(1);
    let samples: Vec<usize> = (0..n).step_by(stride).collect();
    let mut radii: Vec<f32> =
        samples.par_iter().filter_map(|&i| index.nearest(&points[i], k + 1).last().map(|&(_, d)| d.sqrt())).collect();
    if radii.is_empty() {
        return None;
    }
    let at = ((radii.len() - 1) as f64 * SIZE_QUANTILE) as usize;
    let radius = *radii.select_nth_unstable_by(at, f32::total_cmp).1;
    let extent = (0..3).map(|a| hi[a] - lo[a]).fold(0.0f32, f32::max);
    let cell = (radius * CELL_PER_RADIUS).max(extent / MAX_CELLS_PER_AXIS);
    (cell > 0.0 && cell.is_finite()).then(|| Grid::build(points, cell, lo, hi))
}
