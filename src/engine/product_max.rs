//! `geoattn:ProductMax`, a global max over points as one ONNX Runtime custom operator: the max along the last axis
//! of `A Bᵀ` — `ReduceMax(MatMul(A, Transpose(B)), axes = [-1])` — for each row of `A`. The networks take their
//! global feature so (`max_n act(W c_n + b)` as `W Cᵀ` maxed over the points, the activation after the max): the
//! graph as written makes the [1024, N] product (8 MB for a 2048-point patch), writes it out and reads it back;
//! here each block of 48 points' products is made in cache ([`super::row_products`]) and folded into the maxima,
//! the blocks spread over the session's threads.
//!
//! The products are float32 sums in a fixed order, so a maximum can differ from ONNX Runtime's in the last bits;
//! the loader checks every rewritten graph against the file on a probe patch ([`super::model`]). The model files
//! keep the three standard nodes; the loader fuses them ([`super::graph_rewrite`]).

use std::cell::RefCell;

use multiversion::multiversion;
use ort::operator::{ComputeContext, KernelContext};
use ort::value::TensorElementType::Float32;

use super::blocks::{Disjoint, ForEachBlock, on_session_threads};
use super::custom_op::{Compute, CustomOp, Signature, fail, input, output, required_i64};
use super::row_products::{BLOCK_ROWS, Block, Columns};
use super::tensor_shapes::{View, batch_rows, max_nan, product_batch};

/// The output shape `[batch..., c]` for `a` [batch..., c, depth] and `b` [batch..., n, depth] (the batch axes
/// broadcast as MatMul's do) reduced over the product's last axis (`axis`, -1 or its rank less one), or why not.
pub fn output_shape(a: &[i64], b: &[i64], axis: i64) -> Result<Vec<i64>, String> {
    let mut shape = product_batch(a, b)?;
    let rank = shape.len() as i64 + 2;
    if axis != -1 && axis != rank - 1 {
        return Err(format!("max over axis {axis} of a rank-{rank} product, not over its last"));
    }
    shape.push(a[a.len() - 2]);
    Ok(shape)
}

/// The maxima into `out` (of `output_shape`'s size), NaN winning as ReduceMax's does; -inf where `b` has no rows.
pub fn product_max(
    a: View<f32>,
    b: View<f32>,
    axis: i64,
    columns: &mut Columns,
    out: &mut [f32],
    for_each: &ForEachBlock,
) -> Result<(), String> {
    let shape = output_shape(a.shape, b.shape, axis)?;
    let (ra, rb) = (a.shape.len(), b.shape.len());
    let (c, n, depth) = (a.shape[ra - 2] as usize, b.shape[rb - 2] as usize, a.shape[ra - 1] as usize);
    let batch = &shape[..shape.len() - 1];
    let (a_of, b_of) = (batch_rows(batch, &a.shape[..ra - 2]), batch_rows(batch, &b.shape[..rb - 2]));
    out.fill(f32::NEG_INFINITY);
    if c == 0 || n == 0 {
        return Ok(());
    }
    let blocks = n.div_ceil(BLOCK_ROWS);
    let mut partial = vec![f32::NEG_INFINITY; blocks * c];
    for ((&ab, &bb), out) in a_of.iter().zip(&b_of).zip(out.chunks_exact_mut(c)) {
        columns.pack(&a.data[ab * c * depth..(ab + 1) * c * depth], c, depth);
        let rows = &b.data[bb * n * depth..(bb + 1) * n * depth];
        let columns = &*columns;
        let maxima = Disjoint::new(&mut partial);
        let maxima = &maxima;
        for_each(blocks, &|block| {
            // SAFETY: each block's c maxima are written by its job alone.
            let maxima = unsafe { maxima.part(block * c, c) };
            BLOCK.with_borrow_mut(|products| block_max(rows, block, depth, columns, maxima, products));
        });
        for maxima in partial.chunks_exact(c) {
            fold_max(out, maxima);
        }
    }
    Ok(())
}

/// The largest product of the block's rows (48 of `rows`, rows of `depth`, fewer at the end) with each column,
/// into `maxima`. Compiled for each instruction set and chosen by the CPU's.
#[multiversion(targets = "simd")]
fn block_max(rows: &[f32], block: usize, depth: usize, columns: &Columns, maxima: &mut [f32], products: &mut Block) {
    let n = rows.len() / depth.max(1);
    let first = block * BLOCK_ROWS;
    let count = BLOCK_ROWS.min(n - first);
    let products = products.products(rows, first, count, columns);
    maxima.fill(f32::NEG_INFINITY);
    // Only the block's own rows: the zero rows that pad it would add products of zero.
    for products in products.chunks_exact(columns.stride()).take(count) {
        fold_max(maxima, products);
    }
}

/// `out` = the elementwise max (NaN winning) of itself and `maxima`'s first entries. Compiled for each instruction
/// set and chosen by the CPU's.
#[multiversion(targets = "simd")]
pub(super) fn fold_max(out: &mut [f32], maxima: &[f32]) {
    for (o, &m) in out.iter_mut().zip(maxima) {
        *o = max_nan(*o, m);
    }
}

thread_local! {
    /// A thread's block of products.
    static BLOCK: RefCell<Block> = RefCell::default();
}

/// Inputs a float32, b float32 (the MatMul's second operand before its Transpose); attribute axis (the
/// ReduceMax's); one float32 output.
pub struct ProductMax;

impl ProductMax {
    /// The operator's node type (which [`super::graph_rewrite`] writes) and types.
    pub const SIGNATURE: Signature = Signature { name: "ProductMax", inputs: &[Float32, Float32], outputs: &[Float32] };
}

impl CustomOp for ProductMax {
    fn signature(&self) -> Signature {
        Self::SIGNATURE
    }

    fn kernel(&self, attributes: &KernelContext<'_>) -> Result<Compute, String> {
        let axis = required_i64(attributes, "axis")?;
        let mut columns = Columns::default();
        Ok(Box::new(move |ctx: &ComputeContext| {
            let (a, b) = (input(ctx, 0)?, input(ctx, 1)?);
            let (a_shape, a) = a.try_extract_tensor::<f32>()?;
            let (b_shape, b) = b.try_extract_tensor::<f32>()?;
            let shape = output_shape(a_shape, b_shape, axis).map_err(fail)?;
            let mut out = output(ctx, 0, shape)?;
            let (_, out) = out.try_extract_tensor_mut::<f32>()?;
            on_session_threads(ctx, |for_each| {
                product_max(
                    View { shape: a_shape, data: a },
                    View { shape: b_shape, data: b },
                    axis,
                    &mut columns,
                    out,
                    for_each,
                )
            })
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::blocks::in_reverse_order;
    use crate::test_rng::centred;

    fn run(a: View<f32>, b: View<f32>, axis: i64) -> Result<Vec<f32>, String> {
        let shape = output_shape(a.shape, b.shape, axis)?;
        let mut out = vec![f32::NAN; shape.iter().product::<i64>() as usize];
        product_max(a, b, axis, &mut Columns::default(), &mut out, &in_reverse_order)?;
        Ok(out)
    }

    #[test]
    fn the_max_of_every_row_s_products() {
        // The networks' case (a weight [C, D] against a batch of patches), a patch that fills no whole block,
        // products that are all negative (so that the blocks' zero padding would show), a batch of weights.
        for (batch_a, batch_b, c, n, depth, shift) in [
            (vec![], vec![2], 1024, 100, 192, 0.0),
            (vec![], vec![1], 33, 2048, 5, 0.0),
            (vec![3], vec![3], 7, 50, 3, -4.0),
        ] {
            let (ca, cb) = (batch_a.iter().product::<i64>() as usize, batch_b.iter().product::<i64>() as usize);
            let a: Vec<f32> = centred(ca * c * depth, 1).iter().map(|v| v + 1.0).collect();
            let b: Vec<f32> = centred(cb * n * depth, 2).iter().map(|v| v + shift).collect();
            let a_shape: Vec<i64> = batch_a.iter().copied().chain([c as i64, depth as i64]).collect();
            let b_shape: Vec<i64> = batch_b.iter().copied().chain([n as i64, depth as i64]).collect();
            let got = run(View { shape: &a_shape, data: &a }, View { shape: &b_shape, data: &b }, -1).unwrap();
            assert_eq!(got.len(), cb * c);
            for p in 0..cb {
                let ap = if ca == 1 { 0 } else { p };
                for i in 0..c {
                    let want = (0..n)
                        .map(|j| {
                            (0..depth)
                                .fold(0.0f32, |s, d| a[(ap * c + i) * depth + d].mul_add(b[(p * n + j) * depth + d], s))
                        })
                        .fold(f32::NEG_INFINITY, max_nan);
                    assert_eq!(got[p * c + i].to_bits(), want.to_bits(), "batch {p}, row {i}");
                }
            }
        }
    }

    #[test]
    fn operands_that_do_not_fit_are_errors() {
        let data = [0.0f32; 24];
        let view = |shape: &'static [i64]| View { shape, data: &data[..shape.iter().product::<i64>() as usize] };
        assert!(run(view(&[3, 4]), view(&[2, 3, 2]), -1).unwrap_err().contains("rows of 4 against rows of 2"));
        assert!(run(view(&[3, 4]), view(&[2, 3, 4]), 1).unwrap_err().contains("not over its last"));
        assert!(run(view(&[2, 3, 4]), view(&[3, 2, 4]), 2).unwrap_err().contains("broadcast"));
        assert_eq!(run(view(&[3, 4]), view(&[1, 3, 4]), 2).unwrap().len(), 3);
    }
}
