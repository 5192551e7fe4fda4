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

use rayon::prelude::*;

use super::knn::NearestRows;
use super::{Cancel, Cancelled, Point as Vec3, dot, gather, morton_order};

pub use chunked::{
    ChunkOrientation, OutsideOfChunks, OutsideOfChunksBuilder, hull_directions, orient_chunk, reach_samples, spacing_of,
};

mod chunked;
mod confidence;
mod exterior;
#[cfg(test)]
mod fixtures;
mod noise;
mod outward;
mod parity;
mod patch_merge;
mod patches;
mod propagate;
mod relations;
#[cfg(test)]
mod tests;

use outward::orient_components_outward;
use propagate::propagate;
use relations::NeighbourGraph;

/// Neighbours per point in the propagation graph.
pub const NEIGHBOURS: usize = 10;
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

/// Flips every normal to face `viewpoint` (the sensor origin of a scan). Returns each point's confidence in its
/// sign: `|cos|` of the angle between its normal and its line of sight, 0 where the line is tangent to the surface
/// (or the point sits at the viewpoint) and the side it faces is a guess.
pub fn orient_towards_viewpoint(points: &[Vec3], normals: &mut [Vec3], viewpoint: Vec3) -> Vec<f32> {
    orient_towards(points, normals, |_| viewpoint)
}

/// [`orient_towards_viewpoint`] with each point's own viewpoint: the sensor of the scan it came from.
pub fn orient_towards_sensors(points: &[Vec3], normals: &mut [Vec3], sensors: &crate::formats::Sensors) -> Vec<f32> {
    orient_towards(points, normals, |i| sensors.of(i))
}

fn orient_towards(points: &[Vec3], normals: &mut [Vec3], viewpoint_of: impl Fn(usize) -> Vec3 + Sync) -> Vec<f32> {
    normals
        .par_iter_mut()
        .zip(points.par_iter())
        .enumerate()
        .map(|(i, (n, &p))| {
            let sight = sub(viewpoint_of(i), p);
            let towards = dot(*n, sight);
            if towards < 0.0 {
                neg(n);
            }
            let length = (dot(sight, sight) * dot(*n, *n)).sqrt();
            if length > 0.0 { (towards.abs() / length).min(1.0) } else { 0.0 }
        })
        .collect()
}

/// Orients all normals consistently and outward, one outward test per connected component of the kNN graph.
/// `sharp_probability`, when known, marks points whose normals are unreliable (on sharp features); their edges
/// count for less.
///
/// Returns each point's confidence in its sign, in [0, 1]: the least of the weakest decision its sign rests on —
/// each merge of patches on the way to its component (how far the votes of the edges between the two sides
/// agree, shrunk where they are few; it belongs to the side the decision turns, or to the side that takes its
/// sign from the view from outside) and the component's own outward test — and of what the point's own
/// neighbourhood says (`confidence.rs`: a noisy sheet with the outside on both sides, neighbours on its sheet with
/// the other sign).
pub fn orient_consistent(points: &[Vec3], normals: &mut [Vec3], sharp_probability: Option<&[f32]>) -> Vec<f32> {
    orient_consistent_with(points, normals, sharp_probability.map(SharpLabels::same), None, &Cancel::never())
        .expect("never cancelled")
}

/// Each point's sharp probability, as orientation reads it: `clean` on a clean cloud, `noisy` on one it measures as
/// noisy. They differ where the labels come from a threshold on surface variation (pca's): noise lifts every
/// point's variation over a threshold that suits a clean part, so labels that mark the sharp points of a clean
/// cloud call all of a noisy one sharp, and leave orientation no edge it trusts.
#[derive(Clone, Copy, Debug)]
pub struct SharpLabels<'a> {
    pub clean: &'a [f32],
    pub noisy: &'a [f32],
}

impl<'a> SharpLabels<'a> {
    /// The same labels whatever the noise (a network's, trained on noisy clouds too).
    pub fn same(probability: &'a [f32]) -> Self {
        Self { clean: probability, noisy: probability }
    }
}

/// [`orient_consistent`], reusing `known` neighbour lists (as [`all_nearest`](super::knn::all_nearest) gives them) when they hold at
/// least the 10 nearest: the pca model hands over its own (k = 15), so the cloud is searched once. Stops with
/// [`Cancelled`] (the normals half-oriented) once `stop` is set, checked between the phases and within the
/// longer ones.
pub fn orient_consistent_with(
    points: &[Vec3],
    normals: &mut [Vec3],
    sharp_probability: Option<SharpLabels>,
    known: Option<NearestRows>,
    stop: &Cancel,
) -> Result<Vec<f32>, Cancelled> {
    assert_eq!(points.len(), normals.len(), "one normal per point");
    if let Some(s) = sharp_probability {
        assert!(s.clean.len() == points.len() && s.noisy.len() == points.len(), "one sharp probability per point");
    }
    if points.len() < 2 {
        // A lone point has nothing to be consistent with: its sign is the one it came with.
        return Ok(vec![0.0; points.len()]);
    }
    stop.check()?;
    let t = std::time::Instant::now();
    let prepared = Prepared::new(points, normals, known, stop)?;
    let t_graph = t.elapsed();
    stop.check()?;
    let outside = exterior::outside_sides(
        &prepared.points,
        &prepared.normals,
        &prepared.graph.knn,
        prepared.graph.k,
        prepared.tolerance,
        stop,
    )?;
    let t_outside = t.elapsed() - t_graph;
    let settled = prepared.settle(outside, sharp_probability, normals, None, stop)?;
    tracing::debug!(
        points = points.len(),
        graph_ms = t_graph.as_secs_f64() * 1e3,
        outside_ms = t_outside.as_secs_f64() * 1e3,
        total_ms = t.elapsed().as_secs_f64() * 1e3,
        "orient_consistent"
    );
    Ok(settled.confidence)
}

/// A cloud as the orientation reads it: a copy in Morton order (neighbours sit close in memory, which makes the kNN
/// queries and the propagation cache-friendly whatever order the cloud arrived in), its neighbour graph, and its
/// points moved onto their local planes with the noise they carry measured (every decision reads those).
struct Prepared {
    /// Position `i` of the copy holds point `order[i]` of the cloud.
    order: Vec<u32>,
    points: Vec<Vec3>,
    normals: Vec<Vec3>,
    graph: NeighbourGraph,
    tolerance: f32,
    band: f32,
}

/// What settling the signs gives besides the normals: each point's confidence and component (in the cloud's
/// order), and, where asked, each component's outside views.
struct Settled {
    confidence: Vec<f32>,
    component: Vec<u32>,
    views: Option<Vec<ComponentViews>>,
}

/// How many of a component's points see the outside on the side their normal now points to, and how many on the
/// other.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ComponentViews {
    pub outward: u64,
    pub inward: u64,
}

impl Prepared {
    fn new(points: &[Vec3], normals: &[Vec3], known: Option<NearestRows>, stop: &Cancel) -> Result<Self, Cancelled> {
        let order = morton_order(points);
        let pts = gather(&order, points);
        let nrm = gather(&order, normals);
        let k = NEIGHBOURS.min(points.len() - 1);
        let graph = match known {
            Some(known) if known.k >= k && known.rows.len() == known.k * points.len() => {
                NeighbourGraph::from_rows(&order, &known, k)
            }
            _ => NeighbourGraph::build(&pts, k, stop)?,
        };
        let noise::Denoised { points: pts, tolerance, band } = noise::denoise(pts, &nrm, &graph.knn, graph.k);
        Ok(Self { order, points: pts, normals: nrm, graph, tolerance, band })
    }

    /// Signs the normals given each point's view of the outside and writes them into `normals` (in the cloud's
    /// order). With `views_of: Some(own)`, counts each component's views over the cloud's first `own` points.
    fn settle(
        self,
        outside: exterior::Outside,
        sharp_probability: Option<SharpLabels>,
        normals: &mut [Vec3],
        views_of: Option<usize>,
        stop: &Cancel,
    ) -> Result<Settled, Cancelled> {
        let Prepared { order, points: pts, normals: mut nrm, graph, tolerance, band } = self;
        let exterior::Outside { views: outside, spacing } = outside;
        let sharp = sharp_probability.map(|s| gather(&order, if tolerance > 0.0 { s.noisy } else { s.clean }));
        let before = views_of.map(|_| nrm.clone());
        let propagated = propagate(&pts, &mut nrm, &graph, tolerance, sharp.as_deref(), &outside, stop)?;
        let (component, settled) = (&propagated.component, propagated.settled);
        let outward =
            orient_components_outward(&pts, &mut nrm, component, settled, spacing.map(|s| exterior::HULL_BAND * s));
        let views = before.zip(views_of).map(|(before, own)| {
            let mut views = vec![ComponentViews::default(); outward.len()];
            for (position, &i) in order.iter().enumerate() {
                let Some(along) = outside[position].outward() else { continue };
                if (i as usize) < own {
                    let kept = dot(before[position], nrm[position]) > 0.0;
                    let v = &mut views[component[position] as usize];
                    if along == kept { v.outward += 1 } else { v.inward += 1 }
                }
            }
            views
        });
        tracing::debug!(
            points = pts.len(),
            noise_band = band,
            tolerance,
            sees_outside = outside.iter().filter(|s| s.outward().is_some()).count(),
            internal = outside.iter().filter(|&&s| s == exterior::View::Internal).count(),
            open = outside.iter().filter(|&&s| s == exterior::View::Open).count(),
            "orientation settled"
        );
        let mut confidence = vec![0f32; pts.len()];
        let mut components = vec![0u32; pts.len()];
        for (((&i, n), &c), &relative) in order.iter().zip(nrm).zip(component).zip(&propagated.confidence) {
            normals[i as usize] = n;
            confidence[i as usize] = relative.min(outward[c as usize]);
            components[i as usize] = c;
        }
        Ok(Settled { confidence, component: components, views })
    }
}
