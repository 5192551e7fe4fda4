//! Splitting a cloud into patches of exactly `patch_points` points, the unit the networks run on.
//!
//! Greedy cover: walk the points along a Morton (Z-order) curve, so that the covered region grows as one
//! front instead of scattered islands; for each point not yet covered, a patch is placed over the
//! uncovered part of its neighbourhood (or centred on the point itself when that patch would miss it); the
//! patch's `patch_points` nearest neighbours of the centre form the patch, and the nearest `interior` of
//! them are marked covered. Every point therefore lies in the interior of at least one patch, and points
//! near a patch border also get votes from the patches that overlap them. On fandisk (100k points, P=1024)
//! this takes 333 patches against 196 for a perfect cover of the interiors; centring patches on the first
//! uncovered point instead takes 540, and walking in file order 381.
//! Clouds smaller than a patch become one patch padded by repeating points.

use super::{Point, knn::KnnIndex, morton_order};

#[derive(Debug, Clone, Copy)]
pub struct TilingParams {
    /// Points per patch, exactly (the model's `geoattn.patch_points`).
    pub patch_points: usize,
    /// Fraction of a patch (nearest to its centre) whose points count as covered by it.
    pub interior_fraction: f32,
}

impl TilingParams {
    pub fn new(patch_points: usize) -> Self {
        Self { patch_points, interior_fraction: 0.5 }
    }

    pub fn interior_points(&self) -> usize {
        ((self.patch_points as f32 * self.interior_fraction).ceil() as usize).clamp(1, self.patch_points)
    }
}

#[derive(Debug, Clone)]
pub struct Patch {
    /// Index of the centre point in the cloud.
    pub centre: u32,
    /// Cloud indices, nearest to the centre first; exactly `patch_points` long.
    pub indices: Vec<u32>,
    /// Entries of `indices` that are real; the rest repeat earlier points to pad a small cloud.
    pub real_len: usize,
    /// Distance from the centre to the farthest real point.
    pub radius: f32,
}

#[derive(Debug, Clone)]
pub struct Tiling {
    pub patch_points: usize,
    pub interior_points: usize,
    pub patches: Vec<Patch>,
}

impl Tiling {
    pub fn padded(&self) -> bool {
        self.patches.iter().any(|p| p.real_len < p.indices.len())
    }
}

impl Patch {
    /// The patch's coordinates, flattened `[patch_points * 3]`, ready for a tensor row.
    pub fn gather(&self, points: &[Point]) -> Vec<f32> {
        let mut out = Vec::with_capacity(self.indices.len() * 3);
        for &i in &self.indices {
            out.extend_from_slice(&points[i as usize]);
        }
        out
    }
}

pub fn tile(points: &[Point], index: &KnnIndex, params: TilingParams) -> Tiling {
    let p = params.patch_points.max(1);
    let interior = params.interior_points();
    let m = points.len();
    if m == 0 {
        return Tiling { patch_points: p, interior_points: interior, patches: Vec::new() };
    }
    if m <= p {
        return Tiling { patch_points: p, interior_points: interior, patches: vec![padded_patch(points, p)] };
    }

    let mut covered = vec![false; m];
    let mut patches = Vec::new();
    for first in morton_order(points) {
        let first = first as usize;
        if covered[first] {
            continue;
        }
        // Centring the patch on the first uncovered point puts half of it over ground already covered.
        // Shift the centre to the middle of the uncovered part of that neighbourhood instead, unless that
        // patch would not cover `first` itself.
        let around = index.nearest(&points[first], p);
        let shifted = centroid_of(points, around.iter().map(|&(i, _)| i).filter(|&i| !covered[i as usize]))
            .and_then(|c| index.nearest(&c, 1).first().map(|&(i, _)| i as usize))
            .filter(|&c| c != first)
            .map(|c| (c, index.nearest(&points[c], p)))
            .filter(|(_, nb)| nb[..interior].iter().any(|&(i, _)| i as usize == first));
        let (centre, neighbours) = shifted.unwrap_or((first, around));
        let neighbours = centre_first(centre, neighbours);
        debug_assert_eq!(neighbours.len(), p);
        for &(i, _) in neighbours.iter().take(interior) {
            covered[i as usize] = true;
        }
        let radius = neighbours.last().map_or(0.0, |&(_, d2)| d2.sqrt());
        patches.push(Patch {
            centre: centre as u32,
            indices: neighbours.into_iter().map(|(i, _)| i).collect(),
            real_len: p,
            radius,
        });
    }
    Tiling { patch_points: p, interior_points: interior, patches }
}

/// With many duplicates of the centre, kiddo may rank other copies (all at distance 0) before it or return
/// them instead of it; put it first so the centre is interior to its own patch.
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
    let centre = (0..m).min_by(|&a, &b| super::dist2(points[a], c).total_cmp(&super::dist2(points[b], c))).unwrap_or(0);
    let mut order: Vec<u32> = (0..m as u32).collect();
    order.sort_by(|&a, &b| {
        super::dist2(points[a as usize], points[centre]).total_cmp(&super::dist2(points[b as usize], points[centre]))
    });
    let radius = super::dist2(points[*order.last().unwrap() as usize], points[centre]).sqrt();
    let indices = (0..p).map(|j| order[j % m]).collect();
    Patch { centre: centre as u32, indices, real_len: m, radius }
}

#[cfg(test)]
mod tests {
    use super::*;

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

    #[test]
    fn every_point_covered_and_interior_in_some_patch() {
        let pts = grid(60); // 3600 points
        let index = KnnIndex::new(&pts);
        let params = TilingParams::new(256);
        let t = tile(&pts, &index, params);
        assert!(!t.padded());
        let mut member = vec![0usize; pts.len()];
        let mut interior = vec![false; pts.len()];
        for patch in &t.patches {
            assert_eq!(patch.indices.len(), 256, "each patch has exactly P points");
            let mut uniq = patch.indices.clone();
            uniq.sort_unstable();
            uniq.dedup();
            assert_eq!(uniq.len(), 256, "no point twice in an unpadded patch");
            assert!(patch.indices[..t.interior_points].contains(&patch.centre));
            for (j, &i) in patch.indices.iter().enumerate() {
                member[i as usize] += 1;
                if j < t.interior_points {
                    interior[i as usize] = true;
                }
            }
        }
        assert!(member.iter().all(|&c| c >= 1), "every point in at least one patch");
        assert!(interior.iter().all(|&b| b), "every point interior in some patch");
        // The cover is not wasteful: at most ~3x the ideal M / interior count.
        let ideal = pts.len() as f32 / t.interior_points as f32;
        assert!((t.patches.len() as f32) < 3.0 * ideal, "{} patches, ideal {ideal}", t.patches.len());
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
            for &i in &p.indices[..t.interior_points] {
                covered[i as usize] = true;
            }
        }
        assert!(covered.iter().all(|&c| c));
    }
}
