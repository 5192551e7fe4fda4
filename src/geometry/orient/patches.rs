//! Stage 1: nearly certain edges join points into patches of one sign.

use rayon::prelude::*;

use super::PATCH_BANDS;
use super::parity::ParityForest;
use super::relations::NeighbourGraph;

/// Stage 1 of [`propagate`]: the nearly certain edges (`relations`, as `propagate` lays them out) join
/// points into patches, in band order, most certain first, never an `internal` point to one that is not.
/// The points (in Morton order) are cut into `ranges` ranges, each joined in parallel by the edges within
/// it; the few edges between ranges are joined after, band by band. (`ranges` is fixed by the cloud's size, so the
/// answer does not depend on the thread count.)
pub(super) fn join_patches(
    graph: &NeighbourGraph,
    relations: &[f32],
    internal: &[bool],
    ranges: usize,
) -> ParityForest {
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
pub(super) fn attach_sharp_points(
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
