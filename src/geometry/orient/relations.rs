//! The propagation graph and what each of its edges says about the relative sign of its two normals.

use rayon::prelude::*;

use super::super::knn::{KnnIndex, NearestRows, all_nearest_cancellable};
use super::{OVERLAP_COS, OVERLAP_WEIGHT, PARALLEL_COS, SHEET_OFFSET, Vec3, dot, sub};
use crate::cancel::{Cancel, Cancelled};

/// The k-nearest-neighbour lists of every point; its undirected edges are the pairs where either point
/// is among the other's neighbours.
pub(super) struct NeighbourGraph {
    pub(super) k: usize,
    pub(super) knn: Vec<u32>,
}

impl NeighbourGraph {
    pub(super) fn build(points: &[Vec3], k: usize, stop: &Cancel) -> Result<Self, Cancelled> {
        Ok(Self { k, knn: all_nearest_cancellable(points, &KnnIndex::new(points), k, stop)?.rows })
    }

    /// The first `k` of each `known` row, renumbered into `order` (position `i` holds point `order[i]`).
    pub(super) fn from_rows(order: &[u32], known: &NearestRows, k: usize) -> Self {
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

    /// The lists in the cloud's own numbering, as [`NeighbourGraph::from_rows`] takes them back: a caller that
    /// orients the same points again keeps them rather than searching again.
    pub(super) fn to_rows(&self, order: &[u32]) -> NearestRows {
        let k = self.k;
        let mut rows = vec![0u32; order.len() * k];
        let mut at = vec![0usize; order.len()];
        for (position, &i) in order.iter().enumerate() {
            at[i as usize] = position;
        }
        rows.par_chunks_mut(k.max(1)).zip(at.par_iter()).for_each(|(row, &position)| {
            for (slot, &j) in row.iter_mut().zip(self.neighbours(position)) {
                *slot = order[j as usize];
            }
        });
        NearestRows { rows, k }
    }

    /// Where in the relation table the edge in `slot` of `i`'s list lives: the slot of whichever list owns it.
    pub(super) fn relation_slot(&self, i: usize, slot: usize) -> Option<usize> {
        let j = self.neighbours(i)[slot] as usize;
        if self.owns(i, j) {
            return Some(i * self.k + slot);
        }
        let back = self.neighbours(j).iter().position(|&x| x as usize == i)?;
        Some(j * self.k + back)
    }

    pub(super) fn neighbours(&self, i: usize) -> &[u32] {
        &self.knn[i * self.k..(i + 1) * self.k]
    }

    /// Whether the edge to `j`, listed by `i`, is `i`'s to visit: each undirected edge once, from the
    /// smaller index when both list each other.
    fn owns(&self, i: usize, j: usize) -> bool {
        j != i && (i < j || !self.neighbours(j).contains(&(i as u32)))
    }
}

/// How an oriented normal `ni` at `pi` constrains the sign of `nj` at `pj`: returns (+1 keep / −1 flip,
/// confidence in [0, 1]). Offsets along the normals up to `tolerance` are noise (see [`super::noise`]).
#[inline]
fn relation(pi: Vec3, ni: Vec3, pj: Vec3, nj: Vec3, tolerance: f32) -> (f32, f32) {
    let d = sub(pj, pi);
    let len = dot(d, d).sqrt();
    if len == 0.0 {
        let c = dot(ni, nj);
        return (c.signum(), c.abs());
    }
    let d = [d[0] / len, d[1] / len, d[2] / len];
    let (a, b, c) = (dot(ni, d), dot(nj, d), dot(ni, nj));
    if c.abs() > PARALLEL_COS && (a * len).abs() <= tolerance && (b * len).abs() <= tolerance {
        // Parallel normals whose offset along them is within the noise: one sheet, and the reflection's terms in
        // a and b are noise (on a noisy scan they flip the test's sign at random).
        return (c.signum(), c.abs().min(1.0));
    }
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

/// Every undirected edge's relation, once and in parallel, in the slot of the list that owns the edge: its
/// confidence scaled by the less reliable end, negative when the edge says "flip" (−0.0 included); NaN in
/// the other slots.
pub(super) fn edge_relations(
    points: &[Vec3],
    normals: &[Vec3],
    graph: &NeighbourGraph,
    tolerance: f32,
    reliability: &(impl Fn(usize) -> f32 + Sync),
) -> Vec<f32> {
    let k = graph.k;
    let mut relations = vec![f32::NAN; points.len() * k];
    relations.par_chunks_mut(k).enumerate().for_each(|(i, row)| {
        for (slot, &j) in row.iter_mut().zip(graph.neighbours(i)) {
            let j = j as usize;
            if graph.owns(i, j) {
                let (sign, confidence) = relation(points[i], normals[i], points[j], normals[j], tolerance);
                let c = confidence * reliability(i).min(reliability(j));
                *slot = if sign < 0.0 { -c } else { c };
            }
        }
    });
    relations
}
