//! The xyz neighbourhoods of one patch, as a network's `neighbours` input.

use super::KnnIndex;
use crate::geometry::Point;

/// Each of the patch's points' `k` nearest points of the patch, nearest first, itself first: row `i` is
/// `out[i * k..(i + 1) * k]`, indices into the patch. `coords` is the patch flattened `[n * 3]`, `k <= n`.
///
/// A sorted top-k over the patch's N × N distance scores inside the graph costs several times what a k-d tree
/// of the patch answers it in. Ties (duplicate points, equal distances) may order differently from the graph's
/// own top-k, as two top-k implementations do; the network's features do not depend on the order within a tie.
pub fn patch_neighbours(coords: &[f32], k: usize) -> Vec<i64> {
    let points: Vec<Point> = coords.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
    let k = k.min(points.len());
    let index = KnnIndex::new(&points);
    let mut out = Vec::with_capacity(points.len() * k);
    for (i, p) in points.iter().enumerate() {
        let row = index.nearest(p, k);
        // A duplicate of the point may come before it in the tree's answer; the point itself leads the row.
        out.push(i as i64);
        out.extend(row.iter().map(|&(j, _)| j as i64).filter(|&j| j != i as i64).take(k - 1));
        while out.len() % k != 0 {
            out.push(i as i64);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::dist2;

    #[test]
    fn rows_are_the_nearest_points_nearest_first_self_first() {
        let mut s = 0x9e3779b97f4a7c15u64;
        let mut next = move || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 40) as f32 / (1u64 << 24) as f32
        };
        let n = 300;
        let coords: Vec<f32> = (0..n * 3).map(|_| next()).collect();
        let points: Vec<Point> = coords.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
        let k = 24;
        let rows = patch_neighbours(&coords, k);
        assert_eq!(rows.len(), n * k);
        for (i, row) in rows.chunks(k).enumerate() {
            assert_eq!(row[0], i as i64);
            let d: Vec<f32> = row.iter().map(|&j| dist2(points[i], points[j as usize])).collect();
            assert!(d.windows(2).all(|w| w[0] <= w[1]), "row {i} not nearest first: {d:?}");
            let mut all: Vec<f32> = points.iter().map(|&q| dist2(points[i], q)).collect();
            all.sort_by(f32::total_cmp);
            assert_eq!(d[k - 1], all[k - 1], "row {i} misses a nearer point");
        }
    }

    #[test]
    fn duplicates_keep_each_point_first_and_rows_full() {
        // Every point twice: the tree may answer the twin first; the row still starts with the point itself
        // and holds k distinct entries of the patch.
        let base: Vec<f32> = (0..40).flat_map(|i| [i as f32, (i * i % 7) as f32, 0.5]).collect();
        let coords: Vec<f32> = base.iter().chain(base.iter()).copied().collect();
        let k = 6;
        let rows = patch_neighbours(&coords, k);
        for (i, row) in rows.chunks(k).enumerate() {
            assert_eq!(row[0], i as i64);
            let twin = if i < 40 { i + 40 } else { i - 40 };
            assert!(row[1..].contains(&(twin as i64)), "row {i} lacks its twin: {row:?}");
            let mut distinct = row.to_vec();
            distinct.sort_unstable();
            distinct.dedup();
            assert_eq!(distinct.len(), k, "row {i}: {row:?}");
        }
    }

    #[test]
    fn a_patch_smaller_than_k_lists_all_its_points() {
        let coords = [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 2.0, 0.0];
        let rows = patch_neighbours(&coords, 8);
        assert_eq!(rows, vec![0, 1, 2, 1, 0, 2, 2, 0, 1]);
    }
}
