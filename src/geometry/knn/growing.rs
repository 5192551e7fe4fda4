//! A spatial index that grows by appending points, for clouds that arrive in pieces (a scanner's frames).
//!
//! The points are kept in blocks, each with its own k-d tree and bounding box. Appending rebuilds only the
//! last block while it is smaller than [`SEALED_BLOCK`] points and starts a new one after: an append costs
//! what its own points (and at most one small block) cost, never the whole cloud, and every block but the
//! last holds at least `SEALED_BLOCK` points, so a cloud of `n` points has at most `n / SEALED_BLOCK + 1`
//! blocks. A query asks only the blocks whose box can hold an answer: for points that arrive spatially
//! coherent (a sweep), a query touches the blocks around it, however many lie elsewhere.
//!
//! Answers are exact over all the points appended so far.

use rayon::prelude::*;

use super::KnnIndex;
use crate::geometry::Point;

/// Points below which the last block keeps absorbing appends (rebuilt each time) instead of being sealed.
pub const SEALED_BLOCK: usize = 4096;
/// Points exactly as far as a query's k-th nearest are all kept up to this many times k per block: past
/// that (a crowd of duplicates), only the nearest are, so that a neighbourhood costs a bounded amount.
const TIES_KEPT: usize = 4;

struct Block {
    /// The block's points are `points[start..start + tree.len()]`.
    start: usize,
    tree: KnnIndex,
    bounds: Bounds,
}

#[derive(Debug, Clone, Copy)]
pub struct Bounds {
    pub lo: Point,
    pub hi: Point,
}

impl Bounds {
    pub fn of(points: &[Point]) -> Self {
        let mut b = Bounds { lo: [f32::INFINITY; 3], hi: [f32::NEG_INFINITY; 3] };
        for p in points {
            b.lo = std::array::from_fn(|k| b.lo[k].min(p[k]));
            b.hi = std::array::from_fn(|k| b.hi[k].max(p[k]));
        }
        b
    }

    /// The box grown by `margin` on every side.
    pub fn grown(&self, margin: f32) -> Self {
        Bounds { lo: self.lo.map(|x| x - margin), hi: self.hi.map(|x| x + margin) }
    }

    pub fn contains(&self, p: Point) -> bool {
        (0..3).all(|k| self.lo[k] <= p[k] && p[k] <= self.hi[k])
    }

    /// Squared distance from `p` to the nearest point of the box (0 inside).
    fn dist2_to(&self, p: Point) -> f32 {
        (0..3).map(|k| (self.lo[k] - p[k]).max(p[k] - self.hi[k]).max(0.0).powi(2)).sum()
    }

    /// Squared distance between the nearest points of two boxes (0 when they overlap).
    fn dist2_between(&self, other: &Bounds) -> f32 {
        (0..3).map(|k| (self.lo[k] - other.hi[k]).max(other.lo[k] - self.hi[k]).max(0.0).powi(2)).sum()
    }

    fn intersects(&self, other: &Bounds) -> bool {
        (0..3).all(|k| self.lo[k] <= other.hi[k] && other.lo[k] <= self.hi[k])
    }
}

#[derive(Default)]
pub struct GrowingIndex {
    points: Vec<Point>,
    blocks: Vec<Block>,
}

impl GrowingIndex {
    pub fn points(&self) -> &[Point] {
        &self.points
    }

    pub fn len(&self) -> usize {
        self.points.len()
    }

    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// Append `points`; they get the indices `len()..len() + points.len()`.
    pub fn append(&mut self, points: &[Point]) {
        if points.is_empty() {
            return;
        }
        let start = match self.blocks.last() {
            Some(last) if last.tree.len() < SEALED_BLOCK => self.blocks.pop().expect("last block").start,
            _ => self.points.len(),
        };
        self.points.extend_from_slice(points);
        let members = &self.points[start..];
        self.blocks.push(Block { start, tree: KnnIndex::new(members), bounds: Bounds::of(members) });
    }

    /// For every point of `queries` (indices of appended points): every appended point at most as far from
    /// it as its `k`-th nearest (itself included), ties at that distance included (up to [`TIES_KEPT`]
    /// times `k` per block). Returns the union, sorted. For such a query point the union holds its exact
    /// `k`-neighbourhood in the whole cloud, whichever of equally near points a search would pick.
    pub fn neighbourhoods(&self, queries: std::ops::Range<usize>, k: usize) -> Vec<u32> {
        if queries.is_empty() || k == 0 {
            return Vec::new();
        }
        let query_points = &self.points[queries.clone()];
        let candidates = self.candidate_blocks(query_points, k);
        let mut found: Vec<u32> = query_points
            .par_iter()
            .with_min_len(256)
            .flat_map_iter(|&q| {
                let reach = self.kth_dist2(q, k, &candidates);
                candidates.iter().map(|&b| &self.blocks[b]).filter(move |b| b.bounds.dist2_to(q) <= reach).flat_map(
                    move |b| {
                        let near = b.tree.nearest_within(&q, reach, TIES_KEPT * k);
                        near.into_iter().map(move |(i, _)| b.start as u32 + i)
                    },
                )
            })
            .collect();
        found.par_sort_unstable();
        found.dedup();
        found
    }

    /// Every appended point inside `bounds`, sorted.
    pub fn inside(&self, bounds: &Bounds) -> Vec<u32> {
        self.blocks
            .iter()
            .filter(|b| b.bounds.intersects(bounds))
            .flat_map(|b| {
                let members = &self.points[b.start..b.start + b.tree.len()];
                members.iter().enumerate().filter(|(_, p)| bounds.contains(**p)).map(move |(i, _)| (b.start + i) as u32)
            })
            .collect()
    }

    /// Squared distance from each of `queries` to its `k`-th nearest appended point (infinite when there
    /// are fewer).
    pub fn kth_nearest_dist2(&self, queries: &[Point], k: usize) -> Vec<f32> {
        if self.blocks.is_empty() || k == 0 {
            return vec![if k == 0 { 0.0 } else { f32::INFINITY }; queries.len()];
        }
        let candidates = self.candidate_blocks(queries, k);
        queries.par_iter().map(|&q| self.kth_dist2(q, k, &candidates)).collect()
    }

    /// The blocks that can hold one of the `k` nearest points of any of `queries`: those within the largest
    /// k-th distance the last block alone gives (an upper bound of every query's true one), the last block
    /// first.
    fn candidate_blocks(&self, queries: &[Point], k: usize) -> Vec<usize> {
        let last = self.blocks.len() - 1;
        let own = &self.blocks[last];
        let reach = if own.tree.len() < k {
            f32::INFINITY
        } else {
            queries
                .par_iter()
                .map(|q| own.tree.nearest(q, k).last().map_or(f32::INFINITY, |&(_, d2)| d2))
                .reduce(|| 0.0, f32::max)
        };
        let around = Bounds::of(queries);
        // The last block first: it holds the newest points, the nearest to a new frame's, so that its answer
        // lets most of the other blocks be skipped.
        std::iter::once(last)
            .chain((0..last).filter(|&b| self.blocks[b].bounds.dist2_between(&around) <= reach))
            .collect()
    }

    /// Squared distance from `q` to its `k`-th nearest point among the blocks `candidates` (the blocks that
    /// can hold a nearer one are all among them).
    fn kth_dist2(&self, q: Point, k: usize, candidates: &[usize]) -> f32 {
        let mut best: Vec<f32> = Vec::with_capacity(2 * k);
        let mut worst = f32::INFINITY;
        for block in candidates.iter().map(|&b| &self.blocks[b]) {
            if best.len() >= k && block.bounds.dist2_to(q) > worst {
                continue;
            }
            best.extend(block.tree.nearest(&q, k).into_iter().map(|(_, d2)| d2));
            best.sort_unstable_by(f32::total_cmp);
            best.truncate(k);
            if best.len() >= k {
                worst = best[k - 1];
            }
        }
        if best.len() >= k { worst } else { f32::INFINITY }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::dist2;

    /// Squared distance from `q` to its `k`-th nearest of `points`, by brute force.
    fn brute_kth(points: &[Point], q: Point, k: usize) -> f32 {
        let mut d: Vec<f32> = points.iter().map(|&p| dist2(p, q)).collect();
        d.sort_unstable_by(f32::total_cmp);
        d.get(k - 1).copied().unwrap_or(f32::INFINITY)
    }

    fn sheet(n: usize) -> Vec<Point> {
        (0..n * n).map(|i| [(i / n) as f32 * 0.1, (i % n) as f32 * 0.1, ((i * 7919) % 13) as f32 * 1e-3]).collect()
    }

    #[test]
    fn neighbourhoods_are_exact_over_every_block() {
        let cloud = sheet(110);
        let mut index = GrowingIndex::default();
        // Frames of uneven sizes: some absorbed by the last block, some sealed.
        let mut at = 0;
        for size in [50, 3000, 1200, 5000, 10, 2840] {
            index.append(&cloud[at..at + size]);
            let got = index.neighbourhoods(at..at + size, 16);
            let so_far = &cloud[..at + size];
            for (i, &q) in cloud.iter().enumerate().skip(at).take(size) {
                let reach = brute_kth(so_far, q, 16);
                let want = so_far.iter().enumerate().filter(|(_, p)| dist2(**p, q) <= reach);
                for (j, _) in want {
                    assert!(got.binary_search(&(j as u32)).is_ok(), "point {i}: neighbour {j} missing");
                }
                assert_eq!(index.kth_nearest_dist2(&[q], 16), [reach]);
            }
            at += size;
        }
        assert_eq!(index.len(), cloud.len());
        assert!(index.blocks.len() < 6, "small appends are absorbed: {} blocks", index.blocks.len());
    }

    #[test]
    fn a_crowd_of_duplicates_is_answered() {
        let mut index = GrowingIndex::default();
        index.append(&vec![[1.0, 2.0, 3.0]; 5000]);
        index.append(&vec![[1.0, 2.0, 3.0]; 3000]);
        let got = index.neighbourhoods(5000..8000, 16);
        assert!(got.len() >= 16 && got.len() <= 8000, "{} points", got.len());
        assert!(got.windows(2).all(|w| w[0] < w[1]), "sorted, once each");
    }

    #[test]
    fn inside_finds_every_point_of_a_box() {
        let cloud = sheet(40);
        let mut index = GrowingIndex::default();
        for frame in cloud.chunks(700) {
            index.append(frame);
        }
        let b = Bounds { lo: [0.5, 0.5, -1.0], hi: [1.5, 2.0, 1.0] };
        let want: Vec<u32> = (0..cloud.len() as u32).filter(|&i| b.contains(cloud[i as usize])).collect();
        let mut got = index.inside(&b);
        got.sort_unstable();
        assert_eq!(got, want);
    }
}
