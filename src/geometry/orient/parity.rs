//! Union-find over the points (stage 1) and over the patches (stage 2) of consistent orientation.

/// Union-find whose links carry a parity: whether a node's normal must be flipped relative to its
/// parent's for the two to be consistent.
pub(super) struct ParityForest {
    pub(super) parent: Vec<u32>,
    flip: Vec<bool>,
    pub(super) size: Vec<u32>,
}

impl ParityForest {
    pub(super) fn new(n: usize) -> Self {
        Self { parent: (0..n as u32).collect(), flip: vec![false; n], size: vec![1; n] }
    }

    fn whole(&mut self) -> ForestPart<'_> {
        ForestPart { start: 0, parent: &mut self.parent, flip: &mut self.flip, size: &mut self.size }
    }

    /// The forest cut at `bounds` (ascending, from 0 to the node count) into parts that can be worked on in
    /// parallel, as long as every link stays within one part.
    pub(super) fn parts(&mut self, bounds: &[usize]) -> Vec<ForestPart<'_>> {
        let (mut parent, mut flip, mut size) = (&mut self.parent[..], &mut self.flip[..], &mut self.size[..]);
        bounds
            .windows(2)
            .map(|w| {
                let len = w[1] - w[0];
                let (p, rest_p) = std::mem::take(&mut parent).split_at_mut(len);
                let (f, rest_f) = std::mem::take(&mut flip).split_at_mut(len);
                let (s, rest_s) = std::mem::take(&mut size).split_at_mut(len);
                (parent, flip, size) = (rest_p, rest_f, rest_s);
                ForestPart { start: w[0], parent: p, flip: f, size: s }
            })
            .collect()
    }

    pub(super) fn find(&mut self, i: usize) -> (usize, bool) {
        self.whole().find(i)
    }

    pub(super) fn union(&mut self, i: usize, j: usize, flip: bool) {
        self.whole().union(i, j, flip)
    }
}

/// The nodes `start..start + parent.len()` of a [`ParityForest`], indexed as in the whole forest; links
/// from them lead only to nodes of the same part.
pub(super) struct ForestPart<'a> {
    pub(super) start: usize,
    pub(super) parent: &'a mut [u32],
    flip: &'a mut [bool],
    size: &'a mut [u32],
}

impl ForestPart<'_> {
    pub(super) fn contains(&self, i: usize) -> bool {
        i >= self.start && i - self.start < self.parent.len()
    }

    /// Root of `i` and whether `i` is flipped relative to it (with path compression).
    pub(super) fn find(&mut self, i: usize) -> (usize, bool) {
        let s = self.start;
        let p = self.parent[i - s] as usize;
        if p == i {
            return (i, false);
        }
        if self.parent[p - s] as usize == p {
            return (p, self.flip[i - s]);
        }
        let (mut root, mut parity) = (i, false);
        while self.parent[root - s] as usize != root {
            parity ^= self.flip[root - s];
            root = self.parent[root - s] as usize;
        }
        // Second walk: point every node on the path at the root, with its own parity to the root.
        let (mut node, mut remaining) = (i, parity);
        while node != root {
            let next = self.parent[node - s] as usize;
            let own = self.flip[node - s];
            self.parent[node - s] = root as u32;
            self.flip[node - s] = remaining;
            remaining ^= own;
            node = next;
        }
        (root, parity)
    }

    /// Records that `i` and `j` are consistent when `j` is flipped relative to `i` iff `flip`; changes
    /// nothing when they are already in one set.
    pub(super) fn union(&mut self, i: usize, j: usize, flip: bool) {
        let (fi, fj) = (self.find(i), self.find(j));
        self.join(fi, fj, flip);
    }

    /// [`union`](Self::union) from both points' `find` results; returns the updated `find` of the first.
    pub(super) fn join(&mut self, (ri, pi): (usize, bool), (rj, pj): (usize, bool), flip: bool) -> (usize, bool) {
        if ri == rj {
            return (ri, pi);
        }
        let s = self.start;
        let link = pi ^ pj ^ flip;
        if self.size[ri - s] >= self.size[rj - s] {
            self.parent[rj - s] = ri as u32;
            self.flip[rj - s] = link;
            self.size[ri - s] += self.size[rj - s];
            (ri, pi)
        } else {
            self.parent[ri - s] = rj as u32;
            self.flip[ri - s] = link;
            self.size[rj - s] += self.size[ri - s];
            (rj, pi ^ link)
        }
    }
}
