//! The networks' input features of one patch (`geoattn.features = local-pca-v1`): local PCAs of each point's
//! nearest neighbours at several scales, computed as the training graph computes them
//! (models/training/serving_net.py, `serving_inputs`), eight points side by side instead of a graph runtime's op per
//! 3 x 3 problem.
//!
//! Per point, on the patch centred at its mean and scaled into the unit ball: the covariance C of its k nearest
//! points; the normal, the eigenvector of C's smallest eigenvalue, by eight squarings of tr(C) I - C (whose largest
//! eigenvector it is); the surface variation λ0 / tr C and the eigenvalues divided by tr C. The arithmetic is the
//! graph's, in f32 and in its order, so that the network sees the features it was trained on, up to float rounding.
//! A graph may also take each point's offset from its neighbourhood's centroid (nets.centroid_offset), the one input
//! that tells the two sides of a thin plate apart.

use super::Point;

/// Neighbours of the widest scale: a multi-scale patch's neighbour rows must have at least this many columns.
pub const WIDE_K: usize = 64;
/// The `geoattn.features` value this module computes.
pub const LOCAL_PCA_V1: &str = "local-pca-v1";

const SQUARINGS: usize = 8;
const EPS: f32 = 1e-12;

/// Which features a graph takes, told by the width of its `features` input.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FeatureLayout {
    /// 20 per point: xyz, n16 n16ᵀ, n8 n8ᵀ (6 unique entries each), sv16, sv8, the k = 16 eigenvalues; the PCA
    /// normals are n16.
    SingleScale,
    /// Those 20, then n32 n32ᵀ, n64 n64ᵀ, sv32, sv64, the k = 64 eigenvalues (37); the PCA normals n16 then n64.
    MultiScale,
    /// Those 37, then the point's offset from the centroid of its 16 and of its 64 nearest points, each divided by
    /// that neighbourhood's RMS distance from the centroid (43); the PCA normals n16 then n64.
    MultiScaleOffsets,
}

impl FeatureLayout {
    pub fn from_width(width: usize) -> Option<Self> {
        match width {
            20 => Some(Self::SingleScale),
            37 => Some(Self::MultiScale),
            43 => Some(Self::MultiScaleOffsets),
            _ => None,
        }
    }

    pub fn width(self) -> usize {
        match self {
            Self::SingleScale => 20,
            Self::MultiScale => 37,
            Self::MultiScaleOffsets => 43,
        }
    }

    /// Floats per point of the `pca_normals` input.
    pub fn normals_width(self) -> usize {
        match self {
            Self::SingleScale => 3,
            Self::MultiScale | Self::MultiScaleOffsets => 6,
        }
    }

    /// Neighbour columns the features read.
    pub fn neighbours(self) -> usize {
        match self {
            Self::SingleScale => 16,
            Self::MultiScale | Self::MultiScaleOffsets => WIDE_K,
        }
    }

    /// The neighbourhood sizes, in the order the features list them.
    fn scales(self) -> &'static [usize] {
        match self {
            Self::SingleScale => &[16, 8],
            Self::MultiScale | Self::MultiScaleOffsets => &[16, 8, 32, 64],
        }
    }
}

/// One scale's local PCA at one point.
#[derive(Debug, Clone, Copy, PartialEq)]
struct LocalPca {
    /// Unit, the sign the power iteration leaves (the networks are sign-equivariant in it).
    normal: Point,
    surface_variation: f32,
    /// λ0 <= λ1 <= λ2, divided by tr C, in [0, 1].
    eigenvalues: [f32; 3],
    /// The neighbourhood's centroid and tr C, its mean squared distance from it.
    centroid: Point,
    spread: f32,
}

impl LocalPca {
    /// `point`'s offset from the centroid in RMS distances (nets.centroid_offset).
    fn offset(&self, point: Point) -> Point {
        let rms = self.spread.max(0.0).sqrt() + EPS;
        std::array::from_fn(|a| (point[a] - self.centroid[a]) / rms)
    }
}

/// The features (`layout.width()` floats per point) and PCA normals (`layout.normals_width()` per point) of one
/// patch: `coords` its points flattened `[n * 3]` (raw coordinates), `neighbours` each point's nearest points of the
/// patch, nearest first, `k` columns per row with `k >= layout.neighbours()` (`knn::patch_neighbours`).
pub fn local_pca_features(coords: &[f32], neighbours: &[i64], k: usize, layout: FeatureLayout) -> (Vec<f32>, Vec<f32>) {
    let n = coords.len() / 3;
    assert!(k >= layout.neighbours() && neighbours.len() == n * k, "neighbour rows narrower than the features need");
    let xyz = unit_ball(coords);
    let mut features = Vec::with_capacity(n * layout.width());
    let mut normals = Vec::with_capacity(n * layout.normals_width());
    let widest = layout.neighbours();
    let rows: Vec<&[i64]> = neighbours.chunks_exact(k).map(|row| &row[..widest]).collect();
    for (group, rows) in rows.chunks(LANES).enumerate() {
        // A short last group repeats its last row in the spare lanes, whose results are dropped.
        let row = |l: usize| rows[l.min(rows.len() - 1)];
        let mut gathered = [[[0.0f32; LANES]; 3]; WIDE_K];
        for (j, slot) in gathered.iter_mut().enumerate().take(widest) {
            for l in 0..LANES {
                let p = xyz[row(l)[j] as usize];
                for a in 0..3 {
                    slot[a][l] = p[a];
                }
            }
        }
        let pca: Vec<[LocalPca; LANES]> = layout.scales().iter().map(|&s| local_pca(&gathered[..s])).collect();
        for l in 0..rows.len() {
            features.extend_from_slice(&xyz[group * LANES + l]);
            let (p16, p8) = (pca[0][l], pca[1][l]);
            push_pair(&mut features, p16, p8, p16.eigenvalues);
            normals.extend_from_slice(&p16.normal);
            if layout != FeatureLayout::SingleScale {
                let (p32, p64) = (pca[2][l], pca[3][l]);
                push_pair(&mut features, p32, p64, p64.eigenvalues);
                normals.extend_from_slice(&p64.normal);
            }
            if layout == FeatureLayout::MultiScaleOffsets {
                let point = xyz[group * LANES + l];
                features.extend_from_slice(&p16.offset(point));
                features.extend_from_slice(&pca[3][l].offset(point));
            }
        }
    }
    (features, normals)
}

/// Two scales' share of a point's features, in the layout's order: both n nᵀ, both surface variations, then the
/// normalised eigenvalues of the scale the layout lists them for.
fn push_pair(features: &mut Vec<f32>, a: LocalPca, b: LocalPca, eigenvalues: [f32; 3]) {
    features.extend_from_slice(&outer6(a.normal));
    features.extend_from_slice(&outer6(b.normal));
    features.extend_from_slice(&[a.surface_variation, b.surface_variation]);
    features.extend_from_slice(&eigenvalues);
}

/// The patch centred at its mean and divided by its largest distance from it (nets.normalize_patch).
fn unit_ball(coords: &[f32]) -> Vec<Point> {
    let n = (coords.len() / 3).max(1);
    let mut sum = [0.0f64; 3];
    for c in coords.chunks_exact(3) {
        for a in 0..3 {
            sum[a] += c[a] as f64;
        }
    }
    let mean = sum.map(|s| (s / n as f64) as f32);
    let centred: Vec<Point> =
        coords.chunks_exact(3).map(|c| [c[0] - mean[0], c[1] - mean[1], c[2] - mean[2]]).collect();
    let radius = centred.iter().map(|c| (c[0] * c[0] + c[1] * c[1] + c[2] * c[2]).sqrt()).fold(0.0f32, f32::max);
    let scale = radius + EPS;
    centred.into_iter().map(|c| [c[0] / scale, c[1] / scale, c[2] / scale]).collect()
}

/// Points whose local PCAs are computed side by side, one per vector lane: each lane does the scalar arithmetic of
/// one point in the graph's order, so the results are the same bits as one point at a time.
const LANES: usize = 8;
type Lanes = [f32; LANES];

fn lanes(f: impl FnMut(usize) -> f32) -> Lanes {
    std::array::from_fn(f)
}

/// pca_features.local_pca of `LANES` neighbourhoods, in serving_net._local_pca_scales' arithmetic: `nb[j][axis][l]`
/// is coordinate `axis` of neighbour `j` of lane `l`'s point.
fn local_pca(nb: &[[Lanes; 3]]) -> [LocalPca; LANES] {
    let k = nb.len() as f32;
    let mut mean = [[0.0f32; LANES]; 3];
    for p in nb {
        for a in 0..3 {
            for l in 0..LANES {
                mean[a][l] += p[a][l];
            }
        }
    }
    let mean = mean.map(|m| m.map(|s| s / k));
    // C's 6 unique entries (C00, C11, C22, C01, C02, C12): d_r d_s and d_s d_r are the same product.
    let mut c = [[0.0f32; LANES]; 6];
    for p in nb {
        let d: [Lanes; 3] = std::array::from_fn(|a| lanes(|l| p[a][l] - mean[a][l]));
        for (e, &(r, s)) in PAIRS.iter().enumerate() {
            for l in 0..LANES {
                c[e][l] += d[r][l] * d[s][l];
            }
        }
    }
    let c = c.map(|e| e.map(|v| v / k));
    let tr = lanes(|l| c[0][l] + c[1][l] + c[2][l]);
    // tr(C) I - C as its 6 unique entries (a, b, c, d, e, f) = (M00, M11, M22, M01, M02, M12).
    let mut m = [
        lanes(|l| tr[l] - c[0][l]),
        lanes(|l| tr[l] - c[1][l]),
        lanes(|l| tr[l] - c[2][l]),
        lanes(|l| -c[3][l]),
        lanes(|l| -c[4][l]),
        lanes(|l| -c[5][l]),
    ];
    for _ in 0..SQUARINGS {
        let full = symmetric(&m);
        let product = |i: usize, j: usize| {
            lanes(|l| full[i][0][l] * full[0][j][l] + full[i][1][l] * full[1][j][l] + full[i][2][l] * full[2][j][l])
        };
        m = PAIRS.map(|(i, j)| product(i, j));
        let t = lanes(|l| m[0][l] + m[1][l] + m[2][l]);
        m = m.map(|v| lanes(|l| v[l] / (t[l] + EPS)));
    }
    let full = symmetric(&m);
    let cm = symmetric(&c);
    std::array::from_fn(|l| {
        let row = |r: usize| [full[r][0][l], full[r][1][l], full[r][2][l]];
        // Every row of the (nearly rank-one) result is parallel to the eigenvector: take the longest, the first
        // of equals.
        let norms = [0, 1, 2].map(|r| {
            let v = row(r);
            v[0] * v[0] + v[1] * v[1] + v[2] * v[2]
        });
        let mut longest = 0;
        for j in 1..3 {
            if norms[j] > norms[longest] {
                longest = j;
            }
        }
        let normal = unit_or_z(row(longest));
        let c = [0, 1, 2].map(|r| [cm[r][0][l], cm[r][1][l], cm[r][2][l]]);
        let cn = [0, 1, 2].map(|r| c[r][0] * normal[0] + c[r][1] * normal[1] + c[r][2] * normal[2]);
        let l0 = normal[0] * cn[0] + normal[1] * cn[1] + normal[2] * cn[2];
        let (surface_variation, eigenvalues) = spectrum(&c, tr[l], l0);
        let centroid = [mean[0][l], mean[1][l], mean[2][l]];
        LocalPca { normal, surface_variation, eigenvalues, centroid, spread: tr[l] }
    })
}

/// Row r, column s of a symmetric 3 x 3 matrix is entry `SYMMETRIC[r][s]` of its 6 unique ones.
const SYMMETRIC: [[usize; 3]; 3] = [[0, 3, 4], [3, 1, 5], [4, 5, 2]];
/// The (row, column) of each unique entry.
const PAIRS: [(usize, usize); 6] = [(0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2)];

fn symmetric(m: &[Lanes; 6]) -> [[Lanes; 3]; 3] {
    SYMMETRIC.map(|row| row.map(|e| m[e]))
}

/// The column normalised, or +z where the power iteration left nothing (pca_features.unit_or_z).
fn unit_or_z(col: Point) -> Point {
    let norm = (col[0] * col[0] + col[1] * col[1] + col[2] * col[2]).sqrt();
    if norm > 1e-20 {
        let d = norm.max(1e-30);
        [col[0] / d, col[1] / d, col[2] / d]
    } else {
        [0.0, 0.0, 1.0]
    }
}

/// Surface variation and normalised ascending eigenvalues from C, its trace and its smallest eigenvalue
/// (pca_features.spectrum: the other two from the invariants of C).
fn spectrum(c: &[[f32; 3]; 3], tr: f32, l0: f32) -> (f32, [f32; 3]) {
    let trc = tr.max(EPS);
    let sv = (l0 / trc).clamp(0.0, 1.0);
    let tr_c2: f32 = c.iter().flatten().map(|v| v * v).sum();
    let e2 = 0.5 * (tr * tr - tr_c2);
    let s = tr - l0;
    let p = e2 - l0 * s;
    let disc = (s * s - 4.0 * p).max(0.0).sqrt();
    let (l1, l2) = (0.5 * (s - disc), 0.5 * (s + disc));
    (sv, [l0, l1, l2].map(|l| (l / trc).clamp(0.0, 1.0)))
}

/// The 6 unique entries of n nᵀ: a sign-free encoding of the normal.
fn outer6(n: Point) -> [f32; 6] {
    let [x, y, z] = n;
    [x * x, y * y, z * z, x * y, x * z, y * z]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::knn::patch_neighbours;

    /// Points on the plane z = 0.2 x + 0.1 y (a tilted sheet), jittered in-plane.
    fn tilted_sheet(n: usize) -> Vec<f32> {
        let mut rng = crate::test_rng::Rng(0x2545f4914f6cdd1d);
        (0..n)
            .flat_map(|_| {
                let (x, y) = (rng.next() * 4.0 - 2.0, rng.next() * 4.0 - 2.0);
                [x + 10.0, y - 3.0, 0.2 * x + 0.1 * y]
            })
            .collect()
    }

    #[test]
    fn features_are_the_training_graphs() {
        // tests/data/patch-features.f32: a real patch's raw points, then serving_net.serving_inputs' features and
        // PCA normals for it (regenerated by models/training/tests/test_serving_inputs.py --write).
        const COLUMNS: usize = 3 + 43 + 6;
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/patch-features.f32");
        let bytes = std::fs::read(path).expect("the fixture");
        let rows: Vec<f32> = bytes.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
        let coords: Vec<f32> = rows.chunks_exact(COLUMNS).flat_map(|r| r[..3].to_vec()).collect();
        let neighbours = patch_neighbours(&coords, WIDE_K);
        let (features, normals) = local_pca_features(&coords, &neighbours, WIDE_K, FeatureLayout::MultiScaleOffsets);
        let mut worst = 0.0f32;
        for (i, row) in rows.chunks_exact(COLUMNS).enumerate() {
            let got = features[i * 43..(i + 1) * 43].iter().chain(&normals[i * 6..(i + 1) * 6]);
            for (at, (g, w)) in got.zip(&row[3..]).enumerate() {
                assert!((g - w).abs() < 1e-4, "point {i}, column {at}: {g} against {w}");
                worst = worst.max((g - w).abs());
            }
        }
        assert!(worst < 1e-5, "largest difference {worst}");
    }

    #[test]
    fn a_plane_has_its_normal_and_no_variation_at_every_scale() {
        let coords = tilted_sheet(400);
        let rows = patch_neighbours(&coords, WIDE_K);
        let (features, normals) = local_pca_features(&coords, &rows, WIDE_K, FeatureLayout::MultiScale);
        assert_eq!(features.len(), 400 * 37);
        assert_eq!(normals.len(), 400 * 6);
        let want = {
            let l = (0.2f32 * 0.2 + 0.1 * 0.1 + 1.0).sqrt();
            [-0.2 / l, -0.1 / l, 1.0 / l]
        };
        for n in normals.chunks_exact(3) {
            let cos = (n[0] * want[0] + n[1] * want[1] + n[2] * want[2]).abs();
            assert!(cos > 1.0 - 1e-5, "normal {n:?} against {want:?}");
        }
        for f in features.chunks_exact(37) {
            let p = [f[0], f[1], f[2]];
            assert!(p.iter().all(|v| v.abs() <= 1.0 + 1e-6), "not in the unit ball: {p:?}");
            // sv16, sv8, sv32, sv64 and each smallest normalised eigenvalue vanish on a plane.
            for at in [15, 16, 17, 32, 33, 34] {
                assert!(f[at].abs() < 1e-5, "feature {at} = {}", f[at]);
            }
            // n n^T of a unit vector: its diagonal sums to 1, at each of the four scales.
            for at in [3, 9, 20, 26] {
                assert!((f[at] + f[at + 1] + f[at + 2] - 1.0).abs() < 1e-5);
            }
            // The normalised eigenvalues sum to 1.
            assert!((f[17] + f[18] + f[19] - 1.0).abs() < 1e-5 && (f[34] + f[35] + f[36] - 1.0).abs() < 1e-5);
        }
    }

    /// Each point's features and PCA normals in the `narrow` layout are the leading ones of the `wide` layout's.
    fn assert_leading(wide: FeatureLayout, narrow: FeatureLayout) {
        let coords = tilted_sheet(200);
        let rows = patch_neighbours(&coords, WIDE_K);
        let (w, w_normals) = local_pca_features(&coords, &rows, WIDE_K, wide);
        let (n, n_normals) = local_pca_features(&coords, &rows, WIDE_K, narrow);
        for (w, n) in w.chunks_exact(wide.width()).zip(n.chunks_exact(narrow.width())) {
            assert_eq!(&w[..narrow.width()], n);
        }
        for (w, n) in w_normals.chunks_exact(wide.normals_width()).zip(n_normals.chunks_exact(narrow.normals_width())) {
            assert_eq!(&w[..narrow.normals_width()], n);
        }
    }

    #[test]
    fn the_single_scale_layout_is_the_leading_twenty() {
        assert_leading(FeatureLayout::MultiScale, FeatureLayout::SingleScale);
    }

    #[test]
    fn the_multi_scale_layout_is_the_leading_thirty_seven_of_the_offsets_one() {
        assert_leading(FeatureLayout::MultiScaleOffsets, FeatureLayout::MultiScale);
    }

    #[test]
    fn the_two_sides_of_a_thin_plate_have_opposite_offsets() {
        // A 16 x 16 grid on z = 0 and the same on z = 0.5 (half the grid step): every neighbourhood holds both
        // sides. The offsets point out of the plate, down below and up on top; on one sheet alone they lie in it.
        let side = |z: f32| (0..256).flat_map(move |i| [(i % 16) as f32, (i / 16) as f32, z]);
        let plate: Vec<f32> = side(0.0).chain(side(0.5)).collect();
        let sheet: Vec<f32> = side(0.0).collect();
        for (coords, sides) in [(plate, [-1.0f32, 1.0]), (sheet, [0.0, 0.0])] {
            let rows = patch_neighbours(&coords, WIDE_K);
            let (features, _) = local_pca_features(&coords, &rows, WIDE_K, FeatureLayout::MultiScaleOffsets);
            for (i, f) in features.chunks_exact(43).enumerate() {
                let up = sides[i / 256];
                for offset in [&f[37..40], &f[40..43]] {
                    if up == 0.0 {
                        assert!(offset[2].abs() < 1e-5, "sheet point {i}: offset {offset:?}");
                    } else {
                        assert!(offset[2] * up > 0.05, "plate point {i}: offset {offset:?}");
                    }
                }
            }
        }
    }

    #[test]
    fn features_do_not_depend_on_where_the_patch_is_or_its_size() {
        let coords = tilted_sheet(300);
        let rows = patch_neighbours(&coords, WIDE_K);
        let (a, _) = local_pca_features(&coords, &rows, WIDE_K, FeatureLayout::MultiScale);
        let moved: Vec<f32> = coords.iter().map(|v| v * 1e-3 + 0.5).collect();
        let (b, _) = local_pca_features(&moved, &rows, WIDE_K, FeatureLayout::MultiScale);
        for (x, y) in a.iter().zip(&b) {
            assert!((x - y).abs() < 2e-4, "{x} against {y}");
        }
    }

    #[test]
    fn a_points_features_are_the_same_bits_in_any_lane() {
        // The rows shifted by 3 put every point in another lane (and the last, short group elsewhere).
        let coords = tilted_sheet(203);
        let rows = patch_neighbours(&coords, WIDE_K);
        let n = rows.len() / WIDE_K;
        let shifted: Vec<i64> = (0..n).flat_map(|i| rows[(i + 3) % n * WIDE_K..][..WIDE_K].to_vec()).collect();
        let (a, an) = local_pca_features(&coords, &rows, WIDE_K, FeatureLayout::MultiScale);
        let (b, bn) = local_pca_features(&coords, &shifted, WIDE_K, FeatureLayout::MultiScale);
        for i in 0..n {
            let j = (i + 3) % n;
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&b[i * 37 + 3..(i + 1) * 37]), bits(&a[j * 37 + 3..(j + 1) * 37]), "point {j}");
            assert_eq!(bits(&bn[i * 6..(i + 1) * 6]), bits(&an[j * 6..(j + 1) * 6]), "point {j}");
        }
    }

    #[test]
    fn a_degenerate_neighbourhood_gives_plus_z_and_finite_features() {
        // 70 copies of one point: C = 0, the power iteration leaves nothing.
        let coords: Vec<f32> = (0..70).flat_map(|_| [1.0f32, 2.0, 3.0]).collect();
        let rows = patch_neighbours(&coords, WIDE_K);
        let (features, normals) = local_pca_features(&coords, &rows, WIDE_K, FeatureLayout::MultiScaleOffsets);
        assert!(features.iter().all(|v| v.is_finite()));
        for n in normals.chunks_exact(3) {
            assert_eq!(n, [0.0, 0.0, 1.0]);
        }
    }
}
