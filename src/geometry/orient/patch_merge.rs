//! Stage 2: patches merge greedily, strongest boundary first, by the summed votes of every edge between them.

use std::collections::BinaryHeap;

use rayon::prelude::*;
use rustc_hash::FxHashMap as HashMap;

use super::parity::ParityForest;

/// Merges the patches `0..out` and the outside (node `out`) by `votes` (`votes[a][b]`: the summed vote
/// between `a` and `b`, + for "consistent as they stand", − for "flip one"), strongest first, re-summing
/// the votes of a merged patch's boundaries; returns which node joined which, with its relative flip.
pub(super) fn merge_patches(mut votes: Vec<HashMap<u32, f32>>, out: usize) -> ParityForest {
    let mut patch_forest = ParityForest::new(out + 1);
    // Boundaries strongest first: the initial ones in one sorted list, re-summed ones in a heap, taken in the
    // order one heap holding both would give (the heap stays small: popping one of every boundary would be
    // most of the merge's work).
    let mut initial: Vec<(u32, u32, u32)> = votes
        .par_iter()
        .enumerate()
        .flat_map_iter(|(a, row)| {
            row.iter().filter(move |&(&b, _)| (a as u32) < b).map(move |(&b, &v)| (v.abs().to_bits(), a as u32, b))
        })
        .collect();
    initial.par_sort_unstable_by(|x, y| y.cmp(x));
    let mut initial = initial.into_iter().peekable();
    let mut heap: BinaryHeap<(u32, u32, u32)> = BinaryHeap::new();
    let mut alive = vec![true; out + 1];
    loop {
        let strongest = match (initial.peek(), heap.peek()) {
            (Some(i), Some(h)) if h > i => heap.pop(),
            (Some(_), _) => initial.next(),
            (None, _) => heap.pop(),
        };
        let Some((key, a, b)) = strongest else {
            break;
        };
        let (a, b) = (a as usize, b as usize);
        if !alive[a] || !alive[b] {
            continue;
        }
        let Some(&v) = votes[a].get(&(b as u32)) else {
            continue;
        };
        if v.abs().to_bits() != key {
            continue; // superseded by a re-summed vote
        }
        // Merge the patch with fewer neighbours into the other.
        let (keep, gone) = if votes[a].len() >= votes[b].len() { (a, b) } else { (b, a) };
        let flip = v < 0.0;
        patch_forest.union(keep, gone, flip);
        alive[gone] = false;
        let moved = std::mem::take(&mut votes[gone]);
        votes[keep].remove(&(gone as u32));
        for (c, w) in moved {
            let c = c as usize;
            if c == keep {
                continue;
            }
            let w = if flip { -w } else { w };
            votes[c].remove(&(gone as u32));
            let total = {
                let e = votes[keep].entry(c as u32).or_insert(0.0);
                *e += w;
                *e
            };
            votes[c].insert(keep as u32, total);
            heap.push((total.abs().to_bits(), keep.min(c) as u32, keep.max(c) as u32));
        }
    }
    patch_forest
}
