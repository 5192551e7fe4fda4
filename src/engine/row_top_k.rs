//! `geoattn:RowTopK`, the networks' neighbour selection as an ONNX Runtime custom operator: the k largest
//! entries of every row of a score matrix, in no particular order. The networks choose each point's neighbours in
//! feature space this way, three times per patch over rows of a thousand scores; ONNX Runtime's TopK keeps a heap
//! per row, where a bound from block maxima leaves about k candidates per row, and a bisection over their bits
//! the k largest of those, without sorting anything.
//!
//! The model files keep ONNX TopK; the loader swaps the unsorted last-axis ones for this node
//! ([`super::graph_rewrite`]), which answers the same indices as ONNX Runtime's TopK, ties going to the lower index.

use multiversion::multiversion;
use multiversion::target::match_target;
use ort::operator::{ComputeContext, KernelContext};

use ort::value::TensorElementType::{Float32, Int64};

use super::custom_op::{Compute, CustomOp, Signature, fail, input, output};

/// Columns of the strided blocks whose maxima bound a row's k-th largest entry: block `c` holds entries `c`,
/// `c + STRIDE`, `c + 2 STRIDE`, ... (sixteen of a 2048-score row), so a neighbourhood's large scores, wherever they
/// sit in the row, fall into many blocks and the k-th largest block maximum lies close under the k-th largest entry.
const STRIDE: usize = 128;

/// The `k` largest of `row` by value, the lower index first among equals (NaN above every number, as
/// `f32::total_cmp` orders it), written to `values` / `indices` (length `k`) in index order. `scratch` is reused
/// between rows. `k` must be at most `row.len()`. Compiled for each instruction set and chosen by the CPU's; every
/// instruction set answers the same indices in the same order.
#[multiversion(targets = "simd")]
pub fn row_top_k(row: &[f32], k: usize, values: &mut [f32], indices: &mut [i64], scratch: &mut Scratch) {
    // How many of `keys` are at least `t` (a closure, so that it is compiled for this function's instruction set).
    let at_least = |keys: &[u32], t: u32| -> usize { keys.iter().map(|&key| (key >= t) as u32).sum::<u32>() as usize };
    // The largest `t` in `low..high` with at least `k` of `keys` at or above it, given that `low` has and `high`
    // has not; or, where one `t` has exactly `k` at or above it, that one (then no tie is left to break).
    let kth_largest = |keys: &[u32], mut low: u32, mut high: u64| -> (u32, bool) {
        while high - low as u64 > 1 {
            let mid = ((low as u64 + high) / 2) as u32;
            match at_least(keys, mid) {
                n if n == k => return (mid, true),
                n if n > k => low = mid,
                _ => high = mid as u64,
            }
        }
        (low, false)
    };
    let m = row.len();
    debug_assert!(k <= m && values.len() == k && indices.len() == k);
    if k == 0 {
        return;
    }
    let Scratch { keys, maxima, candidate_keys, candidates } = scratch;
    // The row as integers that order as `f32::total_cmp` does, and the maxima of its strided blocks (at least k
    // blocks: the k-th largest block maximum is a lower bound of the k-th largest entry, as k blocks hold an entry
    // at least that large).
    let stride = STRIDE.min(m).max(k);
    for buffer in [&mut *keys, &mut *candidate_keys, &mut *candidates] {
        if buffer.len() < m + 16 {
            buffer.resize(m + 16, 0);
        }
    }
    maxima.clear();
    maxima.resize(stride, 0);
    for (chunk_keys, chunk) in keys[..m].chunks_mut(stride).zip(row.chunks(stride)) {
        for ((key, max), &v) in chunk_keys.iter_mut().zip(maxima.iter_mut()).zip(chunk) {
            *key = ordered_bits(v);
            *max = (*max).max(*key);
        }
    }
    let low = maxima.iter().copied().min().unwrap_or(0);
    let top = maxima.iter().copied().max().unwrap_or(0);
    let (bound, _) = kth_largest(maxima, low, top as u64 + 1);
    // The entries at or above the bound, in index order.
    let len = match_target! {
        "x86_64+avx512f" => unsafe { at_or_above_avx512(&keys[..m], bound, candidate_keys, candidates) },
        _ => at_or_above(&keys[..m], bound, candidate_keys, candidates),
    };
    let (candidate_keys, candidates) = (&candidate_keys[..len], &candidates[..len]);
    // The k-th largest entry among them; entries above it are in, and of those equal to it the first ones, up to
    // k in all (all of them where the threshold has exactly k at or above it).
    let (threshold, exact) = if len == k { (bound, true) } else { kth_largest(candidate_keys, bound, top as u64 + 1) };
    let above = match threshold.checked_add(1) {
        Some(next) if !exact => at_least(candidate_keys, next),
        _ => 0,
    };
    let mut ties = k - above;
    let mut out = 0;
    for (&key, &j) in candidate_keys.iter().zip(candidates) {
        let take = key > threshold || (key == threshold && ties > 0);
        if take {
            ties -= (key == threshold) as usize;
            values[out] = row[j as usize];
            indices[out] = j as i64;
            out += 1;
            if out == k {
                break;
            }
        }
    }
    debug_assert_eq!(out, k);
}

/// Writes the keys at or above `bound` and their indices to the fronts of `to_keys` / `to_indices` (at least
/// as long as `keys`), in index order, and answers how many there are. Each sixteen keys are compared into a bit
/// mask first, so that the loop runs once a candidate, not once a key.
#[inline(always)]
fn at_or_above(keys: &[u32], bound: u32, to_keys: &mut [u32], to_indices: &mut [u32]) -> usize {
    let mut len = 0;
    for (first, chunk) in keys.chunks(16).enumerate() {
        let mut mask = chunk.iter().enumerate().fold(0u32, |mask, (j, &key)| mask | ((key >= bound) as u32) << j);
        while mask != 0 {
            let j = mask.trailing_zeros() as usize;
            to_keys[len] = chunk[j];
            to_indices[len] = (first * 16 + j) as u32;
            len += 1;
            mask &= mask - 1;
        }
    }
    len
}

/// `at_or_above` with AVX-512's compare into a mask and compress, sixteen keys an instruction; `to_keys` and
/// `to_indices` must be at least 16 longer than `keys` (each sixteen is stored whole, its kept ones first).
///
/// # Safety
/// The CPU must have AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn at_or_above_avx512(keys: &[u32], bound: u32, to_keys: &mut [u32], to_indices: &mut [u32]) -> usize {
    use std::arch::x86_64::*;
    assert!(to_keys.len() >= keys.len() + 16 && to_indices.len() >= keys.len() + 16);
    let bound = _mm512_set1_epi32(bound as i32);
    let sixteen = _mm512_set1_epi32(16);
    let mut indices = _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
    let mut len = 0;
    for chunk in keys.chunks(16) {
        let lanes = ((1u32 << chunk.len()) - 1) as u16;
        // SAFETY: the load reads the chunk's lanes only; the stores write 16 lanes from `len`, within both outputs
        // as `len + 16 <= keys.len() + 16`.
        unsafe {
            let chunk_keys = _mm512_maskz_loadu_epi32(lanes, chunk.as_ptr() as *const i32);
            let kept = _mm512_mask_cmpge_epu32_mask(lanes, chunk_keys, bound);
            _mm512_storeu_si512(to_keys.as_mut_ptr().add(len) as *mut _, _mm512_maskz_compress_epi32(kept, chunk_keys));
            _mm512_storeu_si512(to_indices.as_mut_ptr().add(len) as *mut _, _mm512_maskz_compress_epi32(kept, indices));
            len += kept.count_ones() as usize;
        }
        indices = _mm512_add_epi32(indices, sixteen);
    }
    len
}

/// Buffers `row_top_k` reuses from row to row.
#[derive(Debug, Default)]
pub struct Scratch {
    keys: Vec<u32>,
    maxima: Vec<u32>,
    candidate_keys: Vec<u32>,
    candidates: Vec<u32>,
}

/// `v`'s bits mapped so that unsigned order is `f32::total_cmp`'s order.
#[inline]
fn ordered_bits(v: f32) -> u32 {
    // Negative: all bits flipped; otherwise the sign bit set (a mask from the sign, without a branch).
    let b = v.to_bits();
    b ^ (((b as i32) >> 31) as u32 | 0x8000_0000)
}

/// ONNX TopK's signature, largest along the last axis, unsorted: X float32 [..., M], K int64 [1] -> values
/// float32 [..., K], indices int64 [..., K].
pub struct RowTopK;

impl RowTopK {
    /// The operator's node type (which [`super::graph_rewrite`] writes) and types.
    pub const SIGNATURE: Signature =
        Signature { name: "RowTopK", inputs: &[Float32, Int64], outputs: &[Float32, Int64] };
}

impl CustomOp for RowTopK {
    fn signature(&self) -> Signature {
        Self::SIGNATURE
    }

    fn kernel(&self, _: &KernelContext<'_>) -> Result<Compute, String> {
        let mut scratch = Scratch::default();
        Ok(Box::new(move |ctx: &ComputeContext| {
            let (scores, k) = (input(ctx, 0)?, input(ctx, 1)?);
            let (_, k) = k.try_extract_tensor::<i64>()?;
            let (shape, data) = scores.try_extract_tensor::<f32>()?;
            let m = shape.last().copied().unwrap_or(0);
            let k = match k {
                &[k] if k >= 0 && k <= m => k as usize,
                other => return Err(fail(format!("K {other:?} for rows of {m}"))),
            };
            let mut out_shape = shape.to_vec();
            *out_shape.last_mut().expect("rows have an axis") = k as i64;
            let mut values = output(ctx, 0, out_shape.clone())?;
            let mut indices = output(ctx, 1, out_shape)?;
            if k == 0 {
                return Ok(());
            }
            let (_, values) = values.try_extract_tensor_mut::<f32>()?;
            let (_, indices) = indices.try_extract_tensor_mut::<i64>()?;
            let rows = data.chunks_exact(m as usize).zip(values.chunks_exact_mut(k)).zip(indices.chunks_exact_mut(k));
            for ((row, v), i) in rows {
                row_top_k(row, k, v, i, &mut scratch);
            }
            Ok(())
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The k largest by a full sort: value descending, then index ascending.
    fn sorted_top(row: &[f32], k: usize) -> Vec<i64> {
        let mut order: Vec<usize> = (0..row.len()).collect();
        order.sort_by(|&a, &b| row[b].total_cmp(&row[a]).then(a.cmp(&b)));
        let mut top: Vec<i64> = order[..k].iter().map(|&j| j as i64).collect();
        top.sort_unstable();
        top
    }

    fn top(row: &[f32], k: usize) -> (Vec<f32>, Vec<i64>) {
        let (mut v, mut i) = (vec![0.0; k], vec![0; k]);
        row_top_k(row, k, &mut v, &mut i, &mut Scratch::default());
        (v, i)
    }

    #[test]
    fn the_k_largest_of_every_row() {
        for (m, k) in [(1024, 16), (1000, 16), (300, 7), (64, 64), (17, 1), (5, 3)] {
            let data = crate::test_rng::centred(40 * m, 0x9e3779b97f4a7c15 ^ m as u64);
            for row in data.chunks_exact(m) {
                let (values, indices) = top(row, k);
                let mut got = indices.clone();
                got.sort_unstable();
                assert_eq!(got, sorted_top(row, k), "m {m}, k {k}");
                for (v, &j) in values.iter().zip(&indices) {
                    assert_eq!(v.to_bits(), row[j as usize].to_bits());
                }
            }
        }
    }

    #[test]
    fn however_the_large_entries_are_placed() {
        // Ascending (every block beats the last), descending (all in the first blocks), and clustered scores
        // (-distance on a grid in raster order, as a patch's neighbours sit together), with ties.
        let m = 1024;
        let grid: Vec<(f32, f32)> = (0..m).map(|j| ((j % 32) as f32, (j / 32) as f32)).collect();
        for i in [0usize, 33, 500, 1023] {
            let clustered: Vec<f32> =
                grid.iter().map(|q| -((grid[i].0 - q.0).powi(2) + (grid[i].1 - q.1).powi(2))).collect();
            let ascending: Vec<f32> = (0..m).map(|j| (j / 3) as f32).collect();
            let descending: Vec<f32> = (0..m).map(|j| -((j / 5) as f32)).collect();
            for (name, row) in [("clustered", clustered), ("ascending", ascending), ("descending", descending)] {
                for k in [1, 16, 64] {
                    let (_, mut indices) = top(&row, k);
                    indices.sort_unstable();
                    assert_eq!(indices, sorted_top(&row, k), "{name}, k {k}");
                }
            }
        }
    }

    #[test]
    fn every_instruction_set_keeps_the_same_candidates() {
        let keys: Vec<u32> = crate::test_rng::centred(1000, 11).iter().map(|&v| ordered_bits(v)).collect();
        for len in [0, 1, 15, 16, 17, 999, 1000] {
            for bound in [0, ordered_bits(0.0), ordered_bits(0.4), u32::MAX] {
                let keys = &keys[..len];
                let mut portable = (vec![0; len + 16], vec![0; len + 16]);
                let n = at_or_above(keys, bound, &mut portable.0, &mut portable.1);
                let want: Vec<u32> = (0..len as u32).filter(|&j| keys[j as usize] >= bound).collect();
                assert_eq!(portable.1[..n], want[..]);
                #[cfg(target_arch = "x86_64")]
                if std::arch::is_x86_feature_detected!("avx512f") {
                    let mut wide = (vec![0; len + 16], vec![0; len + 16]);
                    let w = unsafe { at_or_above_avx512(keys, bound, &mut wide.0, &mut wide.1) };
                    assert_eq!((&wide.0[..w], &wide.1[..w]), (&portable.0[..n], &portable.1[..n]));
                }
            }
        }
    }

    #[test]
    fn ties_go_to_the_lower_index() {
        // Many equal scores (a flat face's points): the first k of them, as ONNX TopK picks.
        let mut row = vec![0.25f32; 100];
        row[70] = 1.0;
        let (_, mut indices) = top(&row, 5);
        indices.sort_unstable();
        assert_eq!(indices, vec![0, 1, 2, 3, 70]);
    }

    #[test]
    fn negative_infinite_and_nan_scores_order_as_total_cmp() {
        let row = [-1.0, f32::NEG_INFINITY, -0.0, 0.0, f32::INFINITY, f32::NAN, -3.0, 2.0];
        let (_, mut indices) = top(&row, 4);
        indices.sort_unstable();
        assert_eq!(indices, vec![3, 4, 5, 7]);
        assert_eq!(sorted_top(&row, 4), vec![3, 4, 5, 7]);
    }
}
