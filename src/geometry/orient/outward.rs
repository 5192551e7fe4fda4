//! The outward decision for components whose sign the view from outside did not settle.

use super::{Vec3, dot, exterior, neg};

/// Flips whole components, except the one already `settled` by the view from outside, so that their
/// normals point away from the component where it is outermost.
///
/// Along each of 26 directions, the points of a component within `band` of its extreme lie on its convex
/// hull, where an outward normal has a positive component along the direction: their `n·d` are summed over
/// all directions. This holds on thin plates, where the divergence theorem (`Σ (p − centroid)·n`,
/// proportional to the enclosed volume for a closed surface) is swamped by the few normals that PCA mixes
/// from both faces; the divergence sign is kept for components whose extremes say nothing (and when the
/// sampling distance, hence `band`, is unknown).
///
/// Returns each component's confidence in the decision ([`Summed::confidence`]; 1 for the settled component,
/// which is not decided here).
pub(super) fn orient_components_outward(
    points: &[Vec3],
    normals: &mut [Vec3],
    component: &[u32],
    settled: Option<u32>,
    band: Option<f32>,
) -> Vec<f32> {
    let count = component.iter().max().map_or(0, |&c| c as usize + 1);
    // The component the outside settled has its sign; only the others are looked at.
    let unsettled: Vec<(Vec3, Vec3, usize)> = points
        .iter()
        .zip(normals.iter())
        .zip(component)
        .filter(|(_, c)| Some(**c) != settled)
        .map(|((p, n), &c)| (*p, *n, c as usize))
        .collect();
    if unsettled.is_empty() {
        return vec![1.0; count];
    }
    let flux = divergence(&unsettled, count);
    let vote = band.map(|band| {
        let directions = exterior::hull_directions();
        let mut extreme = vec![f32::NEG_INFINITY; count * directions.len()];
        for &(p, _, c) in &unsettled {
            for (e, d) in extreme[c * directions.len()..][..directions.len()].iter_mut().zip(&directions) {
                *e = e.max(dot(p, *d));
            }
        }
        let mut vote = vec![Summed::default(); count];
        for &(p, n, c) in &unsettled {
            for (e, d) in extreme[c * directions.len()..][..directions.len()].iter().zip(&directions) {
                if dot(p, *d) >= e - band {
                    vote[c].add(dot(n, *d) as f64);
                }
            }
        }
        vote
    });
    let decided: Vec<Summed> =
        (0..count).map(|c| vote.as_ref().map(|v| v[c]).filter(|v| v.sum != 0.0).unwrap_or(flux[c])).collect();
    if tracing::enabled!(tracing::Level::DEBUG) {
        // The components' sizes are counted for the log alone: only when it is written.
        let mut sizes = vec![0usize; count];
        for &(_, _, c) in &unsettled {
            sizes[c] += 1;
        }
        for (c, d) in decided.iter().enumerate().filter(|&(c, _)| sizes[c] * 100 >= points.len()) {
            tracing::debug!(
                points = sizes[c],
                sum = d.sum,
                weight = d.weight,
                terms = d.terms,
                "component outward test"
            );
        }
    }
    for (n, &c) in normals.iter_mut().zip(component) {
        if decided[c as usize].sum < 0.0 && Some(c) != settled {
            neg(n);
        }
    }
    decided.iter().enumerate().map(|(c, d)| if Some(c as u32) == settled { 1.0 } else { d.confidence() }).collect()
}

/// Terms summed with their magnitudes, in f64 (a component's sum runs over all its points).
#[derive(Debug, Clone, Copy, Default)]
struct Summed {
    sum: f64,
    weight: f64,
    terms: u32,
}

impl Summed {
    fn add(&mut self, term: f64) {
        self.sum += term;
        self.weight += term.abs();
        self.terms += 1;
    }

    /// How far the terms agree on the sum's sign, shrunk towards 0 where they are few (one term: ½).
    fn confidence(self) -> f32 {
        if self.weight == 0.0 {
            return 0.0;
        }
        (self.sum.abs() / self.weight * self.terms as f64 / (self.terms as f64 + 1.0)) as f32
    }
}

/// Per component, `Σ (p − centroid)·n` over the `(point, normal, component)` triples.
fn divergence(points: &[(Vec3, Vec3, usize)], count: usize) -> Vec<Summed> {
    let mut centroid = vec![[0f64; 4]; count];
    for &(p, _, c) in points {
        let acc = &mut centroid[c];
        for a in 0..3 {
            acc[a] += p[a] as f64;
        }
        acc[3] += 1.0;
    }
    let mut flux = vec![Summed::default(); count];
    for &(p, n, c) in points {
        let m = centroid[c];
        let rel = [p[0] as f64 - m[0] / m[3], p[1] as f64 - m[1] / m[3], p[2] as f64 - m[2] / m[3]];
        flux[c].add(rel[0] * n[0] as f64 + rel[1] * n[1] as f64 + rel[2] * n[2] as f64);
    }
    flux
}
