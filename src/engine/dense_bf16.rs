//! `geoattn:DenseBf16`, a dense layer — `Gemm` or `MatMul` by a weight matrix, its bias, and the `LeakyRelu` that
//! follows it where there is one — with its products in bfloat16 and its sums in float32: AVX-512 BF16's dot
//! product of bfloat16 pairs does twice the multiply-adds of a float32 FMA per instruction. The networks' layers
//! past their neighbour selections (the EdgeConvs' per-point products, the shared layer, the heads) run so on a CPU
//! that has the instructions, where the configuration allows it (`--dense-precision`); the products that choose
//! neighbours stay float32 ([`super::graph_rewrite`] rewrites only layers whose answer reaches the outputs
//! otherwise than through a selection).
//!
//! Each operand is rounded to the nearest bfloat16 (ties to even) and each pair of products summed exactly into a
//! float32 accumulator, pair after pair in order of depth. A CPU without AVX-512 BF16 computes the same sums with
//! float32 multiply-adds of the rounded operands (the loader does not rewrite for such a CPU; the path keeps the
//! operator defined everywhere).

use std::cell::RefCell;
use std::sync::OnceLock;

use ort::operator::{ComputeContext, KernelContext};
use ort::value::TensorElementType::Float32;

use super::blocks::{Disjoint, ForEachBlock, on_session_threads};
use super::custom_op::{Compute, CustomOp, Signature, fail, input, output, required_i64};
use super::product_max::{self, fold_max};
use super::tensor_shapes::batch_rows;

/// Output columns per panel: two AVX-512 registers of float32 accumulators.
const PANEL: usize = 32;
/// Rows per tile: 8 rows by 2 registers, 16 accumulators of the 32 registers.
const TILE_ROWS: usize = 8;
/// Rows per job of the session's threads.
const JOB_ROWS: usize = 64;

/// `value` rounded to the nearest bfloat16, ties to even (a NaN stays a NaN), as its 16 bits.
#[inline]
pub fn to_bf16(value: f32) -> u16 {
    let bits = value.to_bits();
    if value.is_nan() {
        return ((bits >> 16) | 0x40) as u16;
    }
    ((bits + 0x7fff + ((bits >> 16) & 1)) >> 16) as u16
}

#[inline]
fn from_bf16(half: u16) -> f32 {
    f32::from_bits((half as u32) << 16)
}

/// A weight matrix [depth, columns] packed for the kernel: panels of 32 columns, each a run of depth pairs, each
/// pair 32 words of two bfloat16 (`W[2p][c]` low, `W[2p + 1][c]` high), zero past the last column and depth.
#[derive(Debug, Default)]
pub struct Weights {
    data: Vec<u32>,
    depth: usize,
    columns: usize,
    /// Where the float32 weights it was packed from lie, and how it read them.
    source: Option<(usize, usize, usize, bool)>,
}

impl Weights {
    /// Packs `weights` as [`Weights::pack`] does, unless these are the very weights it holds already: the same
    /// buffer read the same way. The rewrite gives this kernel a weight only where it is an initializer, which
    /// ONNX Runtime keeps in one place, unchanged, for the session's life, so a node packs its weight once.
    pub fn pack_once(&mut self, weights: &[f32], depth: usize, columns: usize, transposed: bool) {
        let source = Some((weights.as_ptr() as usize, depth, columns, transposed));
        if self.source != source {
            self.pack(weights, depth, columns, transposed);
            self.source = source;
        }
    }

    /// Packs `weights`, [depth, columns] row-major, or [columns, depth] where `transposed` (Gemm's `transB`).
    pub fn pack(&mut self, weights: &[f32], depth: usize, columns: usize, transposed: bool) {
        debug_assert_eq!(weights.len(), depth * columns);
        let (pairs, panels) = (depth.div_ceil(2), columns.div_ceil(PANEL));
        let at = |d: usize, c: usize| {
            if d >= depth || c >= columns {
                return 0;
            }
            to_bf16(weights[if transposed { c * depth + d } else { d * columns + c }]) as u32
        };
        self.data.clear();
        self.data.reserve(panels * pairs * PANEL);
        for panel in 0..panels {
            for pair in 0..pairs {
                self.data
                    .extend((panel * PANEL..(panel + 1) * PANEL).map(|c| at(2 * pair, c) | at(2 * pair + 1, c) << 16));
            }
        }
        self.depth = depth;
        self.columns = columns;
        self.source = None;
    }

    fn pairs(&self) -> usize {
        self.depth.div_ceil(2)
    }

    fn panel(&self, p: usize) -> &[u32] {
        let len = self.pairs() * PANEL;
        &self.data[p * len..(p + 1) * len]
    }
}

/// What follows the products: `out = act(x W + bias)`, `act` LeakyRelu of slope `alpha` where there is one.
#[derive(Debug, Clone, Copy)]
pub struct Epilogue<'a> {
    pub bias: &'a [f32],
    pub alpha: Option<f32>,
}

/// `out[r][c] = act(Σ_d bf16(x[r][d]) · bf16(W[d][c]) + bias[c])` for the `rows` rows of `x`; the blocks of rows
/// run through `for_each`.
pub fn dense(x: &[f32], rows: usize, weights: &Weights, epilogue: Epilogue, out: &mut [f32], for_each: &ForEachBlock) {
    let (depth, columns) = (weights.depth, weights.columns);
    debug_assert!(x.len() == rows * depth && out.len() == rows * columns && epilogue.bias.len() == columns);
    let out = Disjoint::new(out);
    for_each(rows.div_ceil(JOB_ROWS), &|job| {
        let first = job * JOB_ROWS;
        let count = JOB_ROWS.min(rows - first);
        // SAFETY: each job writes its own rows.
        let out = unsafe { out.part(first * columns, count * columns) };
        dense_rows(&x[first * depth..(first + count) * depth], count, weights, epilogue, out);
    });
}

/// `maxima[c] = max_r Σ_d bf16(x[r][d]) · bf16(W[d][c])` over the `rows` rows of `x` (-inf where there are none,
/// NaN winning): the global max over points of the networks' embedding layer, each job's products made in
/// cache and folded into its own maxima.
pub fn column_max(x: &[f32], rows: usize, weights: &Weights, maxima: &mut [f32], for_each: &ForEachBlock) {
    let (depth, columns) = (weights.depth, weights.columns);
    debug_assert!(maxima.len() == columns && x.len() == rows * depth);
    let jobs = rows.div_ceil(JOB_ROWS);
    let mut partial = vec![f32::NEG_INFINITY; jobs * columns];
    let parts = Disjoint::new(&mut partial);
    let zero = vec![0.0; columns];
    for_each(jobs, &|job| {
        let first = job * JOB_ROWS;
        let count = JOB_ROWS.min(rows - first);
        // SAFETY: each job writes its own maxima.
        let part = unsafe { parts.part(job * columns, columns) };
        PRODUCTS.with_borrow_mut(|products| {
            products.resize(count * columns, 0.0);
            let x = &x[first * depth..(first + count) * depth];
            dense_rows(x, count, weights, Epilogue { bias: &zero, alpha: None }, products);
            for row in products.chunks_exact(columns) {
                fold_max(part, row);
            }
        })
    });
    maxima.fill(f32::NEG_INFINITY);
    for part in partial.chunks_exact(columns.max(1)) {
        fold_max(maxima, part);
    }
}

/// `rows` rows of `x` through the layer into `out`, on this CPU's path.
fn dense_rows(x: &[f32], rows: usize, weights: &Weights, epilogue: Epilogue, out: &mut [f32]) {
    ROWS.with_borrow_mut(|pairs| match path() {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: the CPU has the features (`path`).
        Path::Avx512Bf16 => unsafe { x86::dense_rows(x, rows, weights, epilogue, pairs, out) },
        Path::Portable => dense_rows_portable(x, rows, weights, epilogue, out),
    })
}

thread_local! {
    /// A job's rows as bfloat16 pairs, reused from job to job.
    static ROWS: RefCell<Vec<u32>> = RefCell::default();
    /// A job's products, for the column maxima.
    static PRODUCTS: RefCell<Vec<f32>> = RefCell::default();
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Path {
    #[cfg(target_arch = "x86_64")]
    Avx512Bf16,
    Portable,
}

/// The path this CPU takes.
pub fn path() -> Path {
    static PATH: OnceLock<Path> = OnceLock::new();
    *PATH.get_or_init(|| {
        #[cfg(target_arch = "x86_64")]
        if has_bf16_products() {
            return Path::Avx512Bf16;
        }
        Path::Portable
    })
}

/// Whether this CPU has AVX-512 BF16 (and the AVX-512 foundation it extends).
pub fn has_bf16_products() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512f") && std::arch::is_x86_feature_detected!("avx512bf16")
    }
    #[cfg(not(target_arch = "x86_64"))]
    false
}

#[inline]
fn activate(v: f32, alpha: Option<f32>) -> f32 {
    match alpha {
        Some(a) if v < 0.0 => v * a,
        _ => v,
    }
}

fn dense_rows_portable(x: &[f32], rows: usize, weights: &Weights, epilogue: Epilogue, out: &mut [f32]) {
    let (depth, columns, pairs) = (weights.depth, weights.columns, weights.pairs());
    let half = |row: &[f32], d: usize| row.get(d).map_or(0.0, |&v| from_bf16(to_bf16(v)));
    for r in 0..rows {
        let row = &x[r * depth..(r + 1) * depth];
        for c in 0..columns {
            let panel = weights.panel(c / PANEL);
            let mut sum = 0.0f32;
            for p in 0..pairs {
                // The odd product first, then the even one, as AVX-512 BF16's dot product adds them (each product
                // of two bfloat16 is exact in float32).
                let w = panel[p * PANEL + c % PANEL];
                sum += half(row, 2 * p + 1) * from_bf16((w >> 16) as u16);
                sum += half(row, 2 * p) * from_bf16(w as u16);
            }
            out[r * columns + c] = activate(sum + epilogue.bias[c], epilogue.alpha);
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use std::arch::x86_64::*;

    use super::{Epilogue, PANEL, TILE_ROWS, Weights};

    /// `rows` rows of `x` through the layer: each tile of 8 rows converted to bfloat16 pairs once (`pairs`), then
    /// every panel of columns against it, 16 accumulators.
    #[target_feature(enable = "avx512f,avx512bf16")]
    pub unsafe fn dense_rows(
        x: &[f32],
        rows: usize,
        weights: &Weights,
        epilogue: Epilogue,
        pairs: &mut Vec<u32>,
        out: &mut [f32],
    ) {
        let (depth, columns, depth_pairs) = (weights.depth, weights.columns, weights.pairs());
        let tiles = rows.div_ceil(TILE_ROWS);
        // The rows as bfloat16 pairs, zero past the depth and past the last row.
        pairs.clear();
        pairs.resize(tiles * TILE_ROWS * depth_pairs, 0);
        for (r, row) in x.chunks_exact(depth.max(1)).take(rows).enumerate() {
            let to = &mut pairs[r * depth_pairs..(r + 1) * depth_pairs];
            let mut d = 0;
            while d + 32 <= depth {
                // SAFETY: d + 32 <= depth entries of the row; 16 pairs from d / 2 < depth_pairs.
                unsafe {
                    let low = _mm512_loadu_ps(row.as_ptr().add(d));
                    let high = _mm512_loadu_ps(row.as_ptr().add(d + 16));
                    let halves: __m512i = std::mem::transmute(_mm512_cvtne2ps_pbh(high, low));
                    _mm512_storeu_si512(to.as_mut_ptr().add(d / 2) as *mut _, halves);
                }
                d += 32;
            }
            let half = |i: usize| row.get(i).map_or(0, |&v| super::to_bf16(v) as u32);
            for (p, pair) in to.iter_mut().enumerate().skip(d / 2) {
                *pair = half(2 * p) | half(2 * p + 1) << 16;
            }
        }
        let alpha = epilogue.alpha.map(|a| _mm512_set1_ps(a));
        let zero = _mm512_setzero_ps();
        for p in 0..columns.div_ceil(PANEL) {
            let panel = weights.panel(p).as_ptr();
            let first = p * PANEL;
            let width = PANEL.min(columns - first);
            let lanes: [__mmask16; 2] = std::array::from_fn(|t| {
                let n = width.saturating_sub(t * 16).min(16);
                ((1u32 << n) - 1) as __mmask16
            });
            // SAFETY: the bias has `columns` entries; the masks stop at the last.
            let bias: [__m512; 2] = std::array::from_fn(|t| unsafe {
                _mm512_maskz_loadu_ps(lanes[t], epilogue.bias.as_ptr().add(first + t * 16))
            });
            for tile in 0..tiles {
                let a = unsafe { pairs.as_ptr().add(tile * TILE_ROWS * depth_pairs) };
                let mut acc = [[zero; 2]; TILE_ROWS];
                for d in 0..depth_pairs {
                    // SAFETY: the panel holds depth_pairs runs of 32 words; the tile 8 rows of depth_pairs.
                    let b: [__m512bh; 2] = std::array::from_fn(|t| unsafe {
                        std::mem::transmute(_mm512_loadu_si512(panel.add(d * PANEL + t * 16) as *const _))
                    });
                    for (i, acc) in acc.iter_mut().enumerate() {
                        let left: __m512bh =
                            unsafe { std::mem::transmute(_mm512_set1_epi32(*a.add(i * depth_pairs + d) as i32)) };
                        for (acc, &b) in acc.iter_mut().zip(&b) {
                            *acc = _mm512_dpbf16_ps(*acc, left, b);
                        }
                    }
                }
                for (i, acc) in acc.iter().enumerate() {
                    let r = tile * TILE_ROWS + i;
                    if r >= rows {
                        break;
                    }
                    for t in 0..2 {
                        let mut v = _mm512_add_ps(acc[t], bias[t]);
                        if let Some(alpha) = alpha {
                            let negative = _mm512_cmp_ps_mask::<_CMP_LT_OQ>(v, zero);
                            v = _mm512_mask_mul_ps(v, negative, v, alpha);
                        }
                        // SAFETY: row r < rows, columns first + 16 t .. within `columns` by the mask.
                        unsafe {
                            _mm512_mask_storeu_ps(out.as_mut_ptr().add(r * columns + first + t * 16), lanes[t], v)
                        };
                    }
                }
            }
        }
    }
}

/// Inputs x float32 [..., depth], the weight float32 [depth, columns] (or [columns, depth] with `transposed` = 1),
/// the bias float32 [columns]; attributes `transposed` and, for the LeakyRelu that follows, `alpha`; output
/// float32 [..., columns].
pub struct DenseBf16;

impl DenseBf16 {
    /// The operator's node type (which [`super::graph_rewrite`] writes) and types.
    pub const SIGNATURE: Signature =
        Signature { name: "DenseBf16", inputs: &[Float32, Float32, Float32], outputs: &[Float32] };
}

/// The output shape for `x` and a weight of `weight` (`transposed` as Gemm's `transB`), a bias of `bias`: (the shape,
/// depth, columns), or why they do not fit.
pub fn output_shape(
    x: &[i64],
    weight: &[i64],
    bias: &[i64],
    transposed: bool,
) -> Result<(Vec<i64>, usize, usize), String> {
    let &[a, b] = weight else { return Err(format!("a weight of shape {weight:?}, not a matrix")) };
    let (depth, columns) = if transposed { (b, a) } else { (a, b) };
    if x.last() != Some(&depth) {
        return Err(format!("rows of shape {x:?} against a weight of depth {depth}"));
    }
    if bias != [columns] {
        return Err(format!("a bias of shape {bias:?} for {columns} columns"));
    }
    let mut shape = x.to_vec();
    *shape.last_mut().expect("x has an axis") = columns;
    Ok((shape, depth as usize, columns as usize))
}

impl CustomOp for DenseBf16 {
    fn signature(&self) -> Signature {
        Self::SIGNATURE
    }

    fn kernel(&self, attributes: &KernelContext<'_>) -> Result<Compute, String> {
        let transposed = match required_i64(attributes, "transposed")? {
            0 => false,
            1 => true,
            other => return Err(format!("transposed = {other}")),
        };
        let alpha = attributes.get::<f32>("alpha");
        let mut weights = Weights::default();
        Ok(Box::new(move |ctx: &ComputeContext| {
            let (x, w, b) = (input(ctx, 0)?, input(ctx, 1)?, input(ctx, 2)?);
            let (x_shape, x) = x.try_extract_tensor::<f32>()?;
            let (w_shape, w) = w.try_extract_tensor::<f32>()?;
            let (b_shape, bias) = b.try_extract_tensor::<f32>()?;
            let (shape, depth, columns) = output_shape(x_shape, w_shape, b_shape, transposed).map_err(fail)?;
            weights.pack_once(w, depth, columns, transposed);
            let mut out = output(ctx, 0, shape)?;
            let (_, out) = out.try_extract_tensor_mut::<f32>()?;
            let rows = x_shape[..x_shape.len() - 1].iter().product::<i64>() as usize;
            let weights = &weights;
            on_session_threads(ctx, |for_each| {
                dense(x, rows, weights, Epilogue { bias, alpha }, out, for_each);
                Ok(())
            })
        }))
    }
}

/// `geoattn:ProductMaxBf16`, [`super::product_max::ProductMax`] of a weight matrix `a` [c, depth] with the points
/// `b` [batch..., n, depth] on the bfloat16 products (`column_max`): the embedding layer's global max, which no
/// neighbour selection reads. Attribute axis (the ReduceMax's); one float32 output [batch..., c].
pub struct ProductMaxBf16;

impl ProductMaxBf16 {
    /// The operator's node type (which [`super::graph_rewrite`] writes) and types.
    pub const SIGNATURE: Signature =
        Signature { name: "ProductMaxBf16", inputs: &[Float32, Float32], outputs: &[Float32] };
}

impl CustomOp for ProductMaxBf16 {
    fn signature(&self) -> Signature {
        Self::SIGNATURE
    }

    fn kernel(&self, attributes: &KernelContext<'_>) -> Result<Compute, String> {
        let axis = required_i64(attributes, "axis")?;
        let mut weights = Weights::default();
        Ok(Box::new(move |ctx: &ComputeContext| {
            let (a, b) = (input(ctx, 0)?, input(ctx, 1)?);
            let (a_shape, a) = a.try_extract_tensor::<f32>()?;
            let (b_shape, b) = b.try_extract_tensor::<f32>()?;
            let shape = product_max::output_shape(a_shape, b_shape, axis).map_err(fail)?;
            let &[c, depth] = &a_shape[..] else {
                return Err(fail(format!("a weight of shape {a_shape:?}, not a matrix")));
            };
            let (c, depth) = (c as usize, depth as usize);
            let n = b_shape[b_shape.len() - 2] as usize;
            weights.pack_once(a, depth, c, true);
            let mut out = output(ctx, 0, shape.clone())?;
            let (_, out) = out.try_extract_tensor_mut::<f32>()?;
            let b_of = batch_rows(&shape[..shape.len() - 1], &b_shape[..b_shape.len() - 2]);
            let weights = &weights;
            on_session_threads(ctx, |for_each| {
                for (&p, out) in b_of.iter().zip(out.chunks_exact_mut(c.max(1))) {
                    column_max(&b[p * n * depth..(p + 1) * n * depth], n, weights, out, for_each);
                }
                Ok(())
            })
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::blocks::in_reverse_order;
    use crate::engine::tensor_shapes::max_nan;
    use crate::test_rng::centred;

    /// The layer in float64 from the operands rounded to bfloat16, as the kernel defines it.
    fn reference(x: &[f32], w: &[f32], bias: &[f32], depth: usize, columns: usize, alpha: Option<f32>) -> Vec<f32> {
        let round = |v: f32| from_bf16(to_bf16(v)) as f64;
        let rows = x.len() / depth;
        let mut out = vec![0.0; rows * columns];
        for r in 0..rows {
            for c in 0..columns {
                let sum: f64 = (0..depth).map(|d| round(x[r * depth + d]) * round(w[d * columns + c])).sum();
                out[r * columns + c] = activate((sum + bias[c] as f64) as f32, alpha);
            }
        }
        out
    }

    fn run(
        x: &[f32],
        w: &[f32],
        bias: &[f32],
        depth: usize,
        columns: usize,
        alpha: Option<f32>,
        path: Path,
    ) -> Vec<f32> {
        let mut weights = Weights::default();
        weights.pack(w, depth, columns, false);
        let rows = x.len() / depth;
        let mut out = vec![f32::NAN; rows * columns];
        let epilogue = Epilogue { bias, alpha };
        match path {
            #[cfg(target_arch = "x86_64")]
            Path::Avx512Bf16 => {
                let mut pairs = Vec::new();
                unsafe { x86::dense_rows(x, rows, &weights, epilogue, &mut pairs, &mut out) }
            }
            Path::Portable => dense_rows_portable(x, rows, &weights, epilogue, &mut out),
        }
        out
    }

    #[test]
    fn rounding_to_bf16_is_to_nearest_even() {
        assert_eq!(to_bf16(1.0), 0x3f80);
        // 1 + 2^-8 lies halfway between 1 and 1 + 2^-7: to the even one, 1.
        assert_eq!(to_bf16(1.0 + 1.0 / 256.0), 0x3f80);
        // 1 + 3 · 2^-8 lies halfway between 1 + 2^-7 and 1 + 2^-6: to the even one.
        assert_eq!(to_bf16(1.0 + 3.0 / 256.0), 0x3f82);
        assert_eq!(to_bf16(-2.5), 0xc020);
        assert!(from_bf16(to_bf16(f32::NAN)).is_nan());
        assert_eq!(from_bf16(to_bf16(f32::INFINITY)), f32::INFINITY);
    }

    #[test]
    fn every_path_computes_the_rounded_layer() {
        // The networks' shapes (depth 256 into 512 columns), odd depths and widths that fill no panel, a tile
        // of fewer than 8 rows.
        let mut paths = vec![Path::Portable];
        if path() != Path::Portable {
            paths.push(path());
        }
        for (rows, depth, columns, alpha) in
            [(70, 256, 512, Some(0.2)), (9, 37, 64, None), (3, 5, 33, Some(0.01)), (16, 64, 18, None)]
        {
            let x = centred(rows * depth, 3);
            let w = centred(depth * columns, 4);
            let bias = centred(columns, 5);
            let want = reference(&x, &w, &bias, depth, columns, alpha);
            for &path in &paths {
                let got = run(&x, &w, &bias, depth, columns, alpha, path);
                for (i, (g, w)) in got.iter().zip(&want).enumerate() {
                    // Float32 sums of exact pair products: within a few ulps of the sum's magnitude.
                    assert!(
                        (g - w).abs() <= 1e-5 * (depth as f32).sqrt(),
                        "{path:?} {rows}x{depth}x{columns} [{i}]: {g} vs {w}"
                    );
                }
            }
        }
    }

    #[test]
    fn a_transposed_weight_and_the_jobs_give_the_same_layer() {
        let (rows, depth, columns) = (150, 48, 40);
        let x = centred(rows * depth, 6);
        let w = centred(depth * columns, 7);
        let wt: Vec<f32> = (0..columns * depth).map(|i| w[(i % depth) * columns + i / depth]).collect();
        let bias = centred(columns, 8);
        let (mut plain, mut transposed) = (Weights::default(), Weights::default());
        plain.pack(&w, depth, columns, false);
        transposed.pack(&wt, depth, columns, true);
        assert_eq!(plain.data, transposed.data);
        let mut out = vec![f32::NAN; rows * columns];
        dense(&x, rows, &transposed, Epilogue { bias: &bias, alpha: None }, &mut out, &in_reverse_order);
        let want = run(&x, &w, &bias, depth, columns, None, path());
        assert_eq!(
            out.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
            want.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
        );
    }

    #[test]
    fn the_column_maxima_are_the_maxima_of_the_layer() {
        // The embedding's shape (192 into 1024 over 2048 points) and rows that fill no job, all products negative.
        for (rows, depth, columns, shift) in [(2048, 192, 1024, 0.0), (70, 5, 33, -2.0)] {
            let x: Vec<f32> = centred(rows * depth, 9).iter().map(|v| v + 1.0).collect();
            let w: Vec<f32> = centred(depth * columns, 10).iter().map(|v| v + shift).collect();
            let mut weights = Weights::default();
            weights.pack(&w, depth, columns, false);
            let mut maxima = vec![0.0; columns];
            column_max(&x, rows, &weights, &mut maxima, &in_reverse_order);
            let bias = vec![0.0; columns];
            let layer = run(&x, &w, &bias, depth, columns, None, path());
            for (c, &m) in maxima.iter().enumerate() {
                let want = (0..rows).map(|r| layer[r * columns + c]).fold(f32::NEG_INFINITY, max_nan);
                assert_eq!(m.to_bits(), want.to_bits(), "column {c}");
            }
        }
        let mut maxima = vec![0.0; 3];
        let mut weights = Weights::default();
        weights.pack(&[0.0; 6], 2, 3, false);
        column_max(&[], 0, &weights, &mut maxima, &in_reverse_order);
        assert_eq!(maxima, [f32::NEG_INFINITY; 3]);
        // No depth: every product is the empty sum, 0.
        weights.pack(&[], 0, 3, false);
        column_max(&[], 5, &weights, &mut maxima, &in_reverse_order);
        assert_eq!(maxima, [0.0; 3]);
    }

    #[test]
    fn weights_are_packed_again_only_from_another_buffer_or_shape() {
        let (a, b) = (centred(12, 1), centred(12, 2));
        let mut weights = Weights::default();
        weights.pack_once(&a, 3, 4, false);
        let packed = weights.data.clone();
        weights.pack_once(&a, 3, 4, false);
        assert_eq!(weights.data, packed);
        weights.pack_once(&a, 4, 3, false);
        assert_ne!(weights.data.len(), 0);
        assert_eq!((weights.depth, weights.columns), (4, 3));
        weights.pack_once(&b, 3, 4, false);
        assert_ne!(weights.data, packed);
    }

    #[test]
    fn operands_that_do_not_fit_are_errors() {
        assert!(output_shape(&[4, 3], &[3, 5, 1], &[5], false).unwrap_err().contains("not a matrix"));
        assert!(output_shape(&[4, 3], &[4, 5], &[5], false).unwrap_err().contains("depth 4"));
        assert!(output_shape(&[4, 3], &[5, 3], &[3], true).unwrap_err().contains("for 5 columns"));
        assert_eq!(output_shape(&[1, 4, 3], &[5, 3], &[5], true).unwrap(), (vec![1, 4, 5], 3, 5));
    }
}
