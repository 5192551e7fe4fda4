//! Splitting a cloud into patches of `patch_points` points, the unit the networks run on.
//!
//! A point costs one network evaluation per patch it is in, and a network errs on the points at its patch's
//! border, whose neighbourhood it sees truncated. The cover therefore gives every point one patch in which it
//! has context all around, and overlaps the patches no more than that takes:
//!
//! 1. The cloud is split into compact cells of at most `cell_fraction * patch_points` points, of nearly equal
//!    sizes (recursive bisection across the longest side of the bounding box).
//! 2. Each cell becomes one patch: its own points, plus the points outside it that lie nearest to it, up to
//!    `patch_points`: a band of context around the cell. Each point is predicted about `1 / cell_fraction`
//!    times, once from inside its own cell and the other times from a neighbouring cell's band.
//!
//! A cloud smaller than a patch becomes one patch of its own size: a network given fewer points than it was built
//! for answers better than one given repeats of them. Only a cloud below the smallest patch a network takes (its kNN
//! width) is padded, by repeating points.

use rayon::prelude::*;

use super::{Cancel, Cancelled, Point, dist2, dot, eigen::symmetric_eigen3, knn::KnnIndex};

#[derive(Debug, Clone, Copy)]
pub struct TilingParams {
    /// Points per patch (the model's `geoattn.patch_points`); a smaller cloud is one patch of its own size.
    pub patch_points: usize,
    /// The fewest points a patch may have (a network's kNN width): a smaller cloud is padded up to it.
    pub smallest_patch: usize,
    /// Cell size, as a fraction of a patch; the rest of the patch is the cell's context band.
    pub cell_fraction: f32,
    /// Largest cell, as a fraction of a patch: past it a cell is split (its band would get too thin).
    pub max_cell_fraction: f32,
}

/// The default share of a patch that is its own cell (see [`TilingParams::with_cell_fraction`]): past it the
/// validation parts lose accuracy, below it they gain none (bench/results/cell_fraction.md), and larger cells' bands
/// no longer hold every cell point's 8 nearest neighbours on the test clouds.
pub const DEFAULT_CELL_FRACTION: f32 = 0.78;
/// How much larger than `cell_fraction` a cell may grow before it is split.
const CELL_SLACK: f32 = 0.08;

impl TilingParams {
    pub fn new(patch_points: usize) -> Self {
        Self::with_cell_fraction(patch_points, DEFAULT_CELL_FRACTION)
    }

    /// Cells of `cell_fraction` of a patch: each point is predicted about `1 / cell_fraction` times, and the
    /// thinner band of a larger cell leaves its border points less context.
    pub fn with_cell_fraction(patch_points: usize, cell_fraction: f32) -> Self {
        let cell_fraction = cell_fraction.clamp(0.05, 1.0);
        Self {
            patch_points,
            smallest_patch: patch_points,
            cell_fraction,
            max_cell_fraction: (cell_fraction + CELL_SLACK).min(1.0),
        }
    }

    /// Lets a cloud smaller than a patch be one patch of its own size, down to `smallest` points (padded below).
    /// Without it every patch has exactly `patch_points` points.
    pub fn with_smallest_patch(self, smallest: usize) -> Self {
        Self { smallest_patch: smallest.clamp(1, self.patch_points), ..self }
    }

    /// Points of the one patch of a cloud of `m` ≤ `patch_points` points.
    fn whole_cloud_patch(&self, m: usize) -> usize {
        m.clamp(self.smallest_patch, self.patch_points)
    }

    pub fn cell_points(&self) -> usize {
        self.fraction(self.cell_fraction)
    }

    pub fn largest_cell(&self) -> usize {
        self.fraction(self.max_cell_fraction.max(self.cell_fraction))
    }

    fn fraction(&self, f: f32) -> usize {
        ((self.patch_points as f32 * f).ceil() as usize).clamp(1, self.patch_points)
    }
}

#[derive(Debug, Clone)]
pub struct Patch {
    /// Index of the centre point in the cloud: the cell point nearest the cell's centroid.
    pub centre: u32,
    /// Cloud indices, nearest to the centre first; the tiling's `patch_points` long.
    pub indices: Vec<u32>,
    /// Points of the patch's own cell (the rest is context). Every point is in exactly one cell.
    pub cell_len: usize,
    /// Entries of `indices` that are real; the rest repeat earlier points to pad a small cloud.
    pub real_len: usize,
    /// Distance from the centre to the farthest real point.
    pub radius: f32,
}

#[derive(Debug, Clone)]
pub struct Tiling {
    /// Points of every patch of this tiling: the parameters' `patch_points`, or a small cloud's own size.
    pub patch_points: usize,
    pub patches: Vec<Patch>,
}

impl Tiling {
    pub fn padded(&self) -> bool {
        self.patches.iter().any(|p| p.real_len < p.indices.len())
    }
}

impl Patch {
    /// The patch's coordinates, flattened `[patch_points * 3]`, ready for a tensor row: centred on their mean
    /// and scaled into the unit ball (in f64), as the networks normalise a patch themselves, so that no scale
    /// of the cloud reaches a network's f32 squares; its own normalisation of such a patch changes nothing.
    pub fn gather(&self, points: &[Point]) -> Vec<f32> {
        let n = self.indices.len().max(1) as f64;
        let mut c = [0.0f64; 3];
        for &i in &self.indices {
            for k in 0..3 {
                c[k] += points[i as usize][k] as f64 / n;
            }
        }
        let centred = |i: u32| -> [f64; 3] { std::array::from_fn(|k| points[i as usize][k] as f64 - c[k]) };
        let radius =
            self.indices.iter().map(|&i| centred(i).iter().map(|x| x * x).sum::<f64>().sqrt()).fold(0.0f64, f64::max);
        let scale = if radius > 0.0 && radius.is_finite() { 1.0 / radius } else { 1.0 };
        let mut out = Vec::with_capacity(self.indices.len() * 3);
        for &i in &self.indices {
            out.extend(centred(i).map(|x| (x * scale) as f32));
        }
        out
    }
}

/// Patches whose cells cover the first `seeds` points only: the others are context, which fills the
/// patches' bands (drawn from the whole cloud) but gets no cell, so that a cloud's new points can be tiled
/// in the context of old ones at the cost of the new. All of a cloud smaller than a patch is one patch.
/// Stops with [`Cancelled`] once `stop` is set (see [`tile_cancellable`]).
pub fn tile_around(
    points: &[Point],
    index: &KnnIndex,
    params: TilingParams,
    seeds: usize,
    stop: &Cancel,
) -> Result<Tiling, Cancelled> {
    let p = params.patch_points.max(1);
    let seeds = seeds.min(points.len());
    if seeds == points.len() || points.len() <= p {
        return tile_cancellable(points, index, params, stop);
    }
    if seeds == 0 {
        return Ok(Tiling { patch_points: p, patches: Vec::new() });
    }
    let own = &points[..seeds];
    let cells = compact_cells(own, &KnnIndex::new(own), params.cell_points(), params.largest_cell(), stop)?;
    Ok(Tiling { patch_points: p, patches: cell_patches(points, index, &cells, p, stop)? })
}

pub fn tile(points: &[Point], index: &KnnIndex, params: TilingParams) -> Tiling {
    tile_cancellable(points, index, params, &Cancel::never()).expect("never cancelled")
}

/// [`tile`], stopping with [`Cancelled`] once `stop` is set: checked between the rounds that place the cells
/// and once per patch.
pub fn tile_cancellable(
    points: &[Point],
    index: &KnnIndex,
    params: TilingParams,
    stop: &Cancel,
) -> Result<Tiling, Cancelled> {
    let p = params.patch_points.max(1);
    let m = points.len();
    if m == 0 {
        return Ok(Tiling { patch_points: p, patches: Vec::new() });
    }
    if m <= p {
        let size = params.whole_cloud_patch(m);
        return Ok(Tiling { patch_points: size, patches: vec![padded_patch(points, size)] });
    }
    let cells = compact_cells(points, index, params.cell_points(), params.largest_cell(), stop)?;
    Ok(Tiling { patch_points: p, patches: cell_patches(points, index, &cells, p, stop)? })
}

/// One patch per cell, in parallel; a patch's band search is the unit of work between two looks at `stop`.
fn cell_patches(
    points: &[Point],
    index: &KnnIndex,
    cells: &[Vec<u32>],
    p: usize,
    stop: &Cancel,
) -> Result<Vec<Patch>, Cancelled> {
    cells
        .par_iter()
        .map(|cell| {
            stop.check()?;
            Ok(cell_patch(points, index, cell, p))
        })
        .collect()
}

/// Sets of at least this many points are bisected on two threads.
const PARALLEL_SPLIT: usize = 1 << 14;
/// A Lloyd round sums the points in this many chunks of the cloud at once: fixed, so the sums do not depend on the
/// thread count, and few, as each holds a sum per centre.
const LLOYD_CHUNKS: usize = 32;
/// Rounds of Lloyd's algorithm that spread the cell centres evenly.
const LLOYD_ROUNDS: usize = 3;
/// Centres are seeded for cells this full on average, leaving room to keep the cells compact.
const CELL_FILL: f32 = 0.95;
/// Nearest centres a point may join when its nearest is full.
const CENTRE_CHOICES: usize = 8;
/// How much farther than its nearest centre a point's centre may be.
const NEAR_ENOUGH: f32 = 1.5;

/// Cells of at most `cell_points` points, compact and of nearly equal sizes. A balanced bisection gives equal
/// sizes, but its box cells can be thin slivers of a curved surface; the Voronoi cells of evenly spread centres
/// are compact but unequal. So: centres from the bisection, spread by Lloyd's algorithm; then each point, nearest
/// to its centre first, joins the nearest of its `CENTRE_CHOICES` centres, within `NEAR_ENOUGH` times the
/// distance to its nearest, that still has room (a capacity-bound Voronoi partition); a cell left larger than
/// `largest_cell` is bisected.
fn compact_cells(
    points: &[Point],
    index: &KnnIndex,
    cell_points: usize,
    largest_cell: usize,
    stop: &Cancel,
) -> Result<Vec<Vec<u32>>, Cancelled> {
    let all: Vec<u32> = (0..points.len() as u32).collect();
    let seeded = ((cell_points as f32 * CELL_FILL) as usize).max(1);
    let mut centres: Vec<usize> =
        balanced_cells(points, all, seeded).iter().map(|cell| most_central(points, cell)).collect();
    for _ in 0..LLOYD_ROUNDS {
        stop.check()?;
        let nearest = nearest_centres(points, &centre_index(points, &centres));
        let chunk = points.len().div_ceil(LLOYD_CHUNKS).max(1);
        let chunk_sums: Vec<Vec<([f64; 3], usize)>> = points
            .par_chunks(chunk)
            .zip(nearest.par_chunks(chunk))
            .map(|(points, nearest)| {
                let mut sums = vec![([0.0f64; 3], 0usize); centres.len()];
                for (q, &(c, _)) in points.iter().zip(nearest) {
                    let (sum, count) = &mut sums[c as usize];
                    for k in 0..3 {
                        sum[k] += q[k] as f64;
                    }
                    *count += 1;
                }
                sums
            })
            .collect();
        let mut sums = vec![([0.0f64; 3], 0usize); centres.len()];
        for chunk in chunk_sums {
            for ((sum, count), (s, c)) in sums.iter_mut().zip(chunk) {
                for k in 0..3 {
                    sum[k] += s[k];
                }
                *count += c;
            }
        }
        let mut moved: Vec<usize> = sums
            .into_iter()
            .filter(|&(_, count)| count > 0)
            .map(|(sum, count)| sum.map(|x| (x / count as f64) as f32))
            .filter_map(|c| index.nearest_one(&c).map(|(i, _)| i as usize))
            .collect();
        moved.sort_unstable();
        moved.dedup();
        centres = moved;
    }
    stop.check()?;
    let seed_index = centre_index(points, &centres);
    let nearest = nearest_centres(points, &seed_index);
    stop.check()?;
    let mut order: Vec<(f32, u32)> = nearest.par_iter().enumerate().map(|(i, &(_, d2))| (d2, i as u32)).collect();
    order.par_sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    let mut cells: Vec<Vec<u32>> = vec![Vec::new(); centres.len()];
    for (d2, i) in order {
        let first = nearest[i as usize].0;
        let has_room = |c: u32| cells[c as usize].len() < cell_points;
        // Most points join their nearest centre; only those it has no room for look at the next ones, and only
        // at centres about as near as the nearest: a farther one would make its cell straggle.
        let c = if has_room(first) {
            first
        } else {
            let q = points[i as usize];
            let near_enough = NEAR_ENOUGH * NEAR_ENOUGH * d2;
            seed_index
                .nearest(&q, CENTRE_CHOICES)
                .into_iter()
                .take_while(|&(_, d2)| d2 <= near_enough)
                .map(|(c, _)| c)
                .find(|&c| has_room(c))
                .unwrap_or(first)
        };
        cells[c as usize].push(i);
    }
    cells.retain(|c| !c.is_empty());
    Ok(cells.into_iter().flat_map(|cell| balanced_cells(points, cell, largest_cell)).collect())
}

/// The centre points' own index: its entries are indices into `centres`.
fn centre_index(points: &[Point], centres: &[usize]) -> KnnIndex {
    KnnIndex::new(&centres.iter().map(|&c| points[c]).collect::<Vec<Point>>())
}

/// The nearest centre of every point (an index into the centres of `centre_index`) and its squared distance.
fn nearest_centres(points: &[Point], centre_index: &KnnIndex) -> Vec<(u32, f32)> {
    points.par_iter().map(|q| centre_index.nearest_one(q).unwrap_or((0, 0.0))).collect()
}

/// The patch of one cell: the cell's points and the `p - cell.len()` other points nearest to the cell (by
/// distance to its nearest cell point), a band of context all around it.
fn cell_patch(points: &[Point], index: &KnnIndex, cell: &[u32], p: usize) -> Patch {
    let centre = most_central(points, cell);
    let c = points[centre];
    let mut members = cell.to_vec();
    members.sort_unstable();
    let cell_points: Vec<Point> = members.iter().map(|&i| points[i as usize]).collect();
    let cell_index = KnnIndex::new(&cell_points);
    let cell_radius = cell_points.iter().map(|&q| dist2(q, c)).fold(0.0f32, f32::max).sqrt();
    let wanted = p - members.len();
    // Candidates are the points within `reach` of the centre. A point beyond it is at least
    // reach - cell_radius from the cell: once the band is full and narrower than that, no point left out
    // could have joined it. Otherwise reach further.
    let mut reach = (cell_radius * 1.3).max(f32::MIN_POSITIVE);
    loop {
        let candidates = index.within(&c, reach * reach);
        let everything = candidates.len() >= points.len();
        // A band wider than reach - cell_radius is rejected below (unless nothing is left out), so the distance
        // to the cell is only looked for that far (a little further, against rounding); beyond, it is infinite.
        let limit = if everything { f32::INFINITY } else { (reach - cell_radius) * (1.0 + 1e-5) };
        let r2 = limit * limit;
        let to_cell = |q: &Point| {
            let nearest = if r2.is_finite() {
                cell_index.nearest_within(q, r2, 1).first().copied()
            } else {
                cell_index.nearest_one(q)
            };
            nearest.map_or(f32::INFINITY, |(_, d2)| d2)
        };
        let mut band: Vec<(u32, f32)> = candidates
            .into_iter()
            .filter(|(i, _)| members.binary_search(i).is_err())
            .map(|(i, _)| (i, to_cell(&points[i as usize])))
            .collect();
        if band.len() > wanted {
            band.select_nth_unstable_by(wanted, |a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
            band.truncate(wanted);
        }
        let width = band.iter().map(|&(_, d2)| d2).fold(0.0f32, f32::max).sqrt();
        if (band.len() == wanted && width <= reach - cell_radius) || everything || !reach.is_finite() {
            break patch_of(points, centre, &members, &band, cell.len(), p);
        }
        reach *= 1.5;
    }
}

/// The patch of a cell's `members` and its `band`, nearest to the centre first.
fn patch_of(points: &[Point], centre: usize, members: &[u32], band: &[(u32, f32)], cell_len: usize, p: usize) -> Patch {
    let c = points[centre];
    let mut entries: Vec<(u32, f32)> =
        members.iter().chain(band.iter().map(|(i, _)| i)).map(|&i| (i, dist2(points[i as usize], c))).collect();
    entries.sort_unstable_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
    let entries = centre_first(centre, entries);
    let radius = entries.last().map_or(0.0, |&(_, d2)| d2.sqrt());
    Patch {
        centre: centre as u32,
        indices: entries.into_iter().map(|(i, _)| i).collect(),
        cell_len,
        real_len: p,
        radius,
    }
}

/// Split `set` into cells of at most `cell_points` points and nearly equal sizes: a set of `s` points
/// needing `q = ceil(s / cell_points)` cells is cut across the longest side of its bounding box at rank
/// `s * floor(q / 2) / q`, and both sides are split again.
fn balanced_cells(points: &[Point], set: Vec<u32>, cell_points: usize) -> Vec<Vec<u32>> {
    let cell_points = cell_points.max(1);
    let q = set.len().div_ceil(cell_points);
    if q <= 1 {
        return vec![set];
    }
    let axis = principal_axis(points, &set);
    let mut keyed: Vec<(f32, u32)> = set.iter().map(|&i| (dot(points[i as usize], axis), i)).collect();
    let cut = keyed.len() * (q / 2) / q;
    keyed.select_nth_unstable_by(cut, |a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    let mut left: Vec<u32> = keyed.iter().map(|&(_, i)| i).collect();
    let right = left.split_off(cut);
    // The two halves are cut independently; the cells come out left half first, whichever thread cut them.
    let (mut cells, rest) = if set.len() >= PARALLEL_SPLIT {
        rayon::join(|| balanced_cells(points, left, cell_points), || balanced_cells(points, right, cell_points))
    } else {
        (balanced_cells(points, left, cell_points), balanced_cells(points, right, cell_points))
    };
    cells.extend(rest);
    cells
}

/// The direction of largest spread of `set` (its covariance's top eigenvector): cutting across it keeps the
/// pieces of a curved surface compact, where cutting across a bounding-box side can leave thin slivers.
fn principal_axis(points: &[Point], set: &[u32]) -> Point {
    let c = centroid_of(points, set.iter().copied()).unwrap_or([0.0; 3]);
    let mut cov = [[0.0f64; 3]; 3];
    for &i in set {
        let d: [f64; 3] = std::array::from_fn(|k| (points[i as usize][k] - c[k]) as f64);
        for a in 0..3 {
            for b in 0..3 {
                cov[a][b] += d[a] * d[b];
            }
        }
    }
    let eig = symmetric_eigen3(cov);
    eig.vectors[2].map(|x| x as f32)
}

/// The point of `cell` (not empty) nearest to the cell's centroid.
fn most_central(points: &[Point], cell: &[u32]) -> usize {
    let c = centroid_of(points, cell.iter().copied()).unwrap_or([0.0; 3]);
    cell.iter().map(|&i| i as usize).min_by(|&a, &b| dist2(points[a], c).total_cmp(&dist2(points[b], c))).unwrap_or(0)
}

/// With duplicates of the centre, other copies (all at distance 0) may rank before it; put it first, as the
/// patch's own description says.
fn centre_first(centre: usize, mut neighbours: Vec<(u32, f32)>) -> Vec<(u32, f32)> {
    match neighbours.iter().position(|&(i, _)| i as usize == centre) {
        Some(0) => {}
        Some(at) => neighbours.swap(0, at),
        None => {
            neighbours.pop();
            neighbours.insert(0, (centre as u32, 0.0));
        }
    }
    neighbours
}

fn centroid_of(points: &[Point], indices: impl Iterator<Item = u32>) -> Option<Point> {
    let (mut c, mut n) = ([0.0f64; 3], 0usize);
    for i in indices {
        for k in 0..3 {
            c[k] += points[i as usize][k] as f64;
        }
        n += 1;
    }
    (n > 0).then(|| c.map(|x| (x / n as f64) as f32))
}

/// One patch holding the whole (small) cloud, padded to `p` by cycling through the points. The centre is
/// the point nearest to the centroid.
fn padded_patch(points: &[Point], p: usize) -> Patch {
    let m = points.len();
    let mut c = [0.0f64; 3];
    for q in points {
        for k in 0..3 {
            c[k] += q[k] as f64 / m as f64;
        }
    }
    let c = c.map(|x| x as f32);
    let centre = (0..m).min_by(|&a, &b| dist2(points[a], c).total_cmp(&dist2(points[b], c))).unwrap_or(0);
    let mut order: Vec<u32> = (0..m as u32).collect();
    order.sort_by(|&a, &b| {
        dist2(points[a as usize], points[centre]).total_cmp(&dist2(points[b as usize], points[centre]))
    });
    let radius = dist2(points[*order.last().unwrap() as usize], points[centre]).sqrt();
    let indices = (0..p).map(|j| order[j % m]).collect();
    Patch { centre: centre as u32, indices, cell_len: m, real_len: m, radius }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::fibonacci_sphere as sphere;

    fn grid(n: usize) -> Vec<Point> {
        // A slightly wavy n x n sheet, irregular enough that the greedy cover is not trivial.
        let mut pts = Vec::new();
        for i in 0..n {
            for j in 0..n {
                let (x, y) = (i as f32 / n as f32, j as f32 / n as f32);
                pts.push([x, y, 0.05 * (7.0 * x).sin() * (5.0 * y).cos()]);
            }
        }
        // Shuffle deterministically so the walk order is not the grid order.
        let mut s = 7u64;
        for i in (1..pts.len()).rev() {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1);
            pts.swap(i, (s >> 33) as usize % (i + 1));
        }
        pts
    }

    /// Every point in exactly one cell; every patch `p` distinct points of which its cell comes first by
    /// membership; at most 1.5 evaluations per point; and each point's own patch holds its 8 nearest
    /// neighbours (the context its features are computed from).
    fn assert_cover(pts: &[Point], p: usize) -> Tiling {
        let index = KnnIndex::new(pts);
        let t = tile(pts, &index, TilingParams::new(p));
        assert!(!t.padded());
        let mut own: Vec<Option<usize>> = vec![None; pts.len()];
        let cell_total: usize = t.patches.iter().map(|q| q.cell_len).sum();
        assert_eq!(cell_total, pts.len(), "the cells partition the cloud");
        for patch in &t.patches {
            assert_eq!(patch.indices.len(), p, "each patch has exactly P points");
            assert_eq!(patch.indices[0], patch.centre, "the centre comes first");
            let mut uniq = patch.indices.clone();
            uniq.sort_unstable();
            uniq.dedup();
            assert_eq!(uniq.len(), p, "no point twice in an unpadded patch");
            assert!(patch.cell_len <= TilingParams::new(p).largest_cell());
        }
        // Recompute the partition to know each point's own patch.
        let params = TilingParams::new(p);
        let cells = compact_cells(pts, &index, params.cell_points(), params.largest_cell(), &Cancel::never()).unwrap();
        for (k, cell) in cells.iter().enumerate() {
            for &i in cell {
                assert!(own[i as usize].is_none(), "point {i} in two cells");
                own[i as usize] = Some(k);
            }
        }
        // A patch's band is the points outside its cell nearest to the cell: none left out is nearer than the
        // farthest taken (checked on every 16th patch against every point of the cloud).
        for (patch, cell) in t.patches.iter().zip(&cells).step_by(16) {
            let cell_points: Vec<Point> = cell.iter().map(|&i| pts[i as usize]).collect();
            let cell_index = KnnIndex::new(&cell_points);
            let to_cell = |i: u32| cell_index.nearest_one(&pts[i as usize]).unwrap().1;
            let band: Vec<u32> = patch.indices.iter().copied().filter(|i| !cell.contains(i)).collect();
            assert_eq!(band.len(), p - cell.len());
            let widest = band.iter().map(|&i| to_cell(i)).fold(0.0f32, f32::max);
            let nearest_left_out =
                (0..pts.len() as u32).filter(|i| !patch.indices.contains(i)).map(to_cell).fold(f32::INFINITY, f32::min);
            assert!(widest <= nearest_left_out, "band reaches {widest}, but a point at {nearest_left_out} is left out");
        }
        for (i, q) in pts.iter().enumerate() {
            let patch = &t.patches[own[i].expect("every point has a cell")];
            for (j, _) in index.nearest(q, 8) {
                assert!(patch.indices.contains(&j), "point {i}: neighbour {j} missing from its own patch");
            }
        }
        let evaluations = (t.patches.len() * p) as f32 / pts.len() as f32;
        assert!(evaluations <= 1.5, "{} patches: each point predicted {evaluations:.2} times", t.patches.len());
        t
    }

    #[test]
    fn every_point_has_one_patch_with_context_and_the_cover_is_lean() {
        assert_cover(&grid(200), 1024); // an open sheet: the cells at its rim have context on one side only
        assert_cover(&sphere(40_000), 1024); // closed
    }

    #[test]
    fn patches_reach_the_network_centred_in_the_unit_ball_at_any_scale() {
        for scale in [1e-20f32, 1.0, 1e20] {
            let pts: Vec<Point> = grid(40).into_iter().map(|q| q.map(|x| x * scale + 3.0 * scale)).collect();
            let index = KnnIndex::new(&pts);
            let t = tile(&pts, &index, TilingParams::new(128));
            for patch in &t.patches {
                let row = patch.gather(&pts);
                let mean: Vec<f64> =
                    (0..3).map(|k| row.iter().skip(k).step_by(3).map(|&x| x as f64).sum::<f64>() / 128.0).collect();
                let radius =
                    row.chunks_exact(3).map(|q| q.iter().map(|&x| x * x).sum::<f32>().sqrt()).fold(0.0, f32::max);
                assert!(row.iter().all(|x| x.is_finite()), "scale {scale}");
                assert!(mean.iter().all(|m| m.abs() < 1e-5), "scale {scale}: mean {mean:?}");
                assert!((radius - 1.0).abs() < 1e-5, "scale {scale}: radius {radius}");
            }
        }
    }

    #[test]
    fn tiling_around_seeds_gives_cells_to_the_seeds_only() {
        // The seeds are a strip of the sheet (x < 0.25), the rest lies beside it.
        let mut pts = grid(60);
        pts.sort_by(|a, b| a[0].total_cmp(&b[0]));
        let index = KnnIndex::new(&pts);
        let seeds = 900;
        let t = tile_around(&pts, &index, TilingParams::new(128), seeds, &Cancel::never()).unwrap();
        let mut cells = vec![0usize; pts.len()];
        for patch in &t.patches {
            assert_eq!(patch.indices.len(), 128);
            // A patch's cell is its points nearest the centre; count cell membership by the cell's own points.
            let members: Vec<u32> = patch.indices.iter().copied().filter(|&i| (i as usize) < seeds).collect();
            assert!(members.len() >= patch.cell_len, "a cell is made of seeds");
            for &i in &patch.indices {
                cells[i as usize] += 1;
            }
        }
        assert!(cells[..seeds].iter().all(|&c| c > 0), "every seed is in a patch");
        let all = tile(&pts, &index, TilingParams::new(128)).patches.len();
        assert!(t.patches.len() * 3 < all, "{} patches around 900 seeds, {all} for all 3600", t.patches.len());
        assert!(cells[seeds..].iter().any(|&c| c > 0), "the others are context");
    }

    #[test]
    fn small_cloud_padded_to_exact_size() {
        let pts: Vec<Point> = (0..37).map(|i| [i as f32, (i * i) as f32 * 0.01, 0.0]).collect();
        let index = KnnIndex::new(&pts);
        let t = tile(&pts, &index, TilingParams::new(100));
        assert_eq!(t.patches.len(), 1);
        let p = &t.patches[0];
        assert_eq!(p.indices.len(), 100);
        assert_eq!(p.real_len, 37);
        let mut real: Vec<u32> = p.indices[..37].to_vec();
        real.sort_unstable();
        assert_eq!(real, (0..37).collect::<Vec<_>>(), "the real part holds every point once");
        assert!(t.padded());
    }

    #[test]
    fn a_small_cloud_is_one_patch_of_its_own_size_down_to_the_smallest() {
        let pts: Vec<Point> = (0..300).map(|i| [i as f32, (i * i) as f32 * 0.01, (i % 7) as f32]).collect();
        let params = TilingParams::new(1000).with_smallest_patch(64);
        let t = tile(&pts, &KnnIndex::new(&pts), params);
        assert_eq!((t.patch_points, t.patches.len(), t.patches[0].indices.len()), (300, 1, 300));
        assert!(!t.padded(), "every point once, none repeated");
        let mut every: Vec<u32> = t.patches[0].indices.clone();
        every.sort_unstable();
        assert_eq!(every, (0..300).collect::<Vec<_>>());
        // Below the smallest patch the cloud is padded up to it, not to a whole patch.
        let t = tile(&pts[..40], &KnnIndex::new(&pts[..40]), params);
        assert_eq!((t.patch_points, t.patches[0].indices.len(), t.patches[0].real_len), (64, 64, 40));
        // A cloud larger than a patch is cut into patches of exactly patch_points.
        let big = grid(40);
        let t = tile(&big, &KnnIndex::new(&big), TilingParams::new(500).with_smallest_patch(64));
        assert!(t.patches.len() > 1 && t.patch_points == 500 && t.patches.iter().all(|p| p.indices.len() == 500));
    }

    #[test]
    fn cloud_of_exactly_p_points_is_one_patch() {
        let pts = grid(10);
        let index = KnnIndex::new(&pts);
        let t = tile(&pts, &index, TilingParams::new(100));
        assert_eq!(t.patches.len(), 1);
        assert_eq!(t.patches[0].real_len, 100);
    }

    #[test]
    fn duplicate_points_do_not_break_the_cover() {
        let mut pts = vec![[0.5f32, 0.5, 0.5]; 500];
        pts.extend(grid(20));
        let index = KnnIndex::new(&pts);
        let t = tile(&pts, &index, TilingParams::new(64));
        let mut covered = vec![false; pts.len()];
        for p in &t.patches {
            assert_eq!(p.indices.len(), 64);
            assert_eq!(p.indices[0], p.centre);
            for &i in &p.indices {
                covered[i as usize] = true;
            }
        }
        assert!(covered.iter().all(|&c| c));
    }
}
