//! Consistent orientation of a cloud too large for memory, one chunk at a time (`geoattn predict` out of core).
//!
//! Each chunk is oriented as a whole cloud is, with a halo of its neighbours' points around its own, except for the
//! view from outside: a chunk's own grid would see the outside through every face where the chunk is cut from the
//! rest of the cloud, and call the inside of the solid outside there. The grid is built once for the whole cloud
//! instead — every chunk splats its own points into it ([`OutsideOfChunksBuilder::splat_chunk`]), then it is
//! filled — and every chunk's walks and hull test read that grid and the whole cloud's extremes. What is left
//! between chunks is the relative sign of components that no view settles, which the caller joins over the
//! halos ([`ChunkOrientation::component`] and [`ChunkOrientation::views`] are what it joins with).

use std::sync::atomic::AtomicU8;

use rayon::prelude::*;

use super::exterior::{self, Grid, Lattice, Outside};
use super::{Cancel, Cancelled, ComponentViews, NEIGHBOURS, Prepared, SharpLabels, Vec3};
use crate::geometry::knn::{KnnIndex, NearestRows};

/// The whole cloud's grid while the chunks splat into it.
pub struct OutsideOfChunksBuilder {
    lattice: Lattice,
    cells: Vec<AtomicU8>,
    spacing: f32,
    extremes: [f32; 26],
}

/// The whole cloud's view from outside, filled.
pub struct OutsideOfChunks {
    grid: Grid,
    spacing: f32,
    extremes: [f32; 26],
}

/// The 26 directions the hull test looks along; [`OutsideOfChunksBuilder::new`] takes the cloud's extreme `p·d`
/// along each.
pub fn hull_directions() -> [Vec3; 26] {
    exterior::hull_directions()
}

/// The distance from each of up to `samples` of the first `own` points to its farthest of the orientation's
/// neighbours, for [`spacing_of`].
pub fn reach_samples(points: &[Vec3], own: usize, samples: usize) -> Vec<f32> {
    if points.len() < 2 || own == 0 {
        return Vec::new();
    }
    let index = KnnIndex::new(points);
    let k = NEIGHBOURS.min(points.len() - 1);
    (0..own)
        .step_by(own.div_ceil(samples.max(1)).max(1))
        .collect::<Vec<_>>()
        .into_par_iter()
        .filter_map(|i| index.nearest(&points[i], k + 1).last().map(|&(_, d2)| d2.sqrt()))
        .collect()
}

/// The median sampling distance of a cloud, from the [`reach_samples`] of its chunks.
pub fn spacing_of(reach_samples: &[f32]) -> Option<f32> {
    exterior::sampling_distance(reach_samples, NEIGHBOURS)
}

impl OutsideOfChunksBuilder {
    /// A grid over the whole cloud's box `lo..hi`, for a cloud sampled `spacing` apart whose points reach
    /// `extremes` along the [`hull_directions`]; `None` where no finite grid covers it.
    pub fn new(lo: Vec3, hi: Vec3, spacing: f32, extremes: [f32; 26]) -> Option<Self> {
        let lattice = exterior::lattice_over(lo, hi, spacing, exterior::MAX_CELLS)?;
        let cells = exterior::empty_cells(&lattice);
        Some(Self { lattice, cells, spacing, extremes })
    }

    /// Splats the first `own` points of a chunk (the rest is its halo, for their neighbourhoods: other chunks' own
    /// points) with their unoriented `normals`, moved onto their local planes as orientation reads them. Returns the
    /// neighbour lists it found, for [`orient_chunk`] to orient the same points with (`None` for a chunk too small
    /// to splat).
    pub fn splat_chunk(
        &self,
        points: &[Vec3],
        normals: &[Vec3],
        own: usize,
        stop: &Cancel,
    ) -> Result<Option<NearestRows>, Cancelled> {
        if points.len() < 4 || own == 0 {
            return Ok(None);
        }
        let prepared = Prepared::new(points, normals, None, stop)?;
        let rows = prepared.graph.to_rows(&prepared.order);
        let reach = exterior::reach_of(&prepared.points, &prepared.graph.knn, prepared.graph.k);
        let mut kept = (Vec::with_capacity(own), Vec::with_capacity(own), Vec::with_capacity(own));
        for (position, &i) in prepared.order.iter().enumerate() {
            if (i as usize) < own {
                kept.0.push(prepared.points[position]);
                kept.1.push(prepared.normals[position]);
                kept.2.push(reach[position]);
            }
        }
        stop.check()?;
        let radius = exterior::splat_radius(&self.lattice, self.spacing);
        exterior::splat_into(&self.lattice, &self.cells, &kept.0, &kept.1, &kept.2, radius);
        Ok(Some(rows))
    }

    /// The grid with every chunk splatted: its pinholes closed and its outside filled.
    pub fn finish(self) -> OutsideOfChunks {
        let mut grid = Grid::of_cells(self.lattice, self.cells);
        grid.close_pinholes();
        grid.fill_outside();
        OutsideOfChunks { grid, spacing: self.spacing, extremes: self.extremes }
    }
}

/// One chunk's orientation: each point's confidence in its sign and its component (numbered within the chunk),
/// and each component's views of the outside over the chunk's own points.
#[derive(Debug, Clone)]
pub struct ChunkOrientation {
    pub confidence: Vec<f32>,
    pub component: Vec<u32>,
    pub views: Vec<ComponentViews>,
}

/// Orients a chunk's normals as [`orient_consistent`](super::orient_consistent) does a whole cloud's, reading the
/// whole cloud's view from outside. The first `own` points are the chunk's own, the rest its halo; all are
/// oriented (the halo's signs are what the caller joins the chunks by). `neighbours`: the lists
/// [`OutsideOfChunksBuilder::splat_chunk`] found for the same points, if kept.
pub fn orient_chunk(
    points: &[Vec3],
    normals: &mut [Vec3],
    sharp_probability: Option<SharpLabels>,
    own: usize,
    outside: &OutsideOfChunks,
    neighbours: Option<NearestRows>,
    stop: &Cancel,
) -> Result<ChunkOrientation, Cancelled> {
    assert_eq!(points.len(), normals.len(), "one normal per point");
    if points.len() < 2 {
        let views = vec![ComponentViews::default(); points.len()];
        return Ok(ChunkOrientation { confidence: vec![0.0; points.len()], component: vec![0; points.len()], views });
    }
    stop.check()?;
    let prepared = Prepared::new(points, normals, neighbours, stop)?;
    let reach = exterior::reach_of(&prepared.points, &prepared.graph.knn, prepared.graph.k);
    let mut views =
        exterior::walk_views(&outside.grid, &prepared.points, &prepared.normals, &reach, prepared.tolerance);
    exterior::add_hull_views(&outside.extremes, &prepared.points, &prepared.normals, outside.spacing, &mut views);
    drop(reach);
    stop.check()?;
    let outside_views = Outside { views, spacing: Some(outside.spacing) };
    let settled = prepared.settle(outside_views, sharp_probability, normals, Some(own), stop)?;
    Ok(ChunkOrientation {
        confidence: settled.confidence,
        component: settled.component,
        views: settled.views.expect("asked for"),
    })
}
