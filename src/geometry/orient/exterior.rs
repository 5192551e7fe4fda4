//! Which way each point sees the outside of the cloud.
//!
//! Propagation can only relate neighbours, so where the surface itself is ambiguous it has no way to
//! recover: a multi-body CAD assembly samples its contact faces twice (two coincident shells with opposite
//! normals that read as one sheet), and a wall that ends on another sheet (a T-junction, which no closed
//! manifold has) gets contradictory votes from the two sides of the junction. Both happen only inside the
//! solid, so a global look from outside settles them: splat every point as a small disc in its tangent
//! plane into a coarse occupancy grid, flood-fill the empty cells connected to the grid's border (the
//! outside), and walk a few cells along `±n` from each point. A point that reaches the outside on exactly
//! one side, and empty space enclosed by the surface on the other, gets a verdict; enclosed space on both
//! sides marks an internal face (the contact faces of an assembly); every other case (plates thinner
//! than a cell, open scans, surfaces whose holes let the fill leak inside) gets none. A wrong verdict
//! needs a leak into one body of an assembly and not into the body it touches (the contact face then
//! sees "outside" on the wrong side), or a walk that crosses a second sheet (a floor thinner than the
//! walk under a cavity that another body closes). Discs sized to the
//! local sampling distance and a pass that closes one-cell holes keep leaks rare, walks end at the
//! thickness of their own sheet, and the verdicts are votes in the patch merge, not final answers.
//!
//! Where the grid cannot tell — the fill leaked in through a gap of a random sampling, or a plate is too
//! thin to have an inside in the grid — the points outermost along one of 26 directions (on the cloud's
//! convex hull) still see the outside that way, and get that verdict.

use std::sync::atomic::{AtomicU8, Ordering};

use rayon::prelude::*;

use super::super::{Cancel, Cancelled, Point as Vec3, bounding_box, cross, dist2, dot, normalize_or};

/// Most cells in the grid (one byte each, 16 MiB): on a million-point cloud, about two sampling distances
/// a cell, so that plates a few sampling distances thick keep empty space inside (a coarser grid makes them
/// solid, and their contact faces get no view). On larger clouds cells grow beyond the sampling distance,
/// which closes only slots and cavities narrower than a few cells.
pub(super) const MAX_CELLS: usize = 1 << 24;
/// Empty border layers around the cloud's bounding box, so the outside is one connected region.
pub(super) const PAD: usize = 2;
/// Radius of each point's disc, in units of the distance to its k-th neighbour (about 1.8 sampling
/// distances at k = 10): random sampling leaves gaps of about that size.
const DISC_RADIUS: f32 = 1.0;

const EMPTY: u8 = 0;
const OCCUPIED: u8 = 1;
const OUTSIDE: u8 = 2;

/// Where the cells lie: `dims` cubes of side `cell` from `origin`, x fastest.
pub(super) struct Lattice {
    origin: Vec3,
    cell: f32,
    inv_cell: f32,
    dims: [usize; 3],
}

impl Lattice {
    fn index(&self, p: Vec3) -> Option<usize> {
        let mut at = [0usize; 3];
        for a in 0..3 {
            // Truncation is the floor here: anything below the origin is rejected first (and floorf
            // is a library call on baseline x86-64).
            let c = (p[a] - self.origin[a]) * self.inv_cell;
            if !(c >= 0.0 && c < self.dims[a] as f32) {
                return None;
            }
            at[a] = c as usize;
        }
        Some(at[0] + self.dims[0] * (at[1] + self.dims[1] * at[2]))
    }
}

pub(super) struct Grid {
    lattice: Lattice,
    state: Vec<u8>,
}

impl Grid {
    /// A grid of the discs of `points` ([`splat_into`]).
    fn splat(
        lattice: Lattice,
        points: &[Vec3],
        normals: &[Vec3],
        reach: &[f32],
        radius: impl Fn(f32) -> f32 + Sync,
    ) -> Self {
        let cells = empty_cells(&lattice);
        splat_into(&lattice, &cells, points, normals, reach, radius);
        Self::of_cells(lattice, cells)
    }

    /// The grid of splatted `cells`, its pinholes closed and its outside filled.
    pub(super) fn of_cells(lattice: Lattice, cells: Vec<AtomicU8>) -> Self {
        Self { lattice, state: cells.into_iter().map(AtomicU8::into_inner).collect() }
    }

    fn get(&self, p: Vec3) -> u8 {
        self.lattice.index(p).map_or(OUTSIDE, |i| self.state[i])
    }

    /// Marks as occupied every empty cell enclosed on both sides along two axes: a one-cell hole in a
    /// wall, left where random sampling thinned out. (A one-cell gap between two walls is enclosed along
    /// one axis only and stays open.)
    pub(super) fn close_pinholes(&mut self) {
        let [dx, dy, dz] = self.lattice.dims;
        let state = &self.state;
        let marked: Vec<bool> = state.par_chunks(dx).map(|row| row.contains(&OCCUPIED)).collect();
        let holes: Vec<usize> = (0..dy * dz)
            .into_par_iter()
            .flat_map_iter(|row| {
                let (y, z) = (row % dy, row / dy);
                // Which axes have a cell on both sides of this row's cells (x is checked per cell). A hole
                // needs walls along y or z, so rows without marked cells on both sides along one are skipped.
                let inner_y = y > 0 && y + 1 < dy && marked[row - 1] && marked[row + 1];
                let inner_z = z > 0 && z + 1 < dz && marked[row - dy] && marked[row + dy];
                let (first, end) = if inner_y || inner_z { (row * dx, (row + 1) * dx) } else { (0, 0) };
                let walled =
                    move |i: usize, stride: usize| state[i - stride] == OCCUPIED && state[i + stride] == OCCUPIED;
                (first..end).filter(move |&i| {
                    let x = i - first;
                    state[i] == EMPTY
                        && (x > 0 && x + 1 < dx && walled(i, 1)) as u8
                            + (inner_y && walled(i, dx)) as u8
                            + (inner_z && walled(i, dx * dy)) as u8
                            >= 2
                })
            })
            .collect();
        for i in holes {
            self.state[i] = OCCUPIED;
        }
    }

    /// Marks every empty cell connected to the border through empty cells (6-connectivity) as outside.
    /// A scanline fill: each seed grows into its whole empty run along x, then seeds the empty runs it
    /// touches in the four rows beside it, so cells are read in memory order.
    pub(super) fn fill_outside(&mut self) {
        let [dx, dy, dz] = self.lattice.dims;
        let state = &mut self.state;
        // The padded corner cell is empty and touches every border cell through the padding.
        let mut seeds = vec![0usize];
        while let Some(seed) = seeds.pop() {
            if state[seed] != EMPTY {
                continue;
            }
            let row = seed / dx;
            let (first, end) = (row * dx, (row + 1) * dx);
            let lo = (first..seed).rev().find(|&i| state[i] != EMPTY).map_or(first, |i| i + 1);
            let hi = (seed..end).find(|&i| state[i] != EMPTY).unwrap_or(end);
            state[lo..hi].fill(OUTSIDE);
            let (y, z) = (row % dy, row / dy);
            let beside = [
                (y > 0).then(|| lo - dx),
                (y + 1 < dy).then(|| lo + dx),
                (z > 0).then(|| lo - dx * dy),
                (z + 1 < dz).then(|| lo + dx * dy),
            ];
            for start in beside.into_iter().flatten() {
                let mut in_run = false;
                for (i, &cell) in state[start..start + (hi - lo)].iter().enumerate() {
                    let empty = cell == EMPTY;
                    if empty && !in_run {
                        seeds.push(start + i);
                    }
                    in_run = empty;
                }
            }
        }
    }

    /// What a walk of at most `steps` half cells from `p` along `dir` first reaches once it leaves
    /// occupied cells, if it does.
    fn probe(&self, p: Vec3, dir: Vec3, steps: usize) -> Option<u8> {
        let step = 0.5 * self.lattice.cell;
        (1..=steps).find_map(|s| {
            let t = step * s as f32;
            let state = self.get([p[0] + t * dir[0], p[1] + t * dir[1], p[2] + t * dir[2]]);
            (state != OCCUPIED).then_some(state)
        })
    }
}

/// The cells of `lattice`, all empty, to splat into from several threads (or chunks of a cloud) at once.
pub(super) fn empty_cells(lattice: &Lattice) -> Vec<AtomicU8> {
    (0..lattice.dims.iter().product()).map(|_| AtomicU8::new(EMPTY)).collect()
}

/// Marks the cells that each point's disc crosses: a disc of `radius(reach)` in the point's tangent plane,
/// sampled on a square lattice of step cell/√2 — the largest empty circle of that lattice is one cell wide, so
/// every cell whose cut by the disc holds such a circle is marked, and the overlap of neighbouring discs covers
/// the slivers. (Steps of half a cell cost twice the time for the same answers; whole-cell steps let the fill
/// leak through.)
pub(super) fn splat_into(
    lattice: &Lattice,
    cells: &[AtomicU8],
    points: &[Vec3],
    normals: &[Vec3],
    reach: &[f32],
    radius: impl Fn(f32) -> f32 + Sync,
) {
    let step = std::f32::consts::FRAC_1_SQRT_2 * lattice.cell;
    points.par_iter().zip(normals).zip(reach).for_each(|((&p, &nrm), &reach)| {
        let (u, v) = tangent_basis(nrm);
        let radius = radius(reach);
        let m = (radius / step) as i32;
        for a in -m..=m {
            for b in -m..=m {
                let (a, b) = (a as f32 * step, b as f32 * step);
                if a * a + b * b > radius * radius {
                    continue;
                }
                let q = [p[0] + a * u[0] + b * v[0], p[1] + a * u[1] + b * v[1], p[2] + a * u[2] + b * v[2]];
                if let Some(i) = lattice.index(q) {
                    cells[i].store(OCCUPIED, Ordering::Relaxed);
                }
            }
        }
    });
}

/// What the grid says about the two sides of one point.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum View {
    /// Nothing certain: an open sheet, a plate thinner than a cell, a walk that crossed another sheet.
    Unknown,
    /// The outside lies along the normal as given, space enclosed by the surface against it.
    Along,
    /// The outside lies against the normal as given.
    Against,
    /// Enclosed space on both sides: an internal face, as where two bodies of an assembly touch.
    Internal,
    /// The outside on both sides: an open sheet, or a plate whose two sides the grid (or the noise) merges into
    /// one. Nothing tells which side is outward here.
    Open,
}

impl View {
    /// Whether the normal as given points to the outside, when the grid says.
    pub(super) fn outward(self) -> Option<bool> {
        match self {
            View::Along => Some(true),
            View::Against => Some(false),
            View::Unknown | View::Internal | View::Open => None,
        }
    }
}

/// Which side of every point sees the outside, and the cloud's median sampling distance.
pub(super) struct Outside {
    pub(super) views: Vec<View>,
    pub(super) spacing: Option<f32>,
}

/// For every point, which of its sides sees the outside. `knn` holds `k` neighbours per point (for the
/// local sampling distance).
pub(super) fn outside_sides(
    points: &[Vec3],
    normals: &[Vec3],
    knn: &[u32],
    k: usize,
    tolerance: f32,
    stop: &Cancel,
) -> Result<Outside, Cancelled> {
    outside_sides_in(points, normals, knn, k, MAX_CELLS, tolerance, stop)
}

/// [`outside_sides`] on a grid of at most `max_cells` cells.
pub(super) fn outside_sides_in(
    points: &[Vec3],
    normals: &[Vec3],
    knn: &[u32],
    k: usize,
    max_cells: usize,
    tolerance: f32,
    stop: &Cancel,
) -> Result<Outside, Cancelled> {
    let n = points.len();
    let none = || Outside { views: vec![View::Unknown; n], spacing: None };
    if n < 4 || k == 0 {
        return Ok(none());
    }
    let reach = reach_of(points, knn, k);
    let Some(spacing) = sampling_distance(&reach, k) else {
        return Ok(none());
    };
    stop.check()?;
    let mut views = grid_views(points, normals, &reach, spacing, max_cells, tolerance);
    stop.check()?;
    add_hull_views(&hull_extremes(points), points, normals, spacing, &mut views);
    Ok(Outside { views, spacing: Some(spacing) })
}

/// Each point's distance to the farthest of its `k` neighbours in `knn`.
pub(super) fn reach_of(points: &[Vec3], knn: &[u32], k: usize) -> Vec<f32> {
    (0..points.len())
        .into_par_iter()
        .map(|i| {
            knn[i * k..(i + 1) * k].iter().map(|&j| dist2(points[j as usize], points[i])).fold(0.0f32, f32::max).sqrt()
        })
        .collect()
}

/// The median sampling distance of sheets whose points have their k-th neighbour at `reach`
/// (π·reach²·ρ = k), from a sample of the points; `None` when every point coincides with its neighbours.
pub(super) fn sampling_distance(reach: &[f32], k: usize) -> Option<f32> {
    let mut sample: Vec<f32> =
        reach.iter().step_by(reach.len().div_ceil(4096).max(1)).copied().filter(|r| *r > 0.0).collect();
    if sample.is_empty() {
        return None;
    }
    let mid = sample.len() / 2;
    Some(*sample.select_nth_unstable_by(mid, f32::total_cmp).1 * (std::f32::consts::PI / k as f32).sqrt())
}

/// How close to its extreme along a direction a point counts as outermost, in sampling distances: under
/// the thickness of any plate whose two sides the sampling can tell apart, so only the outer side counts.
pub(super) const HULL_BAND: f32 = 0.5;
/// A point on the hull votes only when its normal is within 60° of the direction (or its opposite).
const HULL_COS: f32 = 0.5;

/// Points that lie (within [`HULL_BAND`]) on the cloud's convex hull along one of 26 directions see the
/// outside that way, whatever the grid says: undecided ones get that verdict when their normal is close to
/// the direction. This holds when the fill leaked inside through a gap of the sampling (the grid then
/// decides almost nothing, and a few stray verdicts would settle the whole cloud) and on plates too thin for
/// the grid.
pub(super) fn add_hull_views(extreme: &[f32; 26], points: &[Vec3], normals: &[Vec3], spacing: f32, views: &mut [View]) {
    let directions = hull_directions();
    let band = HULL_BAND * spacing;
    views.par_iter_mut().zip(points).zip(normals).for_each(|((view, &p), &n)| {
        if !matches!(*view, View::Unknown | View::Open) {
            return;
        }
        let (mut along, mut against) = (false, false);
        for (&d, &e) in directions.iter().zip(extreme) {
            if dot(p, d) >= e - band {
                let c = dot(n, d) / dot(n, n).sqrt();
                along |= c > HULL_COS;
                against |= c < -HULL_COS;
            }
        }
        // Outermost both ways (a sheet with nothing on either side): no verdict.
        *view = match (along, against) {
            (true, false) => View::Along,
            (false, true) => View::Against,
            _ => *view,
        };
    });
}

/// The largest `p·d` over `points` along each of the 26 [`hull_directions`].
pub(super) fn hull_extremes(points: &[Vec3]) -> [f32; 26] {
    let directions = hull_directions();
    points
        .par_iter()
        .fold(
            || [f32::NEG_INFINITY; 26],
            |mut most, &p| {
                for (m, &d) in most.iter_mut().zip(&directions) {
                    *m = m.max(dot(p, d));
                }
                most
            },
        )
        .reduce(|| [f32::NEG_INFINITY; 26], |a, b| std::array::from_fn(|i| a[i].max(b[i])))
}

/// The 26 directions from a cube's centre to its faces, edges and corners, unit length.
pub(super) fn hull_directions() -> [Vec3; 26] {
    let mut directions = [[0.0; 3]; 26];
    let mut next = 0;
    for x in -1i8..=1 {
        for y in -1i8..=1 {
            for z in -1i8..=1 {
                if (x, y, z) != (0, 0, 0) {
                    let d = [x as f32, y as f32, z as f32];
                    let l = dot(d, d).sqrt();
                    directions[next] = d.map(|c| c / l);
                    next += 1;
                }
            }
        }
    }
    directions
}

/// The cell size and the cells per axis of the finest grid of at most `max_cells` cells, none finer than
/// `spacing`, that covers `extent` with [`PAD`] cells on every side; `None` if no finite cell does. Where the
/// cells bind, the cell is the least that fits, whatever the spacing: a cloud and any chunk of it that reads the
/// same box get the same lattice.
pub(super) fn grid_dims(extent: [f32; 3], spacing: f32, max_cells: usize) -> Option<(f32, [usize; 3])> {
    // In f64: a cloud a trillion spacings across (one stray point far out) has more cells per axis than a usize
    // counts, and the grid coarsens until the product fits.
    let dims = |cell: f32| extent.map(|e| (f64::from(e) / f64::from(cell)).floor() + (1 + 2 * PAD) as f64);
    let fits = |cell: f32| dims(cell).iter().product::<f64>() <= max_cells as f64;
    let found = |cell: f32| Some((cell, dims(cell).map(|d| d as usize)));
    if !(spacing > 0.0 && spacing.is_finite()) {
        return None;
    }
    if fits(spacing) {
        return found(spacing);
    }
    let (mut lo, mut hi) = (f64::from(spacing), 2.0 * f64::from(spacing));
    while !fits(hi as f32) {
        (lo, hi) = (hi, 2.0 * hi);
        if !(hi as f32).is_finite() {
            return None;
        }
    }
    for _ in 0..64 {
        let mid = 0.5 * (lo + hi);
        if fits(mid as f32) { hi = mid } else { lo = mid }
    }
    found(hi as f32)
}

/// The lattice of the finest grid of at most `max_cells` cells over the box `lo..hi` (and [`PAD`] cells around it)
/// for a cloud sampled `spacing` apart; `None` where no finite grid covers it.
pub(super) fn lattice_over(lo: Vec3, hi: Vec3, spacing: f32, max_cells: usize) -> Option<Lattice> {
    let extent = [hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]];
    if !extent.iter().all(|e| e.is_finite()) || !spacing.is_finite() {
        return None;
    }
    let (cell, dims) = grid_dims(extent, spacing, max_cells)?;
    let origin = [0, 1, 2].map(|a| lo[a] - PAD as f32 * cell);
    Some(Lattice { origin, cell, inv_cell: 1.0 / cell, dims })
}

/// A point's disc, wide enough to close the gaps between neighbouring samples.
fn disc_radius(cell: f32, reach: f32) -> f32 {
    (DISC_RADIUS * reach).clamp(0.75 * cell, 2.0 * cell)
}

/// The radius a point's disc is splatted with on `lattice`, for a cloud sampled `spacing` apart. The lattice
/// leaves up to half a step of each disc's rim unsampled. On a grid as fine as the sampling that opens leaks
/// through the gaps of random samplings, so the discs are splatted that much wider there; a coarser grid holds
/// several points per cell and needs no padding.
pub(super) fn splat_radius(lattice: &Lattice, spacing: f32) -> impl Fn(f32) -> f32 + Sync + use<> {
    let cell = lattice.cell;
    let pad = if cell > spacing { 0.0 } else { 0.5 * std::f32::consts::FRAC_1_SQRT_2 * cell };
    move |reach| disc_radius(cell, reach) + pad
}

/// The grid's verdicts alone; `reach` is each point's distance to its k-th neighbour.
fn grid_views(
    points: &[Vec3],
    normals: &[Vec3],
    reach: &[f32],
    spacing: f32,
    max_cells: usize,
    tolerance: f32,
) -> Vec<View> {
    let (lo, hi) = bounding_box(points);
    let Some(lattice) = lattice_over(lo, hi, spacing, max_cells) else {
        return vec![View::Unknown; points.len()];
    };
    let radius = splat_radius(&lattice, spacing);
    let mut grid = Grid::splat(lattice, points, normals, reach, radius);
    grid.close_pinholes();
    grid.fill_outside();
    walk_views(&grid, points, normals, reach, tolerance)
}

/// What walks from each point along `±n` through a filled `grid` reach.
pub(super) fn walk_views(grid: &Grid, points: &[Vec3], normals: &[Vec3], reach: &[f32], tolerance: f32) -> Vec<View> {
    let cell = grid.lattice.cell;
    // Each walk must leave the point's own sheet within the sheet's thickness in the grid: one cell, plus
    // half the disc radius (a disc tilted by 30°, as noisy normals are, rises that far). A walk that runs
    // on through occupied cells has crossed another sheet — a wall thinner than the walk, say, under a
    // cavity closed by another body — and what it reaches beyond says nothing about this point's side.
    points
        .par_iter()
        .zip(normals)
        .zip(reach)
        .map(|((&p, &nrm), &reach)| {
            // A noisy sheet is thicker in the grid by its noise: the walk leaves it within as much more.
            let steps = (disc_radius(cell, reach) / cell + 2.0 + 2.0 * tolerance / cell).ceil() as usize;
            match (grid.probe(p, nrm, steps), grid.probe(p, [-nrm[0], -nrm[1], -nrm[2]], steps)) {
                (Some(OUTSIDE), Some(EMPTY)) => View::Along,
                (Some(EMPTY), Some(OUTSIDE)) => View::Against,
                (Some(EMPTY), Some(EMPTY)) => View::Internal,
                (Some(OUTSIDE), Some(OUTSIDE)) => View::Open,
                _ => View::Unknown,
            }
        })
        .collect()
}

/// Two unit vectors spanning the plane orthogonal to `n` (any basis; `n` need not be unit), or zeros for a
/// zero or non-finite `n` (its disc is then the point alone).
fn tangent_basis(n: Vec3) -> (Vec3, Vec3) {
    let n = normalize_or(n, [0.0; 3]);
    if n == [0.0; 3] {
        return ([0.0; 3], [0.0; 3]);
    }
    let other = if n[0].abs() < 0.9 { [1.0, 0.0, 0.0] } else { [0.0, 1.0, 0.0] };
    let u = normalize_or(cross(n, other), [0.0; 3]);
    (u, cross(n, u))
}
