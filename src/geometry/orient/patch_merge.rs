//! Stage 2: patches merge greedily, strongest boundary first, by the summed votes of every edge between them.

use std::collections::BinaryHeap;

use rayon::prelude::*;
use rustc_hash::FxHashMap as HashMap;

use super::parity::ParityForest;

/// The votes of the edges (or views of the outside) between two nodes: `sum` signed (+ for "consistent as they
/// stand", − for "flip one"), `weight` the sum of their magnitudes, `count` how many.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub(super) struct Vote {
    pub(super) sum: f32,
    pub(super) weight: f32,
    pub(super) count: u32,
}

impl Vote {
    pub(super) fn new(vote: f32) -> Self {
        Self { sum: vote, weight: vote.abs(), count: 1 }
    }

    pub(super) fn add(&mut self, other: Vote) {
        self.sum += other.sum;
        self.weight += other.weight;
        self.count += other.count;
    }

    fn flipped(self) -> Self {
        Self { sum: -self.sum, ..self }
    }

    /// How far the votes agree on the decision they make (`|sum| / weight`), shrunk where they are few for the
    /// `turned` points they decide — by `count / (count + √turned)`: one vote seats one point with confidence ½,
    /// and a region is as sure as its boundary is long (a sheet of `s` points has a boundary of some `√s` points)
    /// — and independent of the votes' scale (the edges of sharp points, whose normals are unreliable, all count
    /// for less).
    pub(super) fn confidence(self, turned: u64) -> f32 {
        if self.weight <= 0.0 {
            return 0.0;
        }
        let shrink = self.count as f32 / (self.count as f32 + (turned.max(1) as f32).sqrt());
        (self.sum.abs() / self.weight * shrink).clamp(0.0, 1.0)
    }
}

/// The merge's outcome: which node joined which, with its relative flip, and for each patch the confidence
/// of the weakest decision between it and its root.
pub(super) struct Merged {
    pub(super) forest: ParityForest,
    pub(super) confidence: Vec<f32>,
}

/// Merges the patches `0..out` (of `sizes` points) and the outside (node `out`) by `votes` (`votes[a][b]`: the
/// votes between `a` and `b`), strongest first, re-summing the votes of a merged patch's boundaries.
///
/// Each decision's confidence belongs to the side it turns: the smaller of the two groups it joins, in
/// points, or the group that joins the outside (the frame every sign ends in).
pub(super) fn merge_patches(mut votes: Vec<HashMap<u32, Vote>>, sizes: &[u32], out: usize) -> Merged {
    debug_assert_eq!(sizes.len(), out);
    let mut patch_forest = ParityForest::new(out + 1);
    let mut groups = Dendrogram::new(sizes);
    // Boundaries strongest first: the initial ones in one sorted list, re-summed ones in a heap, taken in the
    // order one heap holding both would give (the heap stays small: popping one of every boundary would be
    // most of the merge's work).
    let mut initial: Vec<(u32, u32, u32)> = votes
        .par_iter()
        .enumerate()
        .flat_map_iter(|(a, row)| {
            row.iter().filter(move |&(&b, _)| (a as u32) < b).map(move |(&b, v)| (v.sum.abs().to_bits(), a as u32, b))
        })
        .collect();
    initial.par_sort_unstable_by(|x, y| y.cmp(x));
    let mut initial = initial.into_iter().peekable();
    let mut heap: BinaryHeap<(u32, u32, u32)> = BinaryHeap::new();
    let mut alive = vec![true; out + 1];
    let total: u64 = sizes.iter().map(|&s| s as u64).sum();
    loop {
        let strongest = match (initial.peek(), heap.peek()) {
            (Some(i), Some(h)) if h > i => heap.pop(),
            (Some(_), _) => initial.next(),
            (None, _) => heap.pop(),
        };
        let Some((key, a, b)) = strongest else {
            break;
        };
        let (a, b) = (a as usize, b as usize);
        if !alive[a] || !alive[b] {
            continue;
        }
        let Some(&v) = votes[a].get(&(b as u32)) else {
            continue;
        };
        if v.sum.abs().to_bits() != key {
            continue; // superseded by a re-summed vote
        }
        // Merge the patch with fewer neighbours into the other.
        let (keep, gone) = if votes[a].len() >= votes[b].len() { (a, b) } else { (b, a) };
        let flip = v.sum < 0.0;
        patch_forest.union(keep, gone, flip);
        let turned = groups.join(keep, gone, v);
        // The decisions that turn a sizeable share of the cloud: where a region answered with the wrong sign comes from.
        if turned.points.saturating_mul(100) >= total && turned.points != u64::MAX {
            tracing::debug!(
                turned = turned.points,
                other = turned.other,
                with_outside = turned.other == u64::MAX,
                flip,
                sum = v.sum,
                weight = v.weight,
                count = v.count,
                confidence = turned.confidence,
                "orientation decision"
            );
        }
        alive[gone] = false;
        let moved = std::mem::take(&mut votes[gone]);
        votes[keep].remove(&(gone as u32));
        for (c, w) in moved {
            let c = c as usize;
            if c == keep {
                continue;
            }
            let w = if flip { w.flipped() } else { w };
            votes[c].remove(&(gone as u32));
            let total = {
                let e = votes[keep].entry(c as u32).or_default();
                e.add(w);
                *e
            };
            votes[c].insert(keep as u32, total);
            heap.push((total.sum.abs().to_bits(), keep.min(c) as u32, keep.max(c) as u32));
        }
    }
    Merged { forest: patch_forest, confidence: groups.weakest_per_leaf(out) }
}

/// The side of a decision that it turned: its points, the other side's, and the decision's confidence.
struct Turned {
    points: u64,
    other: u64,
    confidence: f32,
}

/// The merges as a tree: a leaf per patch and the outside, a node per merge, each link holding the confidence of
/// the decision that turned its side.
struct Dendrogram {
    /// Points under each node; the outside counts as larger than any group.
    points: Vec<u64>,
    parent: Vec<u32>,
    link: Vec<f32>,
    /// The node standing for the group that merge node `i` (a patch or the outside) represents now.
    group: Vec<u32>,
}

impl Dendrogram {
    fn new(sizes: &[u32]) -> Self {
        let mut points: Vec<u64> = sizes.iter().map(|&s| s as u64).collect();
        points.push(u64::MAX);
        let n = points.len();
        Self { points, parent: (0..n as u32).collect(), link: vec![1.0; n], group: (0..n as u32).collect() }
    }

    /// Joins the groups of `keep` and `gone` by `vote`; returns the side it turned.
    fn join(&mut self, keep: usize, gone: usize, vote: Vote) -> Turned {
        let (a, b) = (self.group[keep] as usize, self.group[gone] as usize);
        let joined = self.parent.len();
        let (turned, other) = if self.points[a] <= self.points[b] { (a, b) } else { (b, a) };
        self.link[turned] = vote.confidence(self.points[turned]);
        let side = Turned { points: self.points[turned], other: self.points[other], confidence: self.link[turned] };
        self.parent[a] = joined as u32;
        self.parent[b] = joined as u32;
        self.points.push(self.points[a].saturating_add(self.points[b]));
        self.parent.push(joined as u32);
        self.link.push(1.0);
        self.group[keep] = joined as u32;
        side
    }

    /// For each of the first `leaves` nodes, the smallest link on its way to its root.
    fn weakest_per_leaf(&self, leaves: usize) -> Vec<f32> {
        // Parents are made after their children: from the last node back, a parent's path is known first.
        let mut weakest = self.link.clone();
        for i in (0..self.parent.len()).rev() {
            let p = self.parent[i] as usize;
            if p != i {
                weakest[i] = weakest[i].min(weakest[p]);
            }
        }
        weakest.truncate(leaves);
        weakest
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn votes(n: usize, edges: &[(u32, u32, Vote)]) -> Vec<HashMap<u32, Vote>> {
        let mut votes = vec![HashMap::default(); n];
        for &(a, b, v) in edges {
            votes[a as usize].insert(b, v);
            votes[b as usize].insert(a, v);
        }
        votes
    }

    #[test]
    fn the_turned_side_holds_the_decision_confidence() {
        // Patches 0 (100 points) and 1 (10 points) agree strongly; 2 (5 points) joins 1 on a split vote.
        let strong = Vote { sum: 19.0, weight: 19.0, count: 19 };
        let split = Vote { sum: -0.5, weight: 4.5, count: 9 };
        let merged = merge_patches(votes(4, &[(0, 1, strong), (1, 2, split)]), &[100, 10, 5], 3);
        let c = merged.confidence;
        assert!((c[0] - 1.0).abs() < 1e-6, "the largest group turns for nobody: {c:?}");
        let shrink = |count: f32, points: f32| count / (count + points.sqrt());
        assert!((c[1] - shrink(19.0, 10.0)).abs() < 1e-6, "{c:?}");
        assert!((c[2] - 0.5 / 4.5 * shrink(9.0, 5.0)).abs() < 1e-6, "{c:?}");
    }

    #[test]
    fn joining_the_outside_turns_the_group() {
        let outside = Vote { sum: 3.0, weight: 5.0, count: 4 };
        let edge = Vote { sum: 10.0, weight: 10.0, count: 9 };
        let merged = merge_patches(votes(3, &[(0, 1, edge), (0, 2, outside)]), &[50, 60], 2);
        let c = merged.confidence;
        let joined = 0.6 * 4.0 / (4.0 + 110f32.sqrt());
        assert!((c[0] - joined).abs() < 1e-6 && (c[1] - joined).abs() < 1e-6, "{c:?}");
    }
}
