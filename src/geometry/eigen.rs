//! Eigen-decomposition of a symmetric 3x3 matrix by cyclic Jacobi rotations (f64).
//!
//! Jacobi is slower than a closed form but accurate for the nearly-degenerate covariances of planes and
//! lines, where closed forms lose the small eigenvector to cancellation.

/// Eigenvalues in ascending order and the matching unit eigenvectors (`vectors[i]` belongs to `values[i]`).
#[derive(Debug, Clone, Copy)]
pub struct SymmetricEigen3 {
    pub values: [f64; 3],
    pub vectors: [[f64; 3]; 3],
}

#[allow(clippy::needless_range_loop)] // index form mirrors the rotation formulas
pub fn symmetric_eigen3(m: [[f64; 3]; 3]) -> SymmetricEigen3 {
    let mut a = m;
    // Columns of `v` are the eigenvectors.
    let mut v = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    let scale = a.iter().flatten().fold(0.0f64, |s, x| s.max(x.abs()));
    if scale > 0.0 && scale.is_finite() {
        for _sweep in 0..32 {
            let off = a[0][1].abs() + a[0][2].abs() + a[1][2].abs();
            if off <= scale * 1e-15 {
                break;
            }
            for (p, q) in [(0usize, 1usize), (0, 2), (1, 2)] {
                if a[p][q].abs() <= scale * 1e-300 {
                    continue;
                }
                let theta = (a[q][q] - a[p][p]) / (2.0 * a[p][q]);
                let t = theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt());
                let c = 1.0 / (t * t + 1.0).sqrt();
                let s = t * c;
                // A <- J^T A J
                for k in 0..3 {
                    let akp = a[k][p];
                    let akq = a[k][q];
                    a[k][p] = c * akp - s * akq;
                    a[k][q] = s * akp + c * akq;
                }
                for k in 0..3 {
                    let apk = a[p][k];
                    let aqk = a[q][k];
                    a[p][k] = c * apk - s * aqk;
                    a[q][k] = s * apk + c * aqk;
                }
                for row in v.iter_mut() {
                    let vp = row[p];
                    let vq = row[q];
                    row[p] = c * vp - s * vq;
                    row[q] = s * vp + c * vq;
                }
            }
        }
    }
    let mut order = [0usize, 1, 2];
    order.sort_by(|&i, &j| a[i][i].total_cmp(&a[j][j]));
    SymmetricEigen3 { values: order.map(|i| a[i][i]), vectors: order.map(|i| [v[0][i], v[1][i], v[2][i]]) }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn mul(m: &[[f64; 3]; 3], x: &[f64; 3]) -> [f64; 3] {
        [0, 1, 2].map(|r| m[r][0] * x[0] + m[r][1] * x[1] + m[r][2] * x[2])
    }

    #[test]
    fn diagonal_matrix_sorted() {
        let e = symmetric_eigen3([[3.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 2.0]]);
        assert_eq!(e.values, [1.0, 2.0, 3.0]);
        assert!((e.vectors[0][1].abs() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn random_symmetric_matrices_satisfy_av_eq_lv() {
        let mut seed = 12345u64;
        let mut rnd = || {
            seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((seed >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
        };
        for _ in 0..200 {
            let (a, b, c, d, e, f) = (rnd(), rnd(), rnd(), rnd(), rnd(), rnd());
            let m = [[a, b, c], [b, d, e], [c, e, f]];
            let eig = symmetric_eigen3(m);
            assert!(eig.values[0] <= eig.values[1] && eig.values[1] <= eig.values[2]);
            for i in 0..3 {
                let v = eig.vectors[i];
                let av = mul(&m, &v);
                for k in 0..3 {
                    assert!((av[k] - eig.values[i] * v[k]).abs() < 1e-9, "{m:?}");
                }
                let n: f64 = v.iter().map(|x| x * x).sum();
                assert!((n - 1.0).abs() < 1e-9);
            }
        }
    }
}
