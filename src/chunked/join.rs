//! The signs of the chunks joined: every chunk orients its components alone (outward where the whole cloud's view
//! from outside says), and where two chunks read the same points — one's own, the other's halo — the two signs they
//! gave each point vote on whether their components agree. Components join strongest vote first (a parity
//! union-find, as Kruskal's algorithm), and each joined group takes the sign that most of its points' views of the
//! outside agree with.

use rustc_hash::FxHashMap as HashMap;

use crate::geometry::orient::ComponentViews;

/// A component of one chunk, numbered over all chunks.
pub type Unit = u32;

/// What the halos say, summed per pair of units: points signed alike less points signed apart.
#[derive(Default)]
pub struct Votes {
    net: HashMap<(Unit, Unit), i64>,
}

impl Votes {
    /// One point that unit `a` (its halo's) and unit `b` (its owner's) signed `alike` or not.
    pub fn add(&mut self, a: Unit, b: Unit, alike: bool) {
        if a == b {
            return;
        }
        *self.net.entry((a.min(b), a.max(b))).or_default() += if alike { 1 } else { -1 };
    }

    pub fn pairs(&self) -> usize {
        self.net.len()
    }
}

/// Union-find over units with each unit's sign relative to its root.
struct Parity {
    parent: Vec<Unit>,
    flipped: Vec<bool>,
}

impl Parity {
    fn new(n: usize) -> Self {
        Self { parent: (0..n as Unit).collect(), flipped: vec![false; n] }
    }

    /// The root of `u` and whether `u` is flipped relative to it.
    fn find(&mut self, u: Unit) -> (Unit, bool) {
        let mut path = Vec::new();
        let mut at = u;
        while self.parent[at as usize] != at {
            path.push(at);
            at = self.parent[at as usize];
        }
        // Compress: each unit on the path points at the root, with its parity to it.
        let root = at;
        let mut parity = false;
        for &v in path.iter().rev() {
            parity ^= self.flipped[v as usize];
            self.flipped[v as usize] = parity;
            self.parent[v as usize] = root;
        }
        (root, if path.is_empty() { false } else { self.flipped[u as usize] })
    }
}

/// Which units to flip: `views[u]` is unit `u`'s outside views as it was oriented, `size[u]` its own points.
pub fn flips(views: &[ComponentViews], size: &[u64], votes: &Votes) -> Vec<bool> {
    let n = views.len();
    let mut edges: Vec<(&(Unit, Unit), &i64)> = votes.net.iter().filter(|(_, v)| **v != 0).collect();
    // Strongest first; ties in a fixed order, so that a run decides the same way every time.
    edges.sort_unstable_by(|a, b| b.1.abs().cmp(&a.1.abs()).then(a.0.cmp(b.0)));
    let mut forest = Parity::new(n);
    for (&(a, b), &net) in edges {
        let ((ra, pa), (rb, pb)) = (forest.find(a), forest.find(b));
        if ra == rb {
            continue;
        }
        // a and b agree when net > 0: b's root is flipped relative to a's root by pa ^ pb ^ (they disagree).
        forest.parent[rb as usize] = ra;
        forest.flipped[rb as usize] = pa ^ pb ^ (net < 0);
    }
    // Each group's verdict: its points' views, each unit's counted with the sign it takes in the group.
    let mut evidence = vec![0i64; n];
    let mut largest: Vec<Option<(u64, bool)>> = vec![None; n];
    let parity: Vec<(Unit, bool)> = (0..n as Unit).map(|u| forest.find(u)).collect();
    for (u, &(root, flipped)) in parity.iter().enumerate() {
        let v = views[u].outward as i64 - views[u].inward as i64;
        evidence[root as usize] += if flipped { -v } else { v };
        let l = &mut largest[root as usize];
        if l.is_none_or(|(s, _)| size[u] > s) {
            *l = Some((size[u], flipped));
        }
    }
    parity
        .iter()
        .map(|&(root, flipped)| {
            // With no view at all, the group keeps the sign its largest unit gave itself.
            let root_flips = match evidence[root as usize] {
                0 => largest[root as usize].is_some_and(|(_, f)| f),
                e => e < 0,
            };
            root_flips ^ flipped
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn views(outward: u64, inward: u64) -> ComponentViews {
        ComponentViews { outward, inward }
    }

    #[test]
    fn a_unit_without_views_takes_its_sign_from_the_units_its_halo_agrees_with() {
        // 0 saw outside as oriented; 1 saw nothing and signed its shared points against 0; 2 agrees with 1.
        let mut votes = Votes::default();
        for _ in 0..50 {
            votes.add(1, 0, false);
            votes.add(2, 1, true);
        }
        votes.add(2, 0, true); // one stray point says otherwise, and is outvoted
        let f = flips(&[views(100, 0), views(0, 0), views(0, 0)], &[100, 100, 100], &votes);
        assert_eq!(f, vec![false, true, true]);
    }

    #[test]
    fn a_group_follows_the_views_of_most_of_its_points() {
        let mut votes = Votes::default();
        for _ in 0..10 {
            votes.add(0, 1, true);
        }
        // Unit 0 was oriented against most of its views, unit 1 slightly with them: the group flips.
        let f = flips(&[views(10, 500), views(30, 0), views(0, 0)], &[500, 30, 7], &votes);
        assert_eq!(f, vec![true, true, false]);
    }
}
