//! Normal orientation.
//!
//! The networks and the PCA model return unoriented normals (n and −n are the same answer). This module
//! picks the sign of each normal, either towards a known viewpoint (a single scan) or consistently over
//! the whole cloud, pointing outward.
//!
//! Consistent orientation decides relative signs over a symmetric kNN graph (after Hoppe et al. 1992,
//! with a different edge test and votes summed over patch boundaries). Plain propagation trusts
//! `n_i·n_j`, which fails in the two places CAD parts are full of:
//! - across a sharp edge the normals turn by ~90°, so `n_i·n_j ≈ 0` says nothing about the sign;
//! - across a thin plate the two sides are close, parallel and opposite, so `n_i·n_j ≈ −1` confidently
//!   says "same orientation, flip" — the wrong answer.
//!
//! The edge test used here looks at the offset `d = p_j − p_i` as well. For two points of a surface that
//! is locally symmetric about the bisector plane of `d` (a plane, a sphere, a cylinder, a symmetric
//! dihedral edge), reflecting `n_j` through that plane gives `n_i`: `n_i · R_d n_j = n_i·n_j − 2(n_i·d̂)(n_j·d̂)`
//! is +1 for consistently oriented normals. Parallel normals whose offset leaves the tangent plane mark
//! two sheets: where the sheets overlap (each point near the other's normal line: a plate's sides, a
//! slot's walls) the reflection test still holds; side by side (a plate's far side or a step's lower
//! tread) nothing local tells the two apart, so such edges carry no vote. Sharp points (when their
//! probabilities are known) hold unreliable normals and count for less.
//!
//! Signs are settled in two stages: nearly certain edges within one sheet join points into patches
//! (and each sharp point is seated on one face through its most certain edge to it), then patches merge
//! greedily by the sum of the votes of every edge between them, so that one misleading edge is outvoted
//! by the rest of a boundary.
//!
//! The view from outside (`exterior`: which side of each point a flood fill of an occupancy grid
//! reaches from the border) is one more node in that merge, so every part of the surface that can see
//! out takes its sign from it — which is what settles the bodies of an assembly, whose contact faces
//! are doubled sheets that no local test can read. Those contact faces are enclosed on both sides, and
//! are patched apart from the exposed faces around them, so that a face lying partly on another body
//! keeps the sign of its exposed part. Points on the cloud's convex hull see out too, where the grid
//! cannot tell. A component that sees no outside at all gets one global sign from its own hull points
//! (`orient_components_outward`), or failing that by the divergence theorem — for a closed surface
//! sampled evenly, `Σ (p_i − c)·n_i` is proportional to the enclosed volume and positive exactly when
//! the normals point outward.

use std::collections::BinaryHeap;

use rustc_hash::FxHashMap as HashMap;

use rayon::prelude::*;

use super::knn::{KnnIndex, NearestRows, all_nearest};
use super::{Point as Vec3, dot, gather, morton_order};

mod exterior;

/// Neighbours per point in the propagation graph.
const NEIGHBOURS: usize = 10;
/// Normals closer to parallel than this (|cos|) are treated as the same or two parallel sheets.
const PARALLEL_COS: f32 = 0.7;
/// Parallel neighbours whose offset leaves both tangent planes by more than this (|n·d̂|, on the side
/// that bends away from one curved sheet) are on two different sheets.
const SHEET_OFFSET: f32 = 0.12;
/// Two sheets overlap where each point is within 45° of the other's normal line.
const OVERLAP_COS: f32 = std::f32::consts::FRAC_1_SQRT_2;
/// Trust in an overlap edge, below an edge within one sheet.
const OVERLAP_WEIGHT: f32 = 0.6;
/// Confidence bands of the first stage, most certain first: edges at or above the last band join patches.
const PATCH_BANDS: [f32; 3] = [0.98, 0.95, 0.9];
/// Stage 1 joins this many ranges of the points in parallel, on clouds of at least `PARALLEL_STAGE1_MIN` points.
const STAGE1_RANGES: usize = 8;
const PARALLEL_STAGE1_MIN: usize = 1 << 16;
/// Weight of one point's view of the outside against one edge's vote, when patches merge.
const OUTSIDE_WEIGHT: f32 = 0.5;

#[inline]
fn sub(a: Vec3, b: Vec3) -> Vec3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

#[inline]
fn neg(a: &mut Vec3) {
    *a = [-a[0], -a[1], -a[2]];
}

/// Flips every normal to face `viewpoint` (the sensor origin of a scan).
pub fn orient_towards_viewpoint(points: &[Vec3], normals: &mut [Vec3], viewpoint: Vec3) {
    normals.par_iter_mut().zip(points.par_iter()).for_each(|(n, &p)| {
        if dot(*n, sub(viewpoint, p)) < 0.0 {
            neg(n);
        }
    });
}

/// Orients all normals consistently and outward, one outward test per connected component of the kNN graph.
/// `sharp_probability`, when known, marks points whose normals are unreliable (on sharp features); their edges
/// count for less.
pub fn orient_consistent(points: &[Vec3], normals: &mut [Vec3], sharp_probability: Option<&[f32]>) {
    orient_consistent_with(points, normals, sharp_probability, None);
}

/// [`orient_consistent`], reusing `known` neighbour lists (as [`all_nearest`] gives them) when they hold at
/// least the 10 nearest: the pca model hands over its own (k = 15), so the cloud is searched once.
pub fn orient_consistent_with(
    points: &[Vec3],
    normals: &mut [Vec3],
    sharp_probability: Option<&[f32]>,
    known: Option<NearestRows>,
) {
    assert_eq!(points.len(), normals.len(), "one normal per point");
    if let Some(s) = sharp_probability {
        assert_eq!(s.len(), points.len(), "one sharp probability per point");
    }
    if points.len() < 2 {
        return;
    }
    let t = std::time::Instant::now();
    // Work on a copy in Morton order: neighbours sit close in memory, which makes the kNN queries and
    // the propagation cache-friendly whatever order the cloud arrived in.
    let order = morton_order(points);
    let pts = gather(&order, points);
    let mut nrm = gather(&order, normals);
    let sharp = sharp_probability.map(|s| gather(&order, s));
    let k = NEIGHBOURS.min(points.len() - 1);
    let graph = match known {
        Some(known) if known.k >= k && known.rows.len() == known.k * points.len() => {
            NeighbourGraph::from_rows(&order, &known, k)
        }
        _ => NeighbourGraph::build(&pts, k),
    };
    let t_graph = t.elapsed();
    let exterior::Outside { views: outside, spacing } = exterior::outside_sides(&pts, &nrm, &graph.knn, graph.k);
    let t_outside = t.elapsed() - t_graph;
    let (components, settled) = propagate(&pts, &mut nrm, &graph, sharp.as_deref(), &outside);
    let t_propagate = t.elapsed() - t_graph - t_outside;
    orient_components_outward(&pts, &mut nrm, &components, settled, spacing.map(|s| exterior::HULL_BAND * s));
    for (&i, n) in order.iter().zip(nrm) {
        normals[i as usize] = n;
    }
    tracing::debug!(
        points = points.len(),
        graph_ms = t_graph.as_secs_f64() * 1e3,
        outside_ms = t_outside.as_secs_f64() * 1e3,
        sees_outside = outside.iter().filter(|s| s.outward().is_some()).count(),
        internal = outside.iter().filter(|&&s| s == exterior::View::Internal).count(),
        propagate_ms = t_propagate.as_secs_f64() * 1e3,
        total_ms = t.elapsed().as_secs_f64() * 1e3,
        "orient_consistent"
    );
}

/// The k-nearest-neighbour lists of every point; its undirected edges are the pairs where either point
/// is among the other's neighbours.
struct NeighbourGraph {
    k: usize,
    knn: Vec<u32>,
}

impl NeighbourGraph {
    fn build(points: &[Vec3], k: usize) -> Self {
        Self { k, knn: all_nearest(points, &KnnIndex::new(points), k).rows }
    }

    /// The first `k` of each `known` row, renumbered into `order` (position `i` holds point `order[i]`).
    fn from_rows(order: &[u32], known: &NearestRows, k: usize) -> Self {
        let mut rank = vec![0u32; order.len()];
        for (position, &i) in order.iter().enumerate() {
            rank[i as usize] = position as u32;
        }
        let mut knn = vec![0u32; order.len() * k];
        knn.par_chunks_mut(k).zip(order.par_iter()).for_each(|(row, &i)| {
            let from = &known.rows[i as usize * known.k..][..k];
            for (slot, &j) in row.iter_mut().zip(from) {
                *slot = rank[j as usize];
            }
        });
        Self { k, knn }
    }

    /// Where in the relation table the edge in `slot` of `i`'s list lives: the slot of whichever list owns it.
    fn relation_slot(&self, i: usize, slot: usize) -> Option<usize> {
        let j = self.neighbours(i)[slot] as usize;
        if self.owns(i, j) {
            return Some(i * self.k + slot);
        }
        let back = self.neighbours(j).iter().position(|&x| x as usize == i)?;
        Some(j * self.k + back)
    }

    fn neighbours(&self, i: usize) -> &[u32] {
        &self.knn[i * self.k..(i + 1) * self.k]
    }

    /// Whether the edge to `j`, listed by `i`, is `i`'s to visit: each undirected edge once, from the
    /// smaller index when both list each other.
    fn owns(&self, i: usize, j: usize) -> bool {
        j != i && (i < j || !self.neighbours(j).contains(&(i as u32)))
    }
}

/// How an oriented normal `ni` at `pi` constrains the sign of `nj` at `pj`: returns (+1 keep / −1 flip,
/// confidence in [0, 1]).
#[inline]
fn relation(pi: Vec3, ni: Vec3, pj: Vec3, nj: Vec3) -> (f32, f32) {
    let d = sub(pj, pi);
    let len = dot(d, d).sqrt();
    if len == 0.0 {
        let c = dot(ni, nj);
        return (c.signum(), c.abs());
    }
    let d = [d[0] / len, d[1] / len, d[2] / len];
    let (a, b, c) = (dot(ni, d), dot(nj, d), dot(ni, nj));
    let r = c - 2.0 * a * b;
    // `c·a·b` does not depend on the normals' signs. One smoothly curved sheet bends the normals towards
    // each other across d (a and b of opposite signs once oriented): c·a·b < 0. Two parallel sheets —
    // a thin plate's sides (opposite normals) or a step's treads (same way) — give c·a·b > 0.
    let two_sheets = c.abs() > PARALLEL_COS && c * a * b > SHEET_OFFSET * SHEET_OFFSET;
    let confidence = if two_sheets && a.abs().min(b.abs()) > OVERLAP_COS {
        // Each point lies within 45° of the other's normal line: the sheets overlap, as a thin plate's
        // sides or a slot's walls do, and consistent normals face away from (or towards) each other
        // — which is what the reflection test says here.
        OVERLAP_WEIGHT * r.abs().min(1.0)
    } else if two_sheets {
        // Side by side, a plate's far side and a step's lower tread read alike: no evidence either
        // way. Those sheets are joined through the rim or wall between them.
        0.0
    } else if c.abs() > PARALLEL_COS {
        r.abs().min(1.0)
    } else {
        // Across a sharp turn the reflection test holds for symmetric neighbourhoods only.
        0.5 * r.abs().min(1.0)
    };
    (r.signum(), confidence)
}

/// Union-find whose links carry a parity: whether a node's normal must be flipped relative to its
/// parent's for the two to be consistent.
struct ParityForest {
    parent: Vec<u32>,
    flip: Vec<bool>,
    size: Vec<u32>,
}

impl ParityForest {
    fn new(n: usize) -> Self {
        Self { parent: (0..n as u32).collect(), flip: vec![false; n], size: vec![1; n] }
    }

    fn whole(&mut self) -> ForestPart<'_> {
        ForestPart { start: 0, parent: &mut self.parent, flip: &mut self.flip, size: &mut self.size }
    }

    /// The forest cut at `bounds` (ascending, from 0 to the node count) into parts that can be worked on in
    /// parallel, as long as every link stays within one part.
    fn parts(&mut self, bounds: &[usize]) -> Vec<ForestPart<'_>> {
        let (mut parent, mut flip, mut size) = (&mut self.parent[..], &mut self.flip[..], &mut self.size[..]);
        bounds
            .windows(2)
            .map(|w| {
                let len = w[1] - w[0];
                let (p, rest_p) = std::mem::take(&mut parent).split_at_mut(len);
                let (f, rest_f) = std::mem::take(&mut flip).split_at_mut(len);
                let (s, rest_s) = std::mem::take(&mut size).split_at_mut(len);
                (parent, flip, size) = (rest_p, rest_f, rest_s);
                ForestPart { start: w[0], parent: p, flip: f, size: s }
            })
            .collect()
    }

    fn find(&mut self, i: usize) -> (usize, bool) {
        self.whole().find(i)
    }

    fn union(&mut self, i: usize, j: usize, flip: bool) {
        self.whole().union(i, j, flip)
    }
}

/// The nodes `start..start + parent.len()` of a [`ParityForest`], indexed as in the whole forest; links
/// from them lead only to nodes of the same part.
struct ForestPart<'a> {
    start: usize,
    parent: &'a mut [u32],
    flip: &'a mut [bool],
    size: &'a mut [u32],
}

impl ForestPart<'_> {
    fn contains(&self, i: usize) -> bool {
        i >= self.start && i - self.start < self.parent.len()
    }

    /// Root of `i` and whether `i` is flipped relative to it (with path compression).
    fn find(&mut self, i: usize) -> (usize, bool) {
        let s = self.start;
        let p = self.parent[i - s] as usize;
        if p == i {
            return (i, false);
        }
        if self.parent[p - s] as usize == p {
            return (p, self.flip[i - s]);
        }
        let (mut root, mut parity) = (i, false);
        while self.parent[root - s] as usize != root {
            parity ^= self.flip[root - s];
            root = self.parent[root - s] as usize;
        }
        // Second walk: point every node on the path at the root, with its own parity to the root.
        let (mut node, mut remaining) = (i, parity);
        while node != root {
            let next = self.parent[node - s] as usize;
            let own = self.flip[node - s];
            self.parent[node - s] = root as u32;
            self.flip[node - s] = remaining;
            remaining ^= own;
            node = next;
        }
        (root, parity)
    }

    /// Records that `i` and `j` are consistent when `j` is flipped relative to `i` iff `flip`; changes
    /// nothing when they are already in one set.
    fn union(&mut self, i: usize, j: usize, flip: bool) {
        let (fi, fj) = (self.find(i), self.find(j));
        self.join(fi, fj, flip);
    }

    /// [`union`](Self::union) from both points' `find` results; returns the updated `find` of the first.
    fn join(&mut self, (ri, pi): (usize, bool), (rj, pj): (usize, bool), flip: bool) -> (usize, bool) {
        if ri == rj {
            return (ri, pi);
        }
        let s = self.start;
        let link = pi ^ pj ^ flip;
        if self.size[ri - s] >= self.size[rj - s] {
            self.parent[rj - s] = ri as u32;
            self.flip[rj - s] = link;
            self.size[ri - s] += self.size[rj - s];
            (ri, pi)
        } else {
            self.parent[ri - s] = rj as u32;
            self.flip[ri - s] = link;
            self.size[rj - s] += self.size[ri - s];
            (rj, pi ^ link)
        }
    }
}

/// Signs the normals in two stages and returns each point's component, and the component whose sign the
/// view from outside settled (if any).
///
/// 1. Edges within one sheet that are nearly certain join points into patches ([`join_patches`]: Kruskal
///    order, in confidence bands), never an internal face's point to an exposed one; sharp points left
///    alone then join one face each ([`attach_sharp_points`]).
/// 2. Patches are then merged greedily, strongest first, by the *sum* of the signed confidences of
///    every edge between them, re-summed as patches grow. A single misleading edge — across a thin
///    plate's rim or a blade-like ridge where the normals are blurred — is outvoted by the many
///    edges of a long boundary, where plain propagation would follow whichever edge came first.
///    The outside is one more node in this merge: each patch's points that see it (`outside`, see
///    [`exterior`]) vote for the patch's sign, so a body of an assembly whose only contact with the rest
///    is a doubled internal face takes its sign from its exposed faces instead.
fn propagate(
    points: &[Vec3],
    normals: &mut [Vec3],
    graph: &NeighbourGraph,
    sharp: Option<&[f32]>,
    outside: &[exterior::View],
) -> (Vec<u32>, Option<u32>) {
    let n = points.len();
    let k = graph.k;
    let reliability = |i: usize| sharp.map_or(1.0, |s| 1.0 - 0.75 * s[i].clamp(0.0, 1.0));

    let relations = edge_relations(points, normals, graph, &reliability);

    // An internal face (enclosed on both sides: where two bodies touch, read as one sheet although it is
    // two coincident shells with opposite normals) is patched apart from the exposed faces around it, so a
    // face that is partly exposed keeps its own verdicts instead of taking the sign of the body it lies on.
    let internal: Vec<bool> = outside.par_iter().map(|&v| v == exterior::View::Internal).collect();
    let ranges = if n >= PARALLEL_STAGE1_MIN { STAGE1_RANGES } else { 1 };
    let mut forest = join_patches(graph, &relations, &internal, ranges);
    if sharp.is_some() {
        attach_sharp_points(&mut forest, graph, &relations, &reliability);
    }
    // Patch ids and each point's parity within its patch.
    let mut patch_of_root = vec![u32::MAX; n];
    let mut patch = vec![0u32; n];
    let mut parity = vec![false; n];
    let mut patches = 0u32;
    for i in 0..n {
        let (root, p) = forest.find(i);
        if patch_of_root[root] == u32::MAX {
            patch_of_root[root] = patches;
            patches += 1;
        }
        patch[i] = patch_of_root[root];
        parity[i] = p;
    }
    drop(forest);
    drop(patch_of_root);

    // Votes between patches: + means "consistent as the patches stand", − means "flip one". The last
    // node is the outside, whose frame is the final one: + means "keep the patch as it stands".
    let out = patches as usize;
    let mut votes: Vec<HashMap<u32, f32>> = vec![HashMap::default(); out + 1];
    let mut seen: Vec<Option<f32>> = vec![None; out];
    for i in 0..n {
        if let Some(outward) = outside[i].outward() {
            let keep = outward != parity[i];
            let w = OUTSIDE_WEIGHT * reliability(i);
            *seen[patch[i] as usize].get_or_insert(0.0) += if keep { w } else { -w };
        }
    }
    for (a, v) in seen.into_iter().enumerate().filter_map(|(a, v)| v.map(|v| (a, v))) {
        votes[a].insert(out as u32, v);
        votes[out].insert(a as u32, v);
    }
    // The edges between patches (a few of all) are found in parallel and summed in their original order.
    let crossing: Vec<(u32, u32, f32)> = relations
        .par_chunks(k)
        .zip(graph.knn.par_chunks(k))
        .enumerate()
        .flat_map_iter(|(i, (row, neighbours))| {
            let (patch, parity) = (&patch, &parity);
            row.iter().zip(neighbours).filter_map(move |(&r, &j)| {
                let j = j as usize;
                (!r.is_nan() && patch[i] != patch[j]).then(|| {
                    let agrees = r.is_sign_negative() == (parity[i] ^ parity[j]);
                    (patch[i], patch[j], if agrees { r.abs() } else { -r.abs() })
                })
            })
        })
        .collect();
    for (a, b, vote) in crossing {
        *votes[a as usize].entry(b).or_insert(0.0) += vote;
        *votes[b as usize].entry(a).or_insert(0.0) += vote;
    }
    drop(relations);

    tracing::debug!(
        patches,
        boundaries = votes.iter().map(HashMap::len).sum::<usize>() / 2,
        "orientation patches before merging"
    );
    let mut patch_forest = ParityForest::new(out + 1);
    // Boundaries strongest first: the initial ones in one sorted list, re-summed ones in a heap, taken in the
    // order one heap holding both would give (the heap stays small, and its pops were the merge's cost).
    let mut initial: Vec<(u32, u32, u32)> = votes
        .par_iter()
        .enumerate()
        .flat_map_iter(|(a, row)| {
            row.iter().filter(move |&(&b, _)| (a as u32) < b).map(move |(&b, &v)| (v.abs().to_bits(), a as u32, b))
        })
        .collect();
    initial.par_sort_unstable_by(|x, y| y.cmp(x));
    let mut initial = initial.into_iter().peekable();
    let mut heap: BinaryHeap<(u32, u32, u32)> = BinaryHeap::new();
    let mut alive = vec![true; out + 1];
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
        if v.abs().to_bits() != key {
            continue; // superseded by a re-summed vote
        }
        // Merge the patch with fewer neighbours into the other.
        let (keep, gone) = if votes[a].len() >= votes[b].len() { (a, b) } else { (b, a) };
        let flip = v < 0.0;
        patch_forest.union(keep, gone, flip);
        alive[gone] = false;
        let moved = std::mem::take(&mut votes[gone]);
        votes[keep].remove(&(gone as u32));
        for (c, w) in moved {
            let c = c as usize;
            if c == keep {
                continue;
            }
            let w = if flip { -w } else { w };
            votes[c].remove(&(gone as u32));
            let total = {
                let e = votes[keep].entry(c as u32).or_insert(0.0);
                *e += w;
                *e
            };
            votes[c].insert(keep as u32, total);
            heap.push((total.abs().to_bits(), keep.min(c) as u32, keep.max(c) as u32));
        }
    }

    // Each patch's final flip: its own relative to its root, and the root's to the outside when the
    // outside settled it.
    let (out_root, out_flip) = patch_forest.find(out);
    let seated: Vec<(u32, bool)> = (0..out)
        .map(|p| {
            let (root, flip) = patch_forest.find(p);
            (root as u32, flip ^ (root == out_root && out_flip))
        })
        .collect();
    let mut component = vec![0u32; n];
    (normals.par_iter_mut(), component.par_iter_mut(), patch.par_iter(), parity.par_iter()).into_par_iter().for_each(
        |(normal, component, &patch, &parity)| {
            let (root, flip) = seated[patch as usize];
            if parity ^ flip {
                neg(normal);
            }
            *component = root;
        },
    );
    let settled = (patch_forest.size[out_root] > 1).then_some(out_root as u32);
    (component, settled)
}

/// Every undirected edge's relation, once and in parallel, in the slot of the list that owns the edge: its
/// confidence scaled by the less reliable end, negative when the edge says "flip" (−0.0 included); NaN in
/// the other slots.
fn edge_relations(
    points: &[Vec3],
    normals: &[Vec3],
    graph: &NeighbourGraph,
    reliability: &(impl Fn(usize) -> f32 + Sync),
) -> Vec<f32> {
    let k = graph.k;
    let mut relations = vec![f32::NAN; points.len() * k];
    relations.par_chunks_mut(k).enumerate().for_each(|(i, row)| {
        for (slot, &j) in row.iter_mut().zip(graph.neighbours(i)) {
            let j = j as usize;
            if graph.owns(i, j) {
                let (sign, confidence) = relation(points[i], normals[i], points[j], normals[j]);
                let c = confidence * reliability(i).min(reliability(j));
                *slot = if sign < 0.0 { -c } else { c };
            }
        }
    });
    relations
}

/// Stage 1 of [`propagate`]: the nearly certain edges (`relations`, as `propagate` lays them out) join
/// points into patches, in band order, most certain first, never an `internal` point to one that is not.
/// The points (in Morton order) are cut into `ranges` ranges, each joined in parallel by the edges within
/// it; the few edges between ranges are joined after, band by band. (`ranges` is fixed by the cloud's size, so the
/// answer does not depend on the thread count.)
fn join_patches(graph: &NeighbourGraph, relations: &[f32], internal: &[bool], ranges: usize) -> ParityForest {
    let (n, k) = (internal.len(), graph.k);
    let in_band = |b: usize, r: f32| {
        let above = PATCH_BANDS[..b].last().copied().unwrap_or(f32::INFINITY);
        r.abs() >= PATCH_BANDS[b] && r.abs() < above // false for NaN
    };
    let mut forest = ParityForest::new(n);
    let bounds: Vec<usize> = (0..=ranges).map(|r| r * n / ranges).collect();
    let crossing: Vec<Vec<Vec<(u32, u32, bool)>>> = forest
        .parts(&bounds)
        .into_par_iter()
        .map(|mut part| {
            let mut crossing = vec![Vec::new(); PATCH_BANDS.len()];
            let range = part.start..part.start + part.parent.len();
            for (b, crossing) in crossing.iter_mut().enumerate() {
                for i in range.clone() {
                    let row = &relations[i * k..(i + 1) * k];
                    if !row.iter().any(|&r| in_band(b, r)) {
                        continue;
                    }
                    // Each point's root is found once per band and kept up to date across its own unions.
                    let mut found_i = part.find(i);
                    for (&r, &j) in row.iter().zip(graph.neighbours(i)) {
                        let j = j as usize;
                        if !in_band(b, r) || internal[i] != internal[j] {
                            continue;
                        }
                        if part.contains(j) {
                            let found_j = part.find(j);
                            found_i = part.join(found_i, found_j, r.is_sign_negative());
                        } else {
                            crossing.push((i as u32, j as u32, r.is_sign_negative()));
                        }
                    }
                }
            }
            crossing
        })
        .collect();
    for b in 0..PATCH_BANDS.len() {
        for &(i, j, flip) in crossing.iter().flat_map(|part| &part[b]) {
            forest.union(i as usize, j as usize, flip);
        }
    }
    forest
}

/// Stage 1b: a sharp point left alone by the bands joins the patch of one reliable neighbour, through its
/// most certain edge to that patch, when that edge undone of the down-weighting would have made the last band
/// and no other such edge into the patch disagrees. Sharp points are not joined to each other — chains of
/// blurred normals are what the down-weighting is for — but one certain edge to a face seats a point that
/// would otherwise enter the merge as a patch of its own (most of them, on a part full of sharp edges).
fn attach_sharp_points(
    forest: &mut ParityForest,
    graph: &NeighbourGraph,
    relations: &[f32],
    reliability: &impl Fn(usize) -> f32,
) {
    let k = graph.k;
    let last_band = PATCH_BANDS[PATCH_BANDS.len() - 1];
    let mut certain: Vec<(usize, bool)> = Vec::with_capacity(k);
    for i in 0..graph.knn.len() / k {
        if reliability(i) >= last_band || forest.parent[i] as usize != i || forest.size[i] != 1 {
            continue;
        }
        certain.clear();
        let mut best: Option<(f32, usize, bool)> = None;
        for (slot, &j) in graph.neighbours(i).iter().enumerate() {
            let j = j as usize;
            if reliability(j) < last_band {
                continue;
            }
            let Some(r) = graph.relation_slot(i, slot).map(|e| relations[e]).filter(|r| !r.is_nan()) else {
                continue;
            };
            let raw = r.abs() / reliability(i).min(reliability(j));
            let (root, parity) = forest.find(j);
            if raw < last_band || forest.size[root] < 2 {
                continue;
            }
            let flip = r.is_sign_negative() ^ parity; // i's parity relative to j's root
            certain.push((root, flip));
            if best.is_none_or(|(most, _, _)| raw > most) {
                best = Some((raw, root, flip));
            }
        }
        if let Some((_, root, flip)) = best {
            if certain.iter().all(|&(r, f)| r != root || f == flip) {
                forest.union(root, i, flip);
            }
        }
    }
}

/// Flips whole components, except the one already `settled` by the view from outside, so that their
/// normals point away from the component where it is outermost.
///
/// Along each of 26 directions, the points of a component within `band` of its extreme lie on its convex
/// hull, where an outward normal has a positive component along the direction: their `n·d` are summed over
/// all directions. This holds on thin plates, where the divergence theorem (`Σ (p − centroid)·n`,
/// proportional to the enclosed volume for a closed surface) is swamped by the few normals that PCA mixes
/// from both faces; the divergence sign is kept for components whose extremes say nothing (and when the
/// sampling distance, hence `band`, is unknown).
fn orient_components_outward(
    points: &[Vec3],
    normals: &mut [Vec3],
    component: &[u32],
    settled: Option<u32>,
    band: Option<f32>,
) {
    let count = component.iter().max().map_or(0, |&c| c as usize + 1);
    // The component the outside settled has its sign; only the others are looked at.
    let unsettled: Vec<(Vec3, Vec3, usize)> = points
        .iter()
        .zip(normals.iter())
        .zip(component)
        .filter(|(_, c)| Some(**c) != settled)
        .map(|((p, n), &c)| (*p, *n, c as usize))
        .collect();
    if unsettled.is_empty() {
        return;
    }
    let flux = divergence(&unsettled, count);
    let vote = band.map(|band| {
        let directions = exterior::hull_directions();
        let mut extreme = vec![f32::NEG_INFINITY; count * directions.len()];
        for &(p, _, c) in &unsettled {
            for (e, d) in extreme[c * directions.len()..][..directions.len()].iter_mut().zip(&directions) {
                *e = e.max(dot(p, *d));
            }
        }
        let mut vote = vec![0f64; count];
        for &(p, n, c) in &unsettled {
            for (e, d) in extreme[c * directions.len()..][..directions.len()].iter().zip(&directions) {
                if dot(p, *d) >= e - band {
                    vote[c] += dot(n, *d) as f64;
                }
            }
        }
        vote
    });
    for (n, &c) in normals.iter_mut().zip(component) {
        let c = c as usize;
        let v = vote.as_ref().map(|v| v[c]).filter(|&v| v != 0.0).unwrap_or(flux[c]);
        if v < 0.0 && Some(c as u32) != settled {
            neg(n);
        }
    }
}

/// Per component, `Σ (p − centroid)·n` over the `(point, normal, component)` triples.
fn divergence(points: &[(Vec3, Vec3, usize)], count: usize) -> Vec<f64> {
    let mut centroid = vec![[0f64; 4]; count];
    for &(p, _, c) in points {
        let acc = &mut centroid[c];
        for a in 0..3 {
            acc[a] += p[a] as f64;
        }
        acc[3] += 1.0;
    }
    let mut flux = vec![0f64; count];
    for &(p, n, c) in points {
        let m = centroid[c];
        let rel = [p[0] as f64 - m[0] / m[3], p[1] as f64 - m[1] / m[3], p[2] as f64 - m[2] / m[3]];
        flux[c] += rel[0] * n[0] as f64 + rel[1] * n[1] as f64 + rel[2] * n[2] as f64;
    }
    flux
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::cross;

    /// Deterministic xorshift, so shapes are the same on every run.
    struct Rng(u64);
    impl Rng {
        fn next(&mut self) -> f32 {
            self.0 ^= self.0 << 13;
            self.0 ^= self.0 >> 7;
            self.0 ^= self.0 << 17;
            (self.0 >> 40) as f32 / (1u64 << 24) as f32
        }
    }

    /// Points with outward normals on an axis-aligned box, `per_area` points per unit area, minus the
    /// points inside a vertical through hole of radius `hole` (if any), whose wall is added too.
    fn box_cloud(size: Vec3, per_area: f32, hole: Option<f32>, rng: &mut Rng) -> (Vec<Vec3>, Vec<Vec3>) {
        let (mut p, mut n) = (Vec::new(), Vec::new());
        for axis in 0..3 {
            let (u, v) = ((axis + 1) % 3, (axis + 2) % 3);
            let count = (size[u] * size[v] * per_area) as usize;
            for side in [-1.0f32, 1.0] {
                for _ in 0..count {
                    let mut q = [0.0; 3];
                    q[axis] = side * size[axis] / 2.0;
                    q[u] = (rng.next() - 0.5) * size[u];
                    q[v] = (rng.next() - 0.5) * size[v];
                    if let Some(r) = hole {
                        if axis != 0 && axis != 1 && q[0] * q[0] + q[1] * q[1] < r * r {
                            continue;
                        }
                    }
                    let mut m = [0.0; 3];
                    m[axis] = side;
                    p.push(q);
                    n.push(m);
                }
            }
        }
        if let Some(r) = hole {
            let count = (2.0 * std::f32::consts::PI * r * size[2] * per_area) as usize;
            for _ in 0..count {
                let t = rng.next() * 2.0 * std::f32::consts::PI;
                p.push([r * t.cos(), r * t.sin(), (rng.next() - 0.5) * size[2]]);
                n.push([-t.cos(), -t.sin(), 0.0]); // the wall of a hole faces its axis
            }
        }
        (p, n)
    }

    fn sphere_cloud(count: usize, rng: &mut Rng) -> (Vec<Vec3>, Vec<Vec3>) {
        let mut p = Vec::new();
        while p.len() < count {
            let q = [2.0 * rng.next() - 1.0, 2.0 * rng.next() - 1.0, 2.0 * rng.next() - 1.0];
            let l = dot(q, q).sqrt();
            if l > 0.1 && l <= 1.0 {
                p.push([q[0] / l, q[1] / l, q[2] / l]);
            }
        }
        let n = p.clone();
        (p, n)
    }

    fn torus_cloud(count: usize, major: f32, minor: f32, rng: &mut Rng) -> (Vec<Vec3>, Vec<Vec3>) {
        let (mut p, mut n) = (Vec::new(), Vec::new());
        let tau = 2.0 * std::f32::consts::PI;
        while p.len() < count {
            let (u, v) = (rng.next() * tau, rng.next() * tau);
            // Area element ∝ (major + minor·cos v): rejection-sample for even density.
            if rng.next() * (major + minor) > major + minor * v.cos() {
                continue;
            }
            let m = [v.cos() * u.cos(), v.cos() * u.sin(), v.sin()];
            p.push([(major + minor * v.cos()) * u.cos(), (major + minor * v.cos()) * u.sin(), minor * v.sin()]);
            n.push(m);
        }
        (p, n)
    }

    /// `normals` with each sign flipped at random, as an unoriented estimator returns them.
    fn scrambled(normals: &[Vec3], rng: &mut Rng) -> Vec<Vec3> {
        normals.iter().map(|&t| if rng.next() < 0.5 { [-t[0], -t[1], -t[2]] } else { t }).collect()
    }

    /// Scrambles the signs, orients, and returns the fraction of points whose normal points outward.
    fn outward_fraction(points: &[Vec3], truth: &[Vec3], rng: &mut Rng) -> f64 {
        let mut normals = scrambled(truth, rng);
        orient_consistent(points, &mut normals, None);
        let good = normals.iter().zip(truth).filter(|(n, t)| dot(**n, **t) > 0.0).count();
        good as f64 / points.len() as f64
    }

    #[test]
    fn sphere_points_outward() {
        let mut rng = Rng(1);
        let (p, n) = sphere_cloud(5000, &mut rng);
        assert!(outward_fraction(&p, &n, &mut rng) >= 0.999);
    }

    #[test]
    fn cube_points_outward_across_its_sharp_edges() {
        let mut rng = Rng(2);
        let (p, n) = box_cloud([1.0, 1.0, 1.0], 1500.0, None, &mut rng);
        assert!(outward_fraction(&p, &n, &mut rng) >= 0.995);
    }

    #[test]
    fn torus_points_outward() {
        let mut rng = Rng(3);
        let (p, n) = torus_cloud(8000, 1.0, 0.3, &mut rng);
        assert!(outward_fraction(&p, &n, &mut rng) >= 0.999);
    }

    #[test]
    fn cube_with_blurred_sharp_edges_points_outward() {
        // What a network returns at a sharp edge: normals bent towards the bisector of the two faces, and a
        // high sharp probability. Those points are seated through their edges to the faces.
        let mut rng = Rng(11);
        let (p, truth) = box_cloud([1.0, 1.0, 1.0], 1500.0, None, &mut rng);
        let band = 0.03;
        let on_edge = |q: Vec3| [0, 1, 2].map(|a| if q[a].abs() > 0.5 - band { q[a].signum() } else { 0.0 });
        let near_edge = |q: Vec3| on_edge(q).iter().filter(|&&s| s != 0.0).count() >= 2;
        let sharp: Vec<f32> = p.iter().map(|&q| if near_edge(q) { 0.9 + 0.1 * rng.next() } else { 0.0 }).collect();
        let blurred: Vec<Vec3> = p
            .iter()
            .zip(&truth)
            .map(|(&q, &t)| {
                if !near_edge(q) {
                    return t;
                }
                let b = on_edge(q);
                crate::geometry::normalize_or(b, b)
            })
            .collect();
        let mut normals = scrambled(&blurred, &mut rng);
        orient_consistent(&p, &mut normals, Some(&sharp));
        let good = normals.iter().zip(&truth).filter(|(n, t)| dot(**n, **t) > 0.0).count();
        let marked = sharp.iter().filter(|&&s| s > 0.0).count();
        assert!(marked > p.len() / 20, "{marked} sharp points");
        assert!(good as f64 >= 0.995 * p.len() as f64, "{good} of {}", p.len());
    }

    #[test]
    fn thin_plate_sides_point_away_from_each_other() {
        let mut rng = Rng(4);
        // 1500 points per unit area: mean spacing h ≈ 0.5/√1500 ≈ 0.013; thickness 0.02 < 2h.
        let (p, n) = box_cloud([1.0, 1.0, 0.02], 1500.0, None, &mut rng);
        assert!(outward_fraction(&p, &n, &mut rng) >= 0.995);
    }

    #[test]
    fn cube_with_a_through_hole_points_outward_and_into_the_hole() {
        let mut rng = Rng(5);
        let (p, n) = box_cloud([1.0, 1.0, 1.0], 1500.0, Some(0.25), &mut rng);
        assert!(outward_fraction(&p, &n, &mut rng) >= 0.995);
    }

    #[test]
    fn patches_joined_in_parallel_ranges_are_the_ones_joined_in_one() {
        // Exact normals on a box with a through hole: no edge within a face contradicts another, so the
        // order in which they are joined cannot change the patches or the parities within them.
        let mut rng = Rng(14);
        let (p, truth) = box_cloud([1.0, 1.0, 1.0], 3000.0, Some(0.25), &mut rng);
        let normals = scrambled(&truth, &mut rng);
        let graph = NeighbourGraph::build(&p, NEIGHBOURS);
        let relations = edge_relations(&p, &normals, &graph, &|_| 1.0);
        let internal = vec![false; p.len()];
        let mut one = join_patches(&graph, &relations, &internal, 1);
        let mut eight = join_patches(&graph, &relations, &internal, STAGE1_RANGES);
        let mut pairs = std::collections::HashMap::new();
        for i in 0..p.len() {
            let ((a, pa), (b, pb)) = (one.find(i), eight.find(i));
            // Each patch of one maps to one patch of the other, with one relative flip.
            assert_eq!(*pairs.entry(a).or_insert((b, pa ^ pb)), (b, pa ^ pb), "point {i}");
        }
        let patches = pairs.len();
        let distinct: std::collections::HashSet<_> = pairs.values().map(|&(b, _)| b).collect();
        assert_eq!(distinct.len(), patches);
        assert!(patches < p.len() / 100, "{patches} patches of {} points", p.len());
    }

    /// A box with a smaller box standing on its top face, each sampled whole: the smaller box's bottom
    /// face lies on the larger one's top face with the opposite normal (a contact face of an assembly),
    /// and its walls end on that face (T-junctions). Returns the cloud, the CAD normals and whether each
    /// point is exposed (not on the contact face, where no orientation can agree with both shells).
    fn stacked_boxes(rng: &mut Rng) -> (Vec<Vec3>, Vec<Vec3>, Vec<bool>) {
        let (mut p, mut n) = box_cloud([1.0, 1.0, 1.0], 1500.0, None, rng);
        let (q, m) = box_cloud([0.5, 0.5, 0.5], 1500.0, None, rng);
        p.extend(q.into_iter().map(|q| [q[0], q[1], q[2] + 0.75]));
        n.extend(m);
        let exposed =
            p.iter().map(|q| !((q[2] - 0.5).abs() < 1e-4 && q[0].abs() < 0.25 && q[1].abs() < 0.25)).collect();
        (p, n, exposed)
    }

    #[test]
    fn an_assembly_points_outward_where_its_bodies_touch() {
        let mut rng = Rng(8);
        let (p, truth, exposed) = stacked_boxes(&mut rng);
        let mut normals = scrambled(&truth, &mut rng);
        orient_consistent(&p, &mut normals, None);
        let scored: Vec<bool> = (0..p.len()).filter(|&i| exposed[i]).map(|i| dot(normals[i], truth[i]) > 0.0).collect();
        let good = scored.iter().filter(|&&g| g).count() as f64 / scored.len() as f64;
        assert!(good >= 0.995, "{good}");
    }

    #[test]
    fn a_face_lying_partly_on_another_body_keeps_its_own_sign() {
        // A block standing half over the edge of a plate, both sampled whole: the block's bottom face is one
        // flat sheet, coincident with the plate's top (opposite normals) where it lies on the plate and
        // exposed below where it overhangs. Patched together with the plate's top through the doubled half,
        // the overhang takes the plate's sign (upward); enclosed on both sides, the doubled half is patched
        // apart and the overhang keeps the sign its own view of the outside gives it (without that, none of
        // the overhang's points came out right).
        let mut rng = Rng(13);
        let (mut p, mut truth) = box_cloud([2.0, 2.0, 0.5], 1500.0, None, &mut rng);
        let (q, m) = box_cloud([1.0, 2.0, 0.4], 1500.0, None, &mut rng);
        p.extend(q.into_iter().map(|q| [q[0] + 1.0, q[1], q[2] + 0.45]));
        truth.extend(m);
        let on_contact_plane = |q: Vec3| (q[2] - 0.25).abs() < 1e-4 && q[0] > 0.5;
        let doubled = |q: Vec3| on_contact_plane(q) && q[0] < 1.0;
        let overhang = |q: Vec3| on_contact_plane(q) && q[0] > 1.0;
        let mut normals = scrambled(&truth, &mut rng);
        orient_consistent(&p, &mut normals, None);
        let share = |keep: &dyn Fn(Vec3) -> bool| {
            let scored: Vec<bool> =
                (0..p.len()).filter(|&i| keep(p[i])).map(|i| dot(normals[i], truth[i]) > 0.0).collect();
            scored.iter().filter(|&&g| g).count() as f64 / scored.len() as f64
        };
        let (under, exposed) = (share(&overhang), share(&|q| !doubled(q)));
        assert!(under >= 0.99, "overhang {under}");
        assert!(exposed >= 0.995, "exposed {exposed}");
    }

    /// Points with normal `normal` on the parallelogram `corner + a·u + b·v`, a, b ∈ [0, 1].
    fn rectangle(corner: Vec3, u: Vec3, v: Vec3, normal: Vec3, per_area: f32, rng: &mut Rng) -> Vec<(Vec3, Vec3)> {
        let c = cross(u, v);
        let count = (dot(c, c).sqrt() * per_area) as usize;
        (0..count)
            .map(|_| {
                let (a, b) = (rng.next(), rng.next());
                ([0, 1, 2].map(|x| corner[x] + a * u[x] + b * v[x]), normal)
            })
            .collect()
    }

    /// A 1 × 1 × `height` block with a 0.5 × 0.5 pocket milled from the top down to a floor `floor` thick,
    /// closed by a 0.1-thick lid lying on the block, each body sampled whole (1500 points per unit area).
    /// Returns the cloud, its CAD normals and the range of the pocket floor's points.
    fn covered_pocket(height: f32, floor: f32, rng: &mut Rng) -> (Vec<Vec3>, Vec<Vec3>, std::ops::Range<usize>) {
        let density = 1500.0;
        let (x, y, z) = ([1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]);
        let scale = |v: Vec3, s: f32| v.map(|c| c * s);
        let mut cloud = rectangle([-0.5, -0.5, 0.0], x, y, [0.0, 0.0, -1.0], density, rng);
        for (corner, u, n) in [
            ([-0.5, -0.5, 0.0], x, [0.0, -1.0, 0.0]),
            ([-0.5, 0.5, 0.0], x, [0.0, 1.0, 0.0]),
            ([-0.5, -0.5, 0.0], y, [-1.0, 0.0, 0.0]),
            ([0.5, -0.5, 0.0], y, [1.0, 0.0, 0.0]),
        ] {
            cloud.extend(rectangle(corner, u, scale(z, height), n, density, rng));
        }
        // The block's top face around the pocket, the pocket's walls (facing into it) and its floor.
        cloud.extend(
            rectangle([-0.5, -0.5, height], x, y, z, density, rng)
                .into_iter()
                .filter(|(p, _)| p[0].abs() > 0.25 || p[1].abs() > 0.25),
        );
        let depth = scale(z, height - floor);
        for (corner, u, n) in [
            ([-0.25, -0.25, floor], scale(x, 0.5), [0.0, 1.0, 0.0]),
            ([-0.25, 0.25, floor], scale(x, 0.5), [0.0, -1.0, 0.0]),
            ([-0.25, -0.25, floor], scale(y, 0.5), [1.0, 0.0, 0.0]),
            ([0.25, -0.25, floor], scale(y, 0.5), [-1.0, 0.0, 0.0]),
        ] {
            cloud.extend(rectangle(corner, u, depth, n, density, rng));
        }
        let pocket_floor = rectangle([-0.25, -0.25, floor], scale(x, 0.5), scale(y, 0.5), z, density, rng);
        let floor_points = cloud.len()..cloud.len() + pocket_floor.len();
        cloud.extend(pocket_floor);
        let (lid, lid_normals) = box_cloud([1.0, 1.0, 0.1], density, None, rng);
        cloud.extend(lid.into_iter().zip(lid_normals).map(|(p, n)| ([p[0], p[1], p[2] + height + 0.05], n)));
        let (p, n) = cloud.into_iter().unzip();
        (p, n, floor_points)
    }

    #[test]
    fn a_walk_that_crosses_a_thin_floor_gives_no_verdict() {
        // On a huge cloud the grid is coarser than the sampling (here: cells of about 3 sampling distances,
        // as on a 1M-point CAD part), and a pocket floor 1.5 cells thick is solid in the grid. The floor's
        // top faces a cavity that no flood fill reaches; a walk down from it crosses the floor to the
        // outside below, which must not be read as "the outside is down there".
        let mut rng = Rng(12);
        let (p, truth, floor) = covered_pocket(0.6, 0.12, &mut rng);
        let graph = NeighbourGraph::build(&p, NEIGHBOURS);
        let sides = exterior::outside_sides_in(&p, &truth, &graph.knn, graph.k, 4600).views;
        // With walks of a fixed 3 cells, 268 of the 375 floor points got the wrong verdict.
        let wrong_on_floor = floor.clone().filter(|&i| sides[i].outward() == Some(false)).count();
        assert_eq!(wrong_on_floor, 0, "of {} floor points", floor.len());
        assert!(sides.iter().all(|s| s.outward() != Some(false)), "a verdict pointed inside");
        let decided = sides.iter().filter(|s| s.outward() == Some(true)).count();
        assert!(decided as f64 > 0.2 * p.len() as f64, "{decided} of {}", p.len());
    }

    #[test]
    fn the_outer_faces_of_a_plate_too_thin_for_the_grid_see_out_along_the_hull() {
        // 0.01 thick at ~0.026 sampling: solid in the grid, which gives no verdict; the two big faces lie on
        // the cloud's hull along ±z and get one each, pointing away from the plate.
        let mut rng = Rng(15);
        let (p, truth) = box_cloud([1.0, 1.0, 0.01], 1500.0, None, &mut rng);
        let normals = scrambled(&truth, &mut rng);
        let graph = NeighbourGraph::build(&p, NEIGHBOURS);
        let sides = exterior::outside_sides(&p, &normals, &graph.knn, graph.k).views;
        let mut decided = 0;
        for ((side, n), t) in sides.iter().zip(&normals).zip(&truth) {
            if let Some(outward) = side.outward() {
                assert_eq!(outward, dot(*n, *t) > 0.0, "a verdict pointed inside");
                decided += 1;
            }
        }
        assert!(decided as f64 > 0.9 * p.len() as f64, "{decided} of {}", p.len());
    }

    #[test]
    fn a_thin_plate_whose_rim_normals_point_inward_keeps_its_faces_outward() {
        // PCA mixes both faces on a plate's rim; propagation can leave those normals pointing inward. Each
        // adds (p − c)·n ≈ −0.5 to the divergence sum, each face point +0.015: the sum says "flip them all".
        // The faces are outermost along ±z (the plate is thicker than the band), and their normals say "keep".
        let mut rng = Rng(16);
        let (p, truth) = box_cloud([1.0, 1.0, 0.03], 1500.0, None, &mut rng);
        let normals: Vec<Vec3> = truth.iter().map(|t| if t[2] == 0.0 { t.map(|c| -c) } else { *t }).collect();
        let component = vec![0; p.len()];
        let mut by_divergence = normals.clone();
        orient_components_outward(&p, &mut by_divergence, &component, None, None);
        assert_eq!(by_divergence[0], normals[0].map(|c| -c), "the divergence sum no longer misleads here");
        let mut by_hull = normals.clone();
        orient_components_outward(&p, &mut by_hull, &component, None, Some(exterior::HULL_BAND * 0.026));
        assert!(by_hull == normals);
    }

    #[test]
    fn only_the_outside_side_of_a_closed_surface_gets_a_verdict() {
        let mut rng = Rng(9);
        let (p, truth) = box_cloud([1.0, 0.6, 0.8], 1500.0, None, &mut rng);
        let flipped: Vec<bool> = (0..p.len()).map(|_| rng.next() < 0.5).collect();
        let normals: Vec<Vec3> =
            truth.iter().zip(&flipped).map(|(&t, &f)| if f { [-t[0], -t[1], -t[2]] } else { t }).collect();
        let graph = NeighbourGraph::build(&p, NEIGHBOURS);
        let sides = exterior::outside_sides(&p, &normals, &graph.knn, graph.k).views;
        let decided = sides.iter().filter(|s| s.outward().is_some()).count();
        assert!(decided as f64 >= 0.9 * p.len() as f64, "{decided} of {}", p.len());
        assert!(
            sides.iter().zip(&flipped).all(|(s, &f)| s.outward().is_none_or(|out| out != f)),
            "a verdict pointed inside"
        );

        // An open sheet has the outside on both sides: no verdict anywhere.
        let (p, normals) = box_cloud([1.0, 1.0, 0.0], 1500.0, None, &mut rng);
        let graph = NeighbourGraph::build(&p, NEIGHBOURS);
        assert!(exterior::outside_sides(&p, &normals, &graph.knn, graph.k).views.iter().all(|s| s.outward().is_none()));
    }

    #[test]
    fn reusing_known_neighbours_gives_the_same_answer() {
        let mut rng = Rng(10);
        let (p, truth) = box_cloud([1.0, 0.7, 0.4], 1500.0, Some(0.15), &mut rng);
        let input = scrambled(&truth, &mut rng);
        let (mut searched, mut reused) = (input.clone(), input);
        orient_consistent(&p, &mut searched, None);
        let known = all_nearest(&p, &KnnIndex::new(&p), 15);
        orient_consistent_with(&p, &mut reused, None, Some(known));
        assert!(searched == reused);
    }

    #[test]
    fn viewpoint_orientation_faces_the_sensor() {
        let mut rng = Rng(6);
        let (p, mut n) = box_cloud([1.0, 1.0, 0.0], 500.0, None, &mut rng);
        orient_towards_viewpoint(&p, &mut n, [0.3, -0.2, 5.0]);
        assert!(n.iter().all(|m| m[2] > 0.0));
        orient_towards_viewpoint(&p, &mut n, [0.0, 0.0, -5.0]);
        assert!(n.iter().all(|m| m[2] < 0.0));
    }

    #[test]
    fn orientation_never_changes_the_unoriented_direction() {
        // Property over many random clouds and normals: each output is ±its input, bit for bit.
        let mut rng = Rng(7);
        for case in 0..20 {
            let count = 2 + case * 37;
            let points: Vec<Vec3> = (0..count).map(|_| [rng.next(), rng.next(), rng.next() * 0.1]).collect();
            let input: Vec<Vec3> = (0..count)
                .map(|_| {
                    let v = [rng.next() - 0.5, rng.next() - 0.5, rng.next() - 0.5];
                    let l = dot(v, v).sqrt().max(1e-6);
                    [v[0] / l, v[1] / l, v[2] / l]
                })
                .collect();
            let sharp: Vec<f32> = (0..count).map(|_| rng.next()).collect();
            let mut out = input.clone();
            orient_consistent(&points, &mut out, Some(&sharp));
            for (o, i) in out.iter().zip(&input) {
                assert!(o == i || *o == [-i[0], -i[1], -i[2]], "{o:?} is not ±{i:?}");
            }
        }
    }

    #[test]
    fn tiny_clouds_do_not_panic() {
        let mut none: Vec<Vec3> = vec![];
        orient_consistent(&[], &mut none, None);
        let mut one = vec![[0.0, 0.0, 1.0]];
        orient_consistent(&[[0.0; 3]], &mut one, None);
        let mut same = vec![[0.0, 0.0, 1.0]; 3];
        orient_consistent(&[[0.0; 3]; 3], &mut same, None);
    }
}
