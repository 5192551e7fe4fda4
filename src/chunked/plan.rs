//! Where a cloud is cut into chunks: a histogram of the points over a grid of the cloud's box (one pass over the
//! file), then boxes of whole cells split at their median, along their longest side, until each holds — with the
//! halo its points' neighbourhoods reach into — at most the points one chunk may hold.

use crate::geometry::Point;

/// Cells of the histogram, at most: 8 MiB of counts, and as much again for each summed table.
pub const MAX_CELLS: usize = 1 << 21;

/// The points of a cloud counted over a grid of its bounding box.
pub struct Histogram {
    lo: Point,
    cell: f32,
    dims: [usize; 3],
    counts: Vec<u32>,
}

impl Histogram {
    /// An empty histogram of at most `max_cells` cubic cells over the box `lo..hi`.
    pub fn new(lo: Point, hi: Point, max_cells: usize) -> Self {
        let extent = [0, 1, 2].map(|a| f64::from(hi[a] - lo[a]).max(0.0));
        let volume: f64 = extent.iter().map(|e| e.max(f64::MIN_POSITIVE)).product();
        // The side that divides the box into about `max_cells` cubes, coarsened until the rounded-up counts fit
        // (a flat cloud has one cell across its thin side).
        let mut cell =
            (volume / max_cells as f64).cbrt().max(extent.iter().copied().fold(0.0, f64::max) / max_cells as f64);
        let dims = loop {
            let dims = extent.map(|e| ((e / cell).floor() as usize + 1).max(1));
            if dims.iter().product::<usize>() <= max_cells || !cell.is_finite() || cell == 0.0 {
                break dims;
            }
            cell *= 1.05;
        };
        let cell = if cell > 0.0 && cell.is_finite() { cell as f32 } else { 1.0 };
        Self { lo, cell, dims, counts: vec![0; dims.iter().product()] }
    }

    /// The cell of `p`, clamped into the grid.
    pub fn cell_of(&self, p: Point) -> [usize; 3] {
        [0, 1, 2].map(|a| {
            let c = (p[a] - self.lo[a]) / self.cell;
            if c > 0.0 { (c as usize).min(self.dims[a] - 1) } else { 0 }
        })
    }

    pub fn index(&self, c: [usize; 3]) -> usize {
        c[0] + self.dims[0] * (c[1] + self.dims[1] * c[2])
    }

    pub fn add(&mut self, points: &[Point]) {
        for &p in points {
            let i = self.index(self.cell_of(p));
            self.counts[i] = self.counts[i].saturating_add(1);
        }
    }

    pub fn dims(&self) -> [usize; 3] {
        self.dims
    }

    /// Where cell `c` starts.
    fn corner(&self, c: [usize; 3]) -> Point {
        [0, 1, 2].map(|a| self.lo[a] + c[a] as f32 * self.cell)
    }
}

/// Bins per axis of the pass that finds where a cloud's points lie.
const SPREAD_BINS: usize = 4096;
/// Share of the points left out on each side of each axis: strays far from the rest.
const STRAY_SHARE: f64 = 0.0005;

/// Where nearly all of a cloud's points lie along each axis, from a histogram of each axis over the box `lo..hi`:
/// a few strays kilometres out (a scan's reflections) would otherwise stretch the grid's cells until the whole
/// part fell in one of them, and its chunk could not be split.
pub struct Spread {
    lo: Point,
    hi: Point,
    bins: [Vec<u64>; 3],
}

impl Spread {
    pub fn new(lo: Point, hi: Point) -> Self {
        Self { lo, hi, bins: std::array::from_fn(|_| vec![0; SPREAD_BINS]) }
    }

    fn bin(&self, a: usize, c: f32) -> usize {
        let extent = self.hi[a] - self.lo[a];
        // A flat axis has one bin.
        if extent.partial_cmp(&0.0) != Some(std::cmp::Ordering::Greater) {
            return 0;
        }
        (((c - self.lo[a]) / extent * SPREAD_BINS as f32) as usize).min(SPREAD_BINS - 1)
    }

    pub fn add(&mut self, points: &[Point]) {
        for p in points {
            for (a, &c) in p.iter().enumerate() {
                let b = self.bin(a, c);
                self.bins[a][b] += 1;
            }
        }
    }

    /// The box that holds all but [`STRAY_SHARE`] of the points on each side of each axis, in whole bins.
    pub fn dense_box(&self) -> (Point, Point) {
        let mut lo = self.lo;
        let mut hi = self.hi;
        for a in 0..3 {
            let total: u64 = self.bins[a].iter().sum();
            let strays = (total as f64 * STRAY_SHARE) as u64;
            let width = (self.hi[a] - self.lo[a]) / SPREAD_BINS as f32;
            let (mut below, mut first) = (0, 0);
            while first + 1 < SPREAD_BINS && below + self.bins[a][first] <= strays {
                below += self.bins[a][first];
                first += 1;
            }
            let (mut above, mut last) = (0, SPREAD_BINS - 1);
            while last > first && above + self.bins[a][last] <= strays {
                above += self.bins[a][last];
                last -= 1;
            }
            lo[a] = self.lo[a] + first as f32 * width;
            hi[a] = (self.lo[a] + (last + 1) as f32 * width).min(self.hi[a]);
        }
        (lo, hi)
    }
}

/// A box of whole cells: `lo[a]..hi[a]` along each axis.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CellBox {
    pub lo: [usize; 3],
    pub hi: [usize; 3],
}

impl CellBox {
    fn contains(&self, c: [usize; 3]) -> bool {
        (0..3).all(|a| self.lo[a] <= c[a] && c[a] < self.hi[a])
    }
}

/// One chunk: the cells whose points it owns, and the box (in the cloud's coordinates) of the points it reads,
/// its own and its halo's.
#[derive(Debug, Clone, Copy)]
pub struct Chunk {
    pub cells: CellBox,
    /// Own points, as the histogram counts them.
    pub own: u64,
    /// The cells the halo reaches into, and the points they hold (an upper bound of the chunk's points).
    pub reach: CellBox,
    pub reach_points: u64,
    /// Points within this box (its own cells widened by the halo) are read with the chunk.
    pub read_lo: Point,
    pub read_hi: Point,
}

/// The chunks of a cloud, and for each histogram cell the chunks that read its points.
pub struct Plan {
    pub histogram: Histogram,
    pub chunks: Vec<Chunk>,
    /// `readers[first[c]..first[c + 1]]`: the chunks whose read box touches cell `c`, its owner first.
    first: Vec<u32>,
    readers: Vec<u32>,
}

/// Counts and occupied cells summed over boxes in constant time.
struct Summed {
    dims: [usize; 3],
    points: Vec<u64>,
    occupied: Vec<u32>,
}

impl Summed {
    fn new(h: &Histogram) -> Self {
        let [dx, dy, dz] = h.dims;
        let (sx, sy) = (dx + 1, dy + 1);
        let at = |x: usize, y: usize, z: usize| x + sx * (y + sy * z);
        let mut points = vec![0u64; sx * sy * (dz + 1)];
        let mut occupied = vec![0u32; points.len()];
        for z in 1..=dz {
            for y in 1..=dy {
                for x in 1..=dx {
                    let count = h.counts[h.index([x - 1, y - 1, z - 1])];
                    let inclusion = |t: &[u64]| {
                        t[at(x - 1, y, z)] + t[at(x, y - 1, z)] + t[at(x, y, z - 1)] + t[at(x - 1, y - 1, z - 1)]
                            - t[at(x - 1, y - 1, z)]
                            - t[at(x - 1, y, z - 1)]
                            - t[at(x, y - 1, z - 1)]
                    };
                    points[at(x, y, z)] = inclusion(&points) + u64::from(count);
                    let o = |t: &[u32]| {
                        i64::from(t[at(x - 1, y, z)])
                            + i64::from(t[at(x, y - 1, z)])
                            + i64::from(t[at(x, y, z - 1)])
                            + i64::from(t[at(x - 1, y - 1, z - 1)])
                            - i64::from(t[at(x - 1, y - 1, z)])
                            - i64::from(t[at(x - 1, y, z - 1)])
                            - i64::from(t[at(x, y - 1, z - 1)])
                    };
                    occupied[at(x, y, z)] = (o(&occupied) + i64::from(count > 0)) as u32;
                }
            }
        }
        Self { dims: h.dims, points, occupied }
    }

    fn sum<T: Copy + Into<i64>>(&self, t: &[T], b: CellBox) -> i64 {
        let (sx, sy) = (self.dims[0] + 1, self.dims[1] + 1);
        let v = |x: usize, y: usize, z: usize| t[x + sx * (y + sy * z)].into();
        let ([x0, y0, z0], [x1, y1, z1]) = (b.lo, b.hi);
        v(x1, y1, z1) - v(x0, y1, z1) - v(x1, y0, z1) - v(x1, y1, z0) + v(x0, y0, z1) + v(x0, y1, z0) + v(x1, y0, z0)
            - v(x0, y0, z0)
    }

    fn points(&self, b: CellBox) -> u64 {
        let (sx, sy) = (self.dims[0] + 1, self.dims[1] + 1);
        let v = |x: usize, y: usize, z: usize| self.points[x + sx * (y + sy * z)] as i128;
        let ([x0, y0, z0], [x1, y1, z1]) = (b.lo, b.hi);
        (v(x1, y1, z1) - v(x0, y1, z1) - v(x1, y0, z1) - v(x1, y1, z0) + v(x0, y0, z1) + v(x0, y1, z0) + v(x1, y0, z0)
            - v(x0, y0, z0)) as u64
    }

    fn occupied(&self, b: CellBox) -> u64 {
        self.sum(&self.occupied, b) as u64
    }
}

impl Plan {
    /// Chunks of at most `max_points` points each, halo included where the histogram can tell (a single cell
    /// holding more is one chunk all the same), with a halo of `halo_spacings` sampling distances around each.
    pub fn new(histogram: Histogram, max_points: u64, halo_spacings: f32) -> Self {
        let summed = Summed::new(&histogram);
        let whole = CellBox { lo: [0; 3], hi: histogram.dims };
        let mut chunks = Vec::new();
        let mut boxes = vec![whole];
        while let Some(b) = boxes.pop() {
            let own = summed.points(b);
            if own == 0 {
                continue;
            }
            let chunk = chunk_of(&histogram, &summed, b, own, halo_spacings);
            match (chunk.reach_points > max_points).then(|| split(&summed, b)).flatten() {
                Some((a, c)) => boxes.extend([c, a]),
                None => chunks.push(chunk),
            }
        }
        let (first, readers) = readers_of_cells(&histogram, &chunks);
        Self { histogram, chunks, first, readers }
    }

    /// The chunks that read point `p`, its owner first: `(owner, others)`.
    pub fn readers(&self, p: Point) -> (u32, &[u32]) {
        let c = self.histogram.index(self.histogram.cell_of(p));
        let list = &self.readers[self.first[c] as usize..self.first[c + 1] as usize];
        (list[0], &list[1..])
    }

    /// Whether chunk `id` reads `p` as part of its halo (`p` is owned by another chunk).
    pub fn in_halo(&self, id: u32, p: Point) -> bool {
        let chunk = &self.chunks[id as usize];
        (0..3).all(|a| chunk.read_lo[a] <= p[a] && p[a] <= chunk.read_hi[a])
    }
}

/// For each occupied cell, the chunks whose reach holds it (its owner first), as offsets into one list.
fn readers_of_cells(h: &Histogram, chunks: &[Chunk]) -> (Vec<u32>, Vec<u32>) {
    let each_cell = |f: &mut dyn FnMut(usize, u32)| {
        for (id, chunk) in chunks.iter().enumerate() {
            for z in chunk.reach.lo[2]..chunk.reach.hi[2] {
                for y in chunk.reach.lo[1]..chunk.reach.hi[1] {
                    for x in chunk.reach.lo[0]..chunk.reach.hi[0] {
                        let c = h.index([x, y, z]);
                        if h.counts[c] > 0 {
                            f(c, id as u32);
                        }
                    }
                }
            }
        }
    };
    let mut first = vec![0u32; h.counts.len() + 1];
    each_cell(&mut |c, _| first[c + 1] += 1);
    for c in 0..h.counts.len() {
        first[c + 1] += first[c];
    }
    let mut readers = vec![0u32; first[h.counts.len()] as usize];
    let mut next: Vec<u32> = first[..h.counts.len()].to_vec();
    each_cell(&mut |c, id| {
        readers[next[c] as usize] = id;
        next[c] += 1;
    });
    drop(next);
    for c in 0..h.counts.len() {
        let list = &mut readers[first[c] as usize..first[c + 1] as usize];
        let cell = [c % h.dims[0], c / h.dims[0] % h.dims[1], c / (h.dims[0] * h.dims[1])];
        if let Some(owner) = list.iter().position(|&id| chunks[id as usize].cells.contains(cell)) {
            list.swap(0, owner);
        }
    }
    (first, readers)
}

/// The chunk of the cells `b` holding `own` points, with its halo.
fn chunk_of(h: &Histogram, summed: &Summed, b: CellBox, own: u64, halo_spacings: f32) -> Chunk {
    // A surface crossing a cell covers about a cell's face of it: own points over occupied cells gives the
    // points per cell face, hence the sampling distance.
    let occupied = summed.occupied(b).max(1);
    let spacing = h.cell / ((own as f32 / occupied as f32).max(1.0)).sqrt();
    let halo = halo_spacings * spacing;
    let cells_out = (halo / h.cell).ceil() as usize;
    let reach = CellBox {
        lo: b.lo.map(|c| c.saturating_sub(cells_out)),
        hi: [0, 1, 2].map(|a| (b.hi[a] + cells_out).min(h.dims[a])),
    };
    let (lo, hi) = (h.corner(b.lo), h.corner(b.hi));
    // The grid's border cells hold every point beyond them too (the histogram's box leaves out the far strays):
    // a chunk at the border reads all that way.
    let read_lo = [0, 1, 2].map(|a| if b.lo[a] == 0 { f32::NEG_INFINITY } else { lo[a] - halo });
    let read_hi = [0, 1, 2].map(|a| if b.hi[a] == h.dims[a] { f32::INFINITY } else { hi[a] + halo });
    Chunk { cells: b, own, reach, reach_points: summed.points(reach), read_lo, read_hi }
}

/// `b` cut in two across its longest side (in cells, among the sides more than a cell long) where half of its
/// points lie on each side; `None` for a box of one cell.
fn split(summed: &Summed, b: CellBox) -> Option<(CellBox, CellBox)> {
    let axis = (0..3).filter(|&a| b.hi[a] - b.lo[a] > 1).max_by_key(|&a| b.hi[a] - b.lo[a])?;
    let total = summed.points(b);
    let below = |at: usize| {
        let mut lower = b;
        lower.hi[axis] = at;
        summed.points(lower)
    };
    // The first cut at or past the median, kept off both ends so that each side has a slab of cells.
    let (mut lo, mut hi) = (b.lo[axis] + 1, b.hi[axis] - 1);
    while lo < hi {
        let mid = (lo + hi) / 2;
        if below(mid) * 2 >= total { hi = mid } else { lo = mid + 1 }
    }
    let (mut lower, mut upper) = (b, b);
    lower.hi[axis] = lo;
    upper.lo[axis] = lo;
    Some((lower, upper))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plane(n: usize) -> Vec<Point> {
        let side = (n as f32).sqrt() as usize;
        (0..side * side).map(|i| [(i % side) as f32, (i / side) as f32, 0.0]).collect()
    }

    #[test]
    fn chunks_cover_every_point_once_and_hold_at_most_what_they_may() {
        let points = plane(250_000);
        let mut h = Histogram::new([0.0; 3], [499.0, 499.0, 0.0], 4096);
        h.add(&points);
        let plan = Plan::new(h, 40_000, 4.0);
        assert!(plan.chunks.len() >= 7, "{} chunks", plan.chunks.len());
        let mut own = vec![0u64; plan.chunks.len()];
        let mut read = vec![0u64; plan.chunks.len()];
        for &p in &points {
            let (owner, others) = plan.readers(p);
            own[owner as usize] += 1;
            read[owner as usize] += 1;
            for &c in others {
                read[c as usize] += plan.in_halo(c, p) as u64;
            }
        }
        assert_eq!(own.iter().sum::<u64>(), points.len() as u64);
        for (i, chunk) in plan.chunks.iter().enumerate() {
            assert_eq!(chunk.own, own[i]);
            assert!(read[i] <= chunk.reach_points && read[i] <= 40_000, "chunk {i}: {} read", read[i]);
            // Four sampling distances of halo on every cut side.
            assert!(read[i] > own[i], "chunk {i} has a halo");
        }
    }

    #[test]
    fn a_few_far_strays_do_not_stretch_the_cells_over_the_part() {
        let mut points = plane(250_000);
        points.extend([[1e6, 0.0, 0.0], [-1e6, 3e5, 0.0], [0.0, 0.0, 5e5]]);
        let (lo, hi) = ([-1e6, 0.0, 0.0], [1e6, 3e5, 5e5]);
        let mut spread = Spread::new(lo, hi);
        spread.add(&points);
        let (dense_lo, dense_hi) = spread.dense_box();
        assert!(dense_hi[0] - dense_lo[0] < 1e3 && dense_hi[1] - dense_lo[1] < 1e3, "{dense_lo:?} {dense_hi:?}");
        let mut h = Histogram::new(dense_lo, dense_hi, 4096);
        h.add(&points);
        let plan = Plan::new(h, 40_000, 4.0);
        assert!(plan.chunks.len() >= 7, "{} chunks", plan.chunks.len());
        // The strays belong to the chunks at the border, which read that far.
        for p in &points[250_000..] {
            let (owner, _) = plan.readers(*p);
            assert!(plan.in_halo(owner, *p), "{p:?}");
        }
    }

    #[test]
    fn one_dense_cell_is_one_chunk_and_a_flat_or_empty_box_has_a_grid() {
        let mut h = Histogram::new([0.0; 3], [0.0; 3], 4096);
        h.add(&vec![[0.0; 3]; 1000]);
        let plan = Plan::new(h, 10, 4.0);
        assert_eq!(plan.chunks.len(), 1);
        assert_eq!(plan.readers([0.0; 3]), (0, &[][..]));
        let h = Histogram::new([0.0, 0.0, 5.0], [1e6, 1.0, 5.0], MAX_CELLS);
        assert!(h.dims().iter().product::<usize>() <= MAX_CELLS && h.dims()[2] == 1, "{:?}", h.dims());
    }
}
