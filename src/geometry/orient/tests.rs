use super::exterior;
use super::fixtures::*;
use super::outward::orient_components_outward;
use super::patches::join_patches;
use super::relations::{NeighbourGraph, edge_relations};
use super::*;
use crate::cancel::Cancel;
use crate::geometry::knn::{KnnIndex, all_nearest};

/// Scrambles the signs, orients, and returns the fraction of points whose normal points outward.
fn outward_fraction(points: &[Vec3], truth: &[Vec3], rng: &mut Rng) -> f64 {
    let mut normals = scrambled(truth, rng);
    orient_consistent(points, &mut normals, None);
    let good = normals.iter().zip(truth).filter(|(n, t)| dot(**n, **t) > 0.0).count();
    good as f64 / points.len() as f64
}

#[test]
fn sphere_points_outward() {
    let mut rng = Rng(1);
    let (p, n) = sphere_cloud(5000, &mut rng);
    assert!(outward_fraction(&p, &n, &mut rng) >= 0.999);
}

#[test]
fn cube_points_outward_across_its_sharp_edges() {
    let mut rng = Rng(2);
    let (p, n) = box_cloud([1.0, 1.0, 1.0], 1500.0, None, &mut rng);
    assert!(outward_fraction(&p, &n, &mut rng) >= 0.995);
}

#[test]
fn torus_points_outward() {
    let mut rng = Rng(3);
    let (p, n) = torus_cloud(8000, 1.0, 0.3, &mut rng);
    assert!(outward_fraction(&p, &n, &mut rng) >= 0.999);
}

#[test]
fn cube_with_blurred_sharp_edges_points_outward() {
    // What a network returns at a sharp edge: normals bent towards the bisector of the two faces, and a
    // high sharp probability. Those points are seated through their edges to the faces.
    let mut rng = Rng(11);
    let (p, truth) = box_cloud([1.0, 1.0, 1.0], 1500.0, None, &mut rng);
    let band = 0.03;
    let on_edge = |q: Vec3| [0, 1, 2].map(|a| if q[a].abs() > 0.5 - band { q[a].signum() } else { 0.0 });
    let near_edge = |q: Vec3| on_edge(q).iter().filter(|&&s| s != 0.0).count() >= 2;
    let sharp: Vec<f32> = p.iter().map(|&q| if near_edge(q) { 0.9 + 0.1 * rng.next() } else { 0.0 }).collect();
    let blurred: Vec<Vec3> = p
        .iter()
        .zip(&truth)
        .map(|(&q, &t)| {
            if !near_edge(q) {
                return t;
            }
            let b = on_edge(q);
            crate::geometry::normalize_or(b, b)
        })
        .collect();
    let mut normals = scrambled(&blurred, &mut rng);
    orient_consistent(&p, &mut normals, Some(&sharp));
    let good = normals.iter().zip(&truth).filter(|(n, t)| dot(**n, **t) > 0.0).count();
    let marked = sharp.iter().filter(|&&s| s > 0.0).count();
    assert!(marked > p.len() / 20, "{marked} sharp points");
    assert!(good as f64 >= 0.995 * p.len() as f64, "{good} of {}", p.len());
}

#[test]
fn thin_plate_sides_point_away_from_each_other() {
    let mut rng = Rng(4);
    // 1500 points per unit area: mean spacing h ≈ 0.5/√1500 ≈ 0.013; thickness 0.02 < 2h.
    let (p, n) = box_cloud([1.0, 1.0, 0.02], 1500.0, None, &mut rng);
    assert!(outward_fraction(&p, &n, &mut rng) >= 0.995);
}

#[test]
fn cube_with_a_through_hole_points_outward_and_into_the_hole() {
    let mut rng = Rng(5);
    let (p, n) = box_cloud([1.0, 1.0, 1.0], 1500.0, Some(0.25), &mut rng);
    assert!(outward_fraction(&p, &n, &mut rng) >= 0.995);
}

#[test]
fn patches_joined_in_parallel_ranges_are_the_ones_joined_in_one() {
    // Exact normals on a box with a through hole: no edge within a face contradicts another, so the
    // order in which they are joined cannot change the patches or the parities within them.
    let mut rng = Rng(14);
    let (p, truth) = box_cloud([1.0, 1.0, 1.0], 3000.0, Some(0.25), &mut rng);
    let normals = scrambled(&truth, &mut rng);
    let graph = NeighbourGraph::build(&p, NEIGHBOURS, &Cancel::never()).unwrap();
    let relations = edge_relations(&p, &normals, &graph, 0.0, &|_| 1.0);
    let internal = vec![false; p.len()];
    let mut one = join_patches(&graph, &relations, &internal, 1);
    let mut eight = join_patches(&graph, &relations, &internal, STAGE1_RANGES);
    let mut pairs = std::collections::HashMap::new();
    for i in 0..p.len() {
        let ((a, pa), (b, pb)) = (one.find(i), eight.find(i));
        // Each patch of one maps to one patch of the other, with one relative flip.
        assert_eq!(*pairs.entry(a).or_insert((b, pa ^ pb)), (b, pa ^ pb), "point {i}");
    }
    let patches = pairs.len();
    let distinct: std::collections::HashSet<_> = pairs.values().map(|&(b, _)| b).collect();
    assert_eq!(distinct.len(), patches);
    assert!(patches < p.len() / 100, "{patches} patches of {} points", p.len());
}

#[test]
fn an_assembly_points_outward_where_its_bodies_touch() {
    let mut rng = Rng(8);
    let (p, truth, exposed) = stacked_boxes(&mut rng);
    let mut normals = scrambled(&truth, &mut rng);
    orient_consistent(&p, &mut normals, None);
    let scored: Vec<bool> = (0..p.len()).filter(|&i| exposed[i]).map(|i| dot(normals[i], truth[i]) > 0.0).collect();
    let good = scored.iter().filter(|&&g| g).count() as f64 / scored.len() as f64;
    assert!(good >= 0.995, "{good}");
}

#[test]
fn a_face_lying_partly_on_another_body_keeps_its_own_sign() {
    // A block standing half over the edge of a plate, both sampled whole: the block's bottom face is one
    // flat sheet, coincident with the plate's top (opposite normals) where it lies on the plate and
    // exposed below where it overhangs. Patched together with the plate's top through the doubled half,
    // the overhang takes the plate's sign (upward); enclosed on both sides, the doubled half is patched
    // apart and the overhang keeps the sign its own view of the outside gives it.
    let mut rng = Rng(13);
    let (mut p, mut truth) = box_cloud([2.0, 2.0, 0.5], 1500.0, None, &mut rng);
    let (q, m) = box_cloud([1.0, 2.0, 0.4], 1500.0, None, &mut rng);
    p.extend(q.into_iter().map(|q| [q[0] + 1.0, q[1], q[2] + 0.45]));
    truth.extend(m);
    let on_contact_plane = |q: Vec3| (q[2] - 0.25).abs() < 1e-4 && q[0] > 0.5;
    let doubled = |q: Vec3| on_contact_plane(q) && q[0] < 1.0;
    let overhang = |q: Vec3| on_contact_plane(q) && q[0] > 1.0;
    let mut normals = scrambled(&truth, &mut rng);
    orient_consistent(&p, &mut normals, None);
    let share = |keep: &dyn Fn(Vec3) -> bool| {
        let scored: Vec<bool> = (0..p.len()).filter(|&i| keep(p[i])).map(|i| dot(normals[i], truth[i]) > 0.0).collect();
        scored.iter().filter(|&&g| g).count() as f64 / scored.len() as f64
    };
    let (under, exposed) = (share(&overhang), share(&|q| !doubled(q)));
    assert!(under >= 0.99, "overhang {under}");
    assert!(exposed >= 0.995, "exposed {exposed}");
}

#[test]
fn a_walk_that_crosses_a_thin_floor_gives_no_verdict() {
    // On a huge cloud the grid is coarser than the sampling (here: cells of about 3 sampling distances,
    // as on a 1M-point CAD part), and a pocket floor 1.5 cells thick is solid in the grid. The floor's
    // top faces a cavity that no flood fill reaches; a walk down from it crosses the floor to the
    // outside below, which must not be read as "the outside is down there".
    let mut rng = Rng(12);
    let (p, truth, floor) = covered_pocket(0.6, 0.12, &mut rng);
    let graph = NeighbourGraph::build(&p, NEIGHBOURS, &Cancel::never()).unwrap();
    let sides = exterior::outside_sides_in(&p, &truth, &graph.knn, graph.k, 4600, 0.0, &Cancel::never()).unwrap().views;
    // A walk of fixed length would cross the floor and take the outside below for the floor's outside.
    let wrong_on_floor = floor.clone().filter(|&i| sides[i].outward() == Some(false)).count();
    assert_eq!(wrong_on_floor, 0, "of {} floor points", floor.len());
    assert!(sides.iter().all(|s| s.outward() != Some(false)), "a verdict pointed inside");
    let decided = sides.iter().filter(|s| s.outward() == Some(true)).count();
    assert!(decided as f64 > 0.2 * p.len() as f64, "{decided} of {}", p.len());
}

#[test]
fn the_outer_faces_of_a_plate_too_thin_for_the_grid_see_out_along_the_hull() {
    // 0.01 thick at ~0.026 sampling: solid in the grid, which gives no verdict; the two big faces lie on
    // the cloud's hull along ±z and get one each, pointing away from the plate.
    let mut rng = Rng(15);
    let (p, truth) = box_cloud([1.0, 1.0, 0.01], 1500.0, None, &mut rng);
    let normals = scrambled(&truth, &mut rng);
    let graph = NeighbourGraph::build(&p, NEIGHBOURS, &Cancel::never()).unwrap();
    let sides = exterior::outside_sides(&p, &normals, &graph.knn, graph.k, 0.0, &Cancel::never()).unwrap().views;
    let mut decided = 0;
    for ((side, n), t) in sides.iter().zip(&normals).zip(&truth) {
        if let Some(outward) = side.outward() {
            assert_eq!(outward, dot(*n, *t) > 0.0, "a verdict pointed inside");
            decided += 1;
        }
    }
    assert!(decided as f64 > 0.9 * p.len() as f64, "{decided} of {}", p.len());
}

#[test]
fn a_thin_plate_whose_rim_normals_point_inward_keeps_its_faces_outward() {
    // PCA mixes both faces on a plate's rim; propagation can leave those normals pointing inward. Each
    // adds (p − c)·n ≈ −0.5 to the divergence sum, each face point +0.015: the sum says "flip them all".
    // The faces are outermost along ±z (the plate is thicker than the band), and their normals say "keep".
    let mut rng = Rng(16);
    let (p, truth) = box_cloud([1.0, 1.0, 0.03], 1500.0, None, &mut rng);
    let normals: Vec<Vec3> = truth.iter().map(|t| if t[2] == 0.0 { t.map(|c| -c) } else { *t }).collect();
    let component = vec![0; p.len()];
    let mut by_divergence = normals.clone();
    orient_components_outward(&p, &mut by_divergence, &component, None, None);
    assert_eq!(
        by_divergence[0],
        normals[0].map(|c| -c),
        "the divergence sum must mislead here for this test to mean anything"
    );
    let mut by_hull = normals.clone();
    orient_components_outward(&p, &mut by_hull, &component, None, Some(exterior::HULL_BAND * 0.026));
    assert!(by_hull == normals);
}

#[test]
fn only_the_outside_side_of_a_closed_surface_gets_a_verdict() {
    let mut rng = Rng(9);
    let (p, truth) = box_cloud([1.0, 0.6, 0.8], 1500.0, None, &mut rng);
    let flipped: Vec<bool> = (0..p.len()).map(|_| rng.next() < 0.5).collect();
    let normals: Vec<Vec3> =
        truth.iter().zip(&flipped).map(|(&t, &f)| if f { [-t[0], -t[1], -t[2]] } else { t }).collect();
    let graph = NeighbourGraph::build(&p, NEIGHBOURS, &Cancel::never()).unwrap();
    let sides = exterior::outside_sides(&p, &normals, &graph.knn, graph.k, 0.0, &Cancel::never()).unwrap().views;
    let decided = sides.iter().filter(|s| s.outward().is_some()).count();
    assert!(decided as f64 >= 0.9 * p.len() as f64, "{decided} of {}", p.len());
    assert!(
        sides.iter().zip(&flipped).all(|(s, &f)| s.outward().is_none_or(|out| out != f)),
        "a verdict pointed inside"
    );

    // An open sheet has the outside on both sides: no verdict anywhere.
    let (p, normals) = box_cloud([1.0, 1.0, 0.0], 1500.0, None, &mut rng);
    let graph = NeighbourGraph::build(&p, NEIGHBOURS, &Cancel::never()).unwrap();
    assert!(
        exterior::outside_sides(&p, &normals, &graph.knn, graph.k, 0.0, &Cancel::never())
            .unwrap()
            .views
            .iter()
            .all(|s| s.outward().is_none())
    );
}

#[test]
fn reusing_known_neighbours_gives_the_same_answer() {
    let mut rng = Rng(10);
    let (p, truth) = box_cloud([1.0, 0.7, 0.4], 1500.0, Some(0.15), &mut rng);
    let input = scrambled(&truth, &mut rng);
    let (mut searched, mut reused) = (input.clone(), input);
    orient_consistent(&p, &mut searched, None);
    let known = all_nearest(&p, &KnnIndex::new(&p), 15);
    orient_consistent_with(&p, &mut reused, None, Some(known), &Cancel::never()).unwrap();
    assert!(searched == reused);
}

#[test]
fn viewpoint_orientation_faces_the_sensor() {
    let mut rng = Rng(6);
    let (p, mut n) = box_cloud([1.0, 1.0, 0.0], 500.0, None, &mut rng);
    orient_towards_viewpoint(&p, &mut n, [0.3, -0.2, 5.0]);
    assert!(n.iter().all(|m| m[2] > 0.0));
    orient_towards_viewpoint(&p, &mut n, [0.0, 0.0, -5.0]);
    assert!(n.iter().all(|m| m[2] < 0.0));
}

#[test]
fn orientation_never_changes_the_unoriented_direction() {
    // Property over many random clouds and normals: each output is ±its input, bit for bit.
    let mut rng = Rng(7);
    for case in 0..20 {
        let count = 2 + case * 37;
        let points: Vec<Vec3> = (0..count).map(|_| [rng.next(), rng.next(), rng.next() * 0.1]).collect();
        let input: Vec<Vec3> = (0..count)
            .map(|_| {
                let v = [rng.next() - 0.5, rng.next() - 0.5, rng.next() - 0.5];
                let l = dot(v, v).sqrt().max(1e-6);
                [v[0] / l, v[1] / l, v[2] / l]
            })
            .collect();
        let sharp: Vec<f32> = (0..count).map(|_| rng.next()).collect();
        let mut out = input.clone();
        orient_consistent(&points, &mut out, Some(&sharp));
        for (o, i) in out.iter().zip(&input) {
            assert!(o == i || *o == [-i[0], -i[1], -i[2]], "{o:?} is not ±{i:?}");
        }
    }
}

#[test]
fn tiny_clouds_do_not_panic() {
    let mut none: Vec<Vec3> = vec![];
    orient_consistent(&[], &mut none, None);
    let mut one = vec![[0.0, 0.0, 1.0]];
    orient_consistent(&[[0.0; 3]], &mut one, None);
    let mut same = vec![[0.0, 0.0, 1.0]; 3];
    orient_consistent(&[[0.0; 3]; 3], &mut same, None);
}

#[test]
fn a_cloud_far_wider_than_its_sampling_gets_a_coarser_grid_that_covers_it() {
    // A patch sampled at 1e-12 and one point 1e14 away: 1e26 spacings across, more cells per axis than a
    // usize counts. The grid coarsens until it fits, and still covers the whole extent with its padding.
    for (extent, spacing) in [([1e14f32, 1e-6, 1e-6], 1e-12f32), ([3.0e38, 3.0e38, 3.0e38], 1e-30), ([1.0; 3], 0.01)] {
        let (cell, dims) = exterior::grid_dims(extent, spacing, exterior::MAX_CELLS).expect("a grid");
        assert!(dims.iter().map(|&d| d as f64).product::<f64>() <= exterior::MAX_CELLS as f64, "{dims:?}");
        for (e, d) in extent.iter().zip(dims) {
            assert!(
                d >= 1 + 2 * exterior::PAD && (d - 2 * exterior::PAD) as f64 * cell as f64 >= *e as f64,
                "{e} in {d} cells of {cell}"
            );
        }
    }
}

/// `points` moved by isotropic Gaussian noise of `sigma` per coordinate.
fn with_noise(points: &[Vec3], sigma: f32, rng: &mut Rng) -> Vec<Vec3> {
    let mut gauss = || {
        let (u, v) = (rng.next().max(1e-7), rng.next());
        (-2.0 * u.ln()).sqrt() * (std::f32::consts::TAU * v).cos()
    };
    points.iter().map(|p| p.map(|c| c + sigma * gauss())).collect()
}

/// Orients scrambled `truth` normals and returns (outward share, confidences of the inward points, of the rest).
fn oriented_with_confidence(points: &[Vec3], truth: &[Vec3], rng: &mut Rng) -> (f64, Vec<f32>, Vec<f32>) {
    let mut normals = scrambled(truth, rng);
    let confidence = orient_consistent(points, &mut normals, None);
    assert_eq!(confidence.len(), points.len());
    assert!(confidence.iter().all(|c| (0.0..=1.0).contains(c)), "confidences in [0, 1]");
    let (mut inward, mut outward) = (Vec::new(), Vec::new());
    for ((n, t), &c) in normals.iter().zip(truth).zip(&confidence) {
        if dot(*n, *t) > 0.0 { outward.push(c) } else { inward.push(c) }
    }
    (outward.len() as f64 / points.len() as f64, inward, outward)
}

fn share_below(confidence: &[f32], threshold: f32) -> f64 {
    confidence.iter().filter(|&&c| c < threshold).count() as f64 / confidence.len().max(1) as f64
}

#[test]
fn closed_surfaces_are_oriented_with_confidence() {
    let mut rng = Rng(11);
    let (p, n) = box_cloud([1.0, 1.0, 1.0], 1500.0, None, &mut rng);
    let (outward, _, confidence) = oriented_with_confidence(&p, &n, &mut rng);
    assert!(outward >= 0.995);
    assert!(share_below(&confidence, 0.5) < 0.01, "{} of the cube's points flagged", share_below(&confidence, 0.5));
    let (p, n) = sphere_cloud(5000, &mut rng);
    let (_, _, confidence) = oriented_with_confidence(&p, &n, &mut rng);
    assert!(share_below(&confidence, 0.5) < 0.01, "{} of the sphere's points flagged", share_below(&confidence, 0.5));
}

#[test]
fn a_noisy_solid_keeps_its_confidence() {
    let mut rng = Rng(12);
    // Spacing h ≈ 0.013; noise of half of it.
    let (p, n) = box_cloud([1.0, 1.0, 1.0], 1500.0, None, &mut rng);
    let p = with_noise(&p, 0.0065, &mut rng);
    let (outward, _, confidence) = oriented_with_confidence(&p, &n, &mut rng);
    assert!(outward >= 0.98, "{outward}");
    assert!(share_below(&confidence, 0.5) < 0.05, "{} flagged", share_below(&confidence, 0.5));
}

#[test]
fn a_plate_thinner_than_its_noise_is_flagged_not_answered_silently() {
    let mut rng = Rng(13);
    // The two sides 0.004 apart under noise of 0.0065: one sheet whose points' true sides alternate at random.
    let (p, n) = box_cloud([1.0, 1.0, 0.004], 1500.0, None, &mut rng);
    let p = with_noise(&p, 0.0065, &mut rng);
    let (outward, inward, _) = oriented_with_confidence(&p, &n, &mut rng);
    assert!(outward < 0.9, "no orientation can tell these sides apart: {outward}");
    assert!(share_below(&inward, 0.5) >= 0.9, "{} of the inward points flagged", share_below(&inward, 0.5));
}

#[test]
fn viewpoint_confidence_is_how_squarely_a_normal_faces_the_sensor() {
    let p = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]];
    let mut n = [[0.0, 0.0, -1.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]];
    let confidence = orient_towards_viewpoint(&p, &mut n, [0.0, 0.0, 2.0]);
    assert_eq!(n, [[0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [-1.0, 0.0, 0.0]]);
    assert!((confidence[0] - 1.0).abs() < 1e-6);
    assert!((confidence[1] - 2.0 / 5f32.sqrt()).abs() < 1e-6, "{confidence:?}");
    assert!((confidence[2] - 2.0 / 8f32.sqrt()).abs() < 1e-6, "{confidence:?}");
    let tangent = orient_towards_viewpoint(&[[0.0; 3]], &mut [[1.0, 0.0, 0.0]], [0.0, 0.0, 2.0]);
    assert_eq!(tangent, [0.0]);
}

/// Orients scrambled `truth` normals with `sharp` labels and returns the outward share.
fn outward_with_labels(points: &[Vec3], truth: &[Vec3], sharp: SharpLabels, rng: &mut Rng) -> (Vec<Vec3>, f64) {
    let mut normals = scrambled(truth, rng);
    orient_consistent_with(points, &mut normals, Some(sharp), None, &Cancel::never()).unwrap();
    let good = normals.iter().zip(truth).filter(|(n, t)| dot(**n, **t) > 0.0).count();
    (normals, good as f64 / points.len() as f64)
}

#[test]
fn a_noisy_cloud_is_read_through_its_noisy_labels_and_a_clean_one_through_its_clean_ones() {
    let mut rng = Rng(14);
    // 1500 points per unit area: spacing h ≈ 0.026, and noise of half of it, which orientation reads as noise.
    let (clean, truth) = box_cloud([1.0, 1.0, 1.0], 1500.0, None, &mut rng);
    let noisy = with_noise(&clean, 0.013, &mut rng);
    let (none, all) = (vec![0.0; clean.len()], vec![1.0; clean.len()]);
    for (points, read, unread) in [(&clean, &none, &all), (&noisy, &none, &all)] {
        let labels = if points == &clean {
            SharpLabels { clean: read, noisy: unread }
        } else {
            SharpLabels { clean: unread, noisy: read }
        };
        let (by_both, _) = outward_with_labels(points, &truth, labels, &mut Rng(15));
        let (by_read, _) = outward_with_labels(points, &truth, SharpLabels::same(read), &mut Rng(15));
        let differ = by_both.iter().zip(&by_read).filter(|(a, b)| a != b).count();
        assert_eq!(differ, 0, "{differ} of {} normals differ (noisy: {})", points.len(), points != &clean);
    }
}

#[test]
fn pca_labels_of_a_noisy_part_leave_orientation_edges_to_trust() {
    use crate::geometry::pca::{PcaParams, noise_aware_threshold, pca, sharp_probability};
    // Spacing h ≈ 0.026 (1500 points per unit area); noise of half of it lifts every point's surface variation over
    // the fixed threshold, which then calls the whole cloud sharp. Read so, these parts orient anywhere from 0.2 to
    // 0.96 from one draw of the noise to the next; through the noise-aware labels they hold.
    for seed in 16..22 {
        let mut rng = Rng(seed);
        let plate = box_cloud([1.0, 1.0, 0.06], 1500.0, None, &mut rng);
        let (stacked, stacked_truth, _) = stacked_boxes(&mut rng);
        for (name, (p, truth), least) in [("plate", plate, 0.9), ("stacked boxes", (stacked, stacked_truth), 0.95)] {
            let p = with_noise(&p, 0.013, &mut rng);
            let params = PcaParams::default();
            let out = pca(&p, &KnnIndex::new(&p), params.k);
            let labels = |t: f32| out.surface_variation.iter().map(|&s| sharp_probability(s, t)).collect::<Vec<f32>>();
            let fixed = labels(params.sharp_threshold);
            let aware = labels(noise_aware_threshold(&out.surface_variation, &params));
            let sharp_share = fixed.iter().filter(|&&s| s >= 0.5).count() as f64 / fixed.len() as f64;
            assert!(sharp_share > 0.9, "the fixed threshold calls {sharp_share} of the noisy {name} sharp");
            // pca's normals, with the truth's signs (scrambled again before orienting).
            let unoriented: Vec<Vec3> = out
                .normals
                .iter()
                .zip(&truth)
                .map(|(&n, &t)| if dot(n, t) < 0.0 { n.map(|c| -c) } else { n })
                .collect();
            let labels = SharpLabels { clean: &fixed, noisy: &aware };
            let (_, outward) = outward_with_labels(&p, &unoriented, labels, &mut rng);
            assert!(outward >= least, "{name}, seed {seed}: {outward}");
        }
    }
}
