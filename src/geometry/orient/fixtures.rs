//! Clouds with known outward normals for the orientation tests, each the same on every run.

use super::{Vec3, dot};
use crate::geometry::cross;

pub(super) use crate::test_rng::Rng;

/// Points with outward normals on an axis-aligned box, `per_area` points per unit area, minus the
/// points inside a vertical through hole of radius `hole` (if any), whose wall is added too.
pub(super) fn box_cloud(size: Vec3, per_area: f32, hole: Option<f32>, rng: &mut Rng) -> (Vec<Vec3>, Vec<Vec3>) {
    let (mut p, mut n) = (Vec::new(), Vec::new());
    for axis in 0..3 {
        let (u, v) = ((axis + 1) % 3, (axis + 2) % 3);
        let count = (size[u] * size[v] * per_area) as usize;
        for side in [-1.0f32, 1.0] {
            for _ in 0..count {
                let mut q = [0.0; 3];
                q[axis] = side * size[axis] / 2.0;
                q[u] = (rng.next() - 0.5) * size[u];
                q[v] = (rng.next() - 0.5) * size[v];
                if let Some(r) = hole {
                    if axis != 0 && axis != 1 && q[0] * q[0] + q[1] * q[1] < r * r {
                        continue;
                    }
                }
                let mut m = [0.0; 3];
                m[axis] = side;
                p.push(q);
                n.push(m);
            }
        }
    }
    if let Some(r) = hole {
        let count = (2.0 * std::f32::consts::PI * r * size[2] * per_area) as usize;
        for _ in 0..count {
            let t = rng.next() * 2.0 * std::f32::consts::PI;
            p.push([r * t.cos(), r * t.sin(), (rng.next() - 0.5) * size[2]]);
            n.push([-t.cos(), -t.sin(), 0.0]); // the wall of a hole faces its axis
        }
    }
    (p, n)
}

pub(super) fn sphere_cloud(count: usize, rng: &mut Rng) -> (Vec<Vec3>, Vec<Vec3>) {
    let mut p = Vec::new();
    while p.len() < count {
        let q = [2.0 * rng.next() - 1.0, 2.0 * rng.next() - 1.0, 2.0 * rng.next() - 1.0];
        let l = dot(q, q).sqrt();
        if l > 0.1 && l <= 1.0 {
            p.push([q[0] / l, q[1] / l, q[2] / l]);
        }
    }
    let n = p.clone();
    (p, n)
}

pub(super) fn torus_cloud(count: usize, major: f32, minor: f32, rng: &mut Rng) -> (Vec<Vec3>, Vec<Vec3>) {
    let (mut p, mut n) = (Vec::new(), Vec::new());
    let tau = 2.0 * std::f32::consts::PI;
    while p.len() < count {
        let (u, v) = (rng.next() * tau, rng.next() * tau);
        // Area element ∝ (major + minor·cos v): rejection-sample for even density.
        if rng.next() * (major + minor) > major + minor * v.cos() {
            continue;
        }
        let m = [v.cos() * u.cos(), v.cos() * u.sin(), v.sin()];
        p.push([(major + minor * v.cos()) * u.cos(), (major + minor * v.cos()) * u.sin(), minor * v.sin()]);
        n.push(m);
    }
    (p, n)
}

/// `normals` with each sign flipped at random, as an unoriented estimator returns them.
pub(super) fn scrambled(normals: &[Vec3], rng: &mut Rng) -> Vec<Vec3> {
    normals.iter().map(|&t| if rng.next() < 0.5 { [-t[0], -t[1], -t[2]] } else { t }).collect()
}

/// A box with a smaller box standing on its top face, each sampled whole: the smaller box's bottom
/// face lies on the larger one's top face with the opposite normal (a contact face of an assembly),
/// and its walls end on that face (T-junctions). Returns the cloud, the CAD normals and whether each
/// point is exposed (not on the contact face, where no orientation can agree with both shells).
pub(super) fn stacked_boxes(rng: &mut Rng) -> (Vec<Vec3>, Vec<Vec3>, Vec<bool>) {
    let (mut p, mut n) = box_cloud([1.0, 1.0, 1.0], 1500.0, None, rng);
    let (q, m) = box_cloud([0.5, 0.5, 0.5], 1500.0, None, rng);
    p.extend(q.into_iter().map(|q| [q[0], q[1], q[2] + 0.75]));
    n.extend(m);
    let exposed = p.iter().map(|q| !((q[2] - 0.5).abs() < 1e-4 && q[0].abs() < 0.25 && q[1].abs() < 0.25)).collect();
    (p, n, exposed)
}

/// Points with normal `normal` on the parallelogram `corner + a·u + b·v`, a, b ∈ [0, 1].
pub(super) fn rectangle(
    corner: Vec3,
    u: Vec3,
    v: Vec3,
    normal: Vec3,
    per_area: f32,
    rng: &mut Rng,
) -> Vec<(Vec3, Vec3)> {
    let c = cross(u, v);
    let count = (dot(c, c).sqrt() * per_area) as usize;
    (0..count)
        .map(|_| {
            let (a, b) = (rng.next(), rng.next());
            ([0, 1, 2].map(|x| corner[x] + a * u[x] + b * v[x]), normal)
        })
        .collect()
}

/// A 1 × 1 × `height` block with a 0.5 × 0.5 pocket milled from the top down to a floor `floor` thick,
/// closed by a 0.1-thick lid lying on the block, each body sampled whole (1500 points per unit area).
/// Returns the cloud, its CAD normals and the range of the pocket floor's points.
pub(super) fn covered_pocket(height: f32, floor: f32, rng: &mut Rng) -> (Vec<Vec3>, Vec<Vec3>, std::ops::Range<usize>) {
    let density = 1500.0;
    let (x, y, z) = ([1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]);
    let scale = |v: Vec3, s: f32| v.map(|c| c * s);
    let mut cloud = rectangle([-0.5, -0.5, 0.0], x, y, [0.0, 0.0, -1.0], density, rng);
    for (corner, u, n) in [
        ([-0.5, -0.5, 0.0], x, [0.0, -1.0, 0.0]),
        ([-0.5, 0.5, 0.0], x, [0.0, 1.0, 0.0]),
        ([-0.5, -0.5, 0.0], y, [-1.0, 0.0, 0.0]),
        ([0.5, -0.5, 0.0], y, [1.0, 0.0, 0.0]),
    ] {
        cloud.extend(rectangle(corner, u, scale(z, height), n, density, rng));
    }
    // The block's top face around the pocket, the pocket's walls (facing into it) and its floor.
    cloud.extend(
        rectangle([-0.5, -0.5, height], x, y, z, density, rng)
            .into_iter()
            .filter(|(p, _)| p[0].abs() > 0.25 || p[1].abs() > 0.25),
    );
    let depth = scale(z, height - floor);
    for (corner, u, n) in [
        ([-0.25, -0.25, floor], scale(x, 0.5), [0.0, 1.0, 0.0]),
        ([-0.25, 0.25, floor], scale(x, 0.5), [0.0, -1.0, 0.0]),
        ([-0.25, -0.25, floor], scale(y, 0.5), [1.0, 0.0, 0.0]),
        ([0.25, -0.25, floor], scale(y, 0.5), [-1.0, 0.0, 0.0]),
    ] {
        cloud.extend(rectangle(corner, u, depth, n, density, rng));
    }
    let pocket_floor = rectangle([-0.25, -0.25, floor], scale(x, 0.5), scale(y, 0.5), z, density, rng);
    let floor_points = cloud.len()..cloud.len() + pocket_floor.len();
    cloud.extend(pocket_floor);
    let (lid, lid_normals) = box_cloud([1.0, 1.0, 0.1], density, None, rng);
    cloud.extend(lid.into_iter().zip(lid_normals).map(|(p, n)| ([p[0], p[1], p[2] + height + 0.05], n)));
    let (p, n) = cloud.into_iter().unzip();
    (p, n, floor_points)
}
