//! `geoattn:EdgeLayerMax` / `geoattn:EdgeLayerWeightedMax` / `geoattn:EdgeWeightedMax`, an EdgeConv layer past its
//! per-point products as one ONNX Runtime custom operator: for each point i and channel c, the max over its k edges
//! of `[w_ij ·] act₂((W act₁(x_j + y_i))_c + b_c)` — act₁ and act₂ LeakyReLUs (act₂ absent in DGCNN, which activates
//! after the max), `x_j` a neighbour's row, `y_i` the point's own, `w_ij` geometric attention's edge weights — or,
//! in a layer without a Gemm (GA's third), of `w_ij · act₁(x_j + y_i)_c`.
//!
//! The graph as written makes that a chain of six nodes over edge tensors of 8 MB (a 2048-point patch by 16
//! neighbours by 64 channels): the activated edges, their product with W, its activation, the weighted edges, each
//! written out and read back. Here a block of points' edges (768 rows) is built, multiplied
//! ([`super::row_products`]) and reduced in cache, the blocks spread over the session's threads.
//!
//! The model files keep the standard nodes; the loader fuses what its other rewrites made of them
//! (`GatherAddLeakyRelu`, `Reshape`, `Gemm`, `LeakyRelu`, `Reshape`, `MulMax` or `AxisMax`; see
//! [`super::graph_rewrite`]). The operator answers the chain for the shapes the networks give it (rows of a 2-D
//! table gathered to [.., N, k, C], a row per point added, the max over the k axis) and refuses any others by
//! name; the chain's two Reshapes, which flatten the edges for the Gemm and shape its product back, are its own.

use std::cell::RefCell;

use multiversion::multiversion;
use ort::operator::{ComputeContext, KernelContext};
use ort::value::TensorElementType::{Float32, Int64};

use super::blocks::{Disjoint, ForEachBlock, on_session_threads};
use super::custom_op::{Compute, CustomOp, Signature, fail, input, output, required_i64};
use super::gather_add_leaky_relu::output_shape as edges_shape;
use super::row_products::{BLOCK_ROWS, Columns, block_products};
use super::tensor_shapes::{View, axis_of, max_nan, row_of};

/// Edge rows per block: 48 points of 16 neighbours.
const BLOCK_EDGES: usize = 16 * BLOCK_ROWS;

/// One layer's inputs, as the fused chain's nodes take them.
#[derive(Debug, Clone, Copy)]
pub struct EdgeLayer<'a> {
    /// The neighbours' rows [R, C] and the edges' rows in it, gathered and reshaped to `gathered` [.., N, k, C].
    pub data: View<'a, f32>,
    pub indices: View<'a, i64>,
    pub gathered: &'a [i64],
    /// Each point's own row [.., N, 1, C].
    pub own: View<'a, f32>,
    /// The Gemm past the edges' activation, where there is one (GA's layer 3 reduces the activated edges).
    pub product: Option<Product<'a>>,
    /// Geometric attention's weights [.., N, k, 1], where the max is weighted.
    pub edge_weights: Option<View<'a, f32>>,
    /// The LeakyReLU slope of the edges.
    pub alpha: f32,
    /// The axis of the max: k's.
    pub axis: i64,
}

/// A layer's Gemm: weight W [C', C] (transB), bias [C'], and the slope of its LeakyReLU where it is activated.
#[derive(Debug, Clone, Copy)]
pub struct Product<'a> {
    pub weight: View<'a, f32>,
    pub bias: View<'a, f32>,
    pub alpha: Option<f32>,
}

/// What the shapes come to: `points` (the product of [.., N]) of `k` edges, `c_in` channels in, `c_out` out,
/// and the output shape [.., N, C'].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Dims {
    pub points: usize,
    pub k: usize,
    pub c_in: usize,
    pub c_out: usize,
    pub output: Vec<i64>,
}

impl EdgeLayer<'_> {
    /// The dimensions, or why the shapes are not the networks' (which is all this operator answers).
    pub fn dims(&self) -> Result<Dims, String> {
        let edges = edges_shape(self.data.shape, self.indices.shape, self.gathered, self.own.shape)?;
        let rank = edges.len();
        if self.data.shape.len() != 2 || rank < 3 || edges[rank - 1] != self.data.shape[1] {
            return Err(format!(
                "edges {edges:?} from a table {:?}: not rows gathered to [.., N, k, C]",
                self.data.shape
            ));
        }
        let (k, c_in) = (edges[rank - 2] as usize, edges[rank - 1] as usize);
        let mut own = edges.clone();
        own[rank - 2] = 1;
        if self.own.shape != own.as_slice() {
            return Err(format!("own rows {:?} for edges {edges:?}: not one row a point", self.own.shape));
        }
        let points = edges[..rank - 2].iter().product::<i64>() as usize;
        let c_out = match self.product {
            Some(product) => {
                let c_out = match product.weight.shape {
                    &[c_out, c] if c as usize == c_in => c_out as usize,
                    other => return Err(format!("weight {other:?} for {c_in} channels (Gemm with transB)")),
                };
                if !matches!(product.bias.shape, [c] | [1, c] if *c as usize == c_out) {
                    return Err(format!("bias {:?} for {c_out} channels", product.bias.shape));
                }
                c_out
            }
            None => c_in,
        };
        let mut unflat = edges.clone();
        unflat[rank - 1] = c_out as i64;
        if axis_of(self.axis, rank)? != rank - 2 {
            return Err(format!("max over axis {} of {unflat:?}, not over the edges", self.axis));
        }
        if let Some(w) = self.edge_weights {
            let mut want = unflat.clone();
            want[rank - 1] = 1;
            if w.shape != want.as_slice() {
                return Err(format!("edge weights {:?} for edges {unflat:?}", w.shape));
            }
        }
        let mut output = unflat;
        output.remove(rank - 2);
        Ok(Dims { points, k, c_in, c_out, output })
    }
}

/// The layer into `out` (of `dims.output`'s size), `weight` packed into `columns`; the blocks of points run
/// through `for_each`.
pub fn edge_layer_max(
    layer: &EdgeLayer,
    dims: &Dims,
    columns: &mut Columns,
    out: &mut [f32],
    for_each: &ForEachBlock,
) -> Result<(), String> {
    let Dims { points, k, c_in, c_out, .. } = *dims;
    let rows = layer.data.shape[0];
    // Every index checked before any job runs, so that a job cannot fail.
    if let Some(&bad) = layer.indices.data.iter().find(|&&i| row_of(i, rows).is_err()) {
        return Err(row_of(bad, rows).unwrap_err());
    }
    if points == 0 || c_out == 0 {
        return Ok(());
    }
    if k == 0 {
        out.fill(f32::NEG_INFINITY);
        return Ok(());
    }
    let columns = match layer.product {
        Some(product) => {
            columns.pack(product.weight.data, c_out, c_in);
            Some(&*columns)
        }
        None => None,
    };
    let per_block = (BLOCK_EDGES / k).max(1);
    let output = Disjoint::new(out);
    let output = &output;
    for_each(points.div_ceil(per_block), &|block| {
        let first = block * per_block;
        let count = per_block.min(points - first);
        // SAFETY: the block's points' outputs are written by this job alone.
        let out = unsafe { output.part(first * c_out, count * c_out) };
        SCRATCH.with_borrow_mut(|scratch| edge_block(layer, dims, columns, first, out, scratch));
    });
    Ok(())
}

/// The points `first..` of `out`'s length (`c_out` a point): their activated edges, padded to whole blocks of rows,
/// multiplied by W (packed in `columns`, where the layer has a product), reduced. Compiled for each instruction set
/// and chosen by the CPU's.
#[multiversion(targets = "simd")]
fn edge_block(
    layer: &EdgeLayer,
    dims: &Dims,
    columns: Option<&Columns>,
    first: usize,
    out: &mut [f32],
    scratch: &mut Scratch,
) {
    let Dims { k, c_in, c_out, .. } = *dims;
    let count = out.len() / c_out;
    let rows = layer.data.shape[0];
    let edges = (count * k).div_ceil(BLOCK_ROWS) * BLOCK_ROWS;
    let alpha = layer.alpha;
    scratch.edges.clear();
    scratch.edges.resize(edges * c_in, 0.0);
    let mut rows_out = scratch.edges.chunks_exact_mut(c_in);
    for p in first..first + count {
        let own = &layer.own.data[p * c_in..(p + 1) * c_in];
        for (&i, row) in layer.indices.data[p * k..(p + 1) * k].iter().zip(&mut rows_out) {
            let r = row_of(i, rows).expect("indices checked");
            let neighbour = &layer.data.data[r * c_in..(r + 1) * c_in];
            for ((o, &n), &s) in row.iter_mut().zip(neighbour).zip(own) {
                let v = n + s;
                *o = if v < 0.0 { v * alpha } else { v };
            }
        }
    }
    let (products, stride) = match columns {
        Some(columns) => {
            scratch.products.resize(edges * columns.stride(), 0.0);
            block_products(&scratch.edges, columns, &mut scratch.products);
            (&scratch.products, columns.stride())
        }
        None => (&scratch.edges, c_in),
    };
    // One point's output channels: the max over its edges (`products`, rows of `stride`) of `[w_j ·] act(p_jc +
    // b_c)` (of `w_j · e_jc` where there is no product). A closure, so that it is compiled for this function's
    // instruction set; the conditions are the same for every edge, which the compiler takes out of the channel loop.
    let product = layer.product;
    let (biased, activate) = (product.is_some(), product.is_some_and(|p| p.alpha.is_some()));
    let weighted = layer.edge_weights.is_some();
    let bias = product.map_or(&[][..], |p| p.bias.data);
    let alpha = product.and_then(|p| p.alpha).unwrap_or(1.0);
    let reduce_edges = |out: &mut [f32], products: &[f32], weights: &[f32]| {
        out.fill(f32::NEG_INFINITY);
        for (j, products) in products.chunks_exact(stride).enumerate() {
            let w = if weighted { weights[j] } else { 1.0 };
            let fold = |o: &mut f32, mut v: f32| {
                if activate {
                    v = if v < 0.0 { v * alpha } else { v };
                }
                if weighted {
                    v *= w;
                }
                *o = max_nan(*o, v);
            };
            // The bias zipped in, not indexed, so that the channel loop has no bounds check and vectorises.
            if biased {
                for ((o, &v), &b) in out.iter_mut().zip(products).zip(bias) {
                    fold(o, v + b);
                }
            } else {
                for (o, &v) in out.iter_mut().zip(products) {
                    fold(o, v);
                }
            }
        }
    };
    for (offset, out) in out.chunks_exact_mut(c_out).enumerate() {
        let p = first + offset;
        let products = &products[offset * k * stride..(offset + 1) * k * stride];
        let weights = layer.edge_weights.map_or(&[][..], |w| &w.data[p * k..(p + 1) * k]);
        reduce_edges(out, products, weights);
    }
}

/// A thread's buffers for one block: its edges, padded with zero rows, and their products.
#[derive(Default)]
struct Scratch {
    edges: Vec<f32>,
    products: Vec<f32>,
}

thread_local! {
    static SCRATCH: RefCell<Scratch> = RefCell::default();
}

/// Inputs data, indices, gathered shape, own rows, then weight and bias where the layer has a product, then the edge
/// weights where the max is weighted; attributes alpha (0.01 when absent, as LeakyRelu's), product_alpha (absent:
/// the product is not activated), axis; one float32 output.
#[derive(Debug, Clone, Copy)]
pub struct EdgeLayerMax {
    pub product: bool,
    pub weighted: bool,
}

impl EdgeLayerMax {
    /// The three forms the networks have: a Gemm and a plain max (DGCNN's layers 1 and 2), a Gemm and a weighted
    /// max (GA's), a weighted max of the activated edges (GA's layer 3).
    pub const ALL: [EdgeLayerMax; 3] = [
        EdgeLayerMax { product: true, weighted: false },
        EdgeLayerMax { product: true, weighted: true },
        EdgeLayerMax { product: false, weighted: true },
    ];
    const PLAIN: Signature = Signature {
        name: "EdgeLayerMax",
        inputs: &[Float32, Int64, Int64, Float32, Float32, Float32],
        outputs: &[Float32],
    };
    const WEIGHTED: Signature = Signature {
        name: "EdgeLayerWeightedMax",
        inputs: &[Float32, Int64, Int64, Float32, Float32, Float32, Float32],
        outputs: &[Float32],
    };
    const EDGES_WEIGHTED: Signature =
        Signature { name: "EdgeWeightedMax", inputs: &[Float32, Int64, Int64, Float32, Float32], outputs: &[Float32] };
}

impl CustomOp for EdgeLayerMax {
    fn signature(&self) -> Signature {
        match (self.product, self.weighted) {
            (true, false) => Self::PLAIN,
            (true, true) => Self::WEIGHTED,
            (false, _) => Self::EDGES_WEIGHTED,
        }
    }

    fn kernel(&self, attributes: &KernelContext<'_>) -> Result<Compute, String> {
        let alpha = attributes.get::<f32>("alpha").unwrap_or(0.01);
        let product_alpha = attributes.get::<f32>("product_alpha");
        let axis = required_i64(attributes, "axis")?;
        if !alpha.is_finite() || product_alpha.is_some_and(|a| !a.is_finite()) {
            return Err(format!("alpha {alpha}, product_alpha {product_alpha:?}"));
        }
        let EdgeLayerMax { product, weighted } = *self;
        let inputs = self.signature().inputs.len();
        let mut columns = Columns::default();
        Ok(Box::new(move |ctx: &ComputeContext| {
            let values = (0..inputs).map(|i| input(ctx, i)).collect::<ort::Result<Vec<_>>>()?;
            let floats = |i: usize| values[i].try_extract_tensor::<f32>().map(|(s, d)| View { shape: s, data: d });
            let ints = |i: usize| values[i].try_extract_tensor::<i64>().map(|(s, d)| View { shape: s, data: d });
            let layer = EdgeLayer {
                data: floats(0)?,
                indices: ints(1)?,
                gathered: ints(2)?.data,
                own: floats(3)?,
                product: match product {
                    true => Some(Product { weight: floats(4)?, bias: floats(5)?, alpha: product_alpha }),
                    false => None,
                },
                edge_weights: if weighted { Some(floats(inputs - 1)?) } else { None },
                alpha,
                axis,
            };
            let dims = layer.dims().map_err(fail)?;
            let mut out = output(ctx, 0, dims.output.clone())?;
            let (_, out) = out.try_extract_tensor_mut::<f32>()?;
            on_session_threads(ctx, |for_each| edge_layer_max(&layer, &dims, &mut columns, out, for_each))
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::blocks::in_reverse_order;
    use crate::test_rng::centred;

    /// The chain node by node: the activated edges, their Gemm (transB) plus bias and its activation where there is
    /// a product, the weights, the max over k.
    fn reference(layer: &EdgeLayer, d: &Dims) -> Vec<f32> {
        let leaky = |v: f32, a: f32| if v < 0.0 { v * a } else { v };
        let mut out = vec![f32::NEG_INFINITY; d.points * d.c_out];
        for p in 0..d.points {
            for j in 0..d.k {
                let r = layer.indices.data[p * d.k + j] as usize;
                let edge: Vec<f32> = (0..d.c_in)
                    .map(|c| leaky(layer.data.data[r * d.c_in + c] + layer.own.data[p * d.c_in + c], layer.alpha))
                    .collect();
                for o in 0..d.c_out {
                    let mut v = match layer.product {
                        Some(product) => {
                            let w = &product.weight.data[o * d.c_in..(o + 1) * d.c_in];
                            let dot = edge.iter().zip(w).fold(0.0f32, |s, (&e, &w)| e.mul_add(w, s));
                            let v = dot + product.bias.data[o];
                            product.alpha.map_or(v, |a| leaky(v, a))
                        }
                        None => edge[o],
                    };
                    if let Some(w) = layer.edge_weights {
                        v *= w.data[p * d.k + j];
                    }
                    out[p * d.c_out + o] = max_nan(out[p * d.c_out + o], v);
                }
            }
        }
        out
    }

    #[test]
    fn a_layer_equals_its_chain_of_nodes() {
        // GA's layers 1 and 2 (weighted, the product activated), its layer 3 (no product: c_out = 0 here) and
        // DGCNN's (neither weighted nor activated); a patch that fills no whole block; two patches; k that does not
        // divide a block.
        for (b, n, k, c_in, c_out, weighted) in [
            (1, 2048, 16, 64, 64, true),
            (1, 2048, 16, 64, 0, true),
            (2, 100, 16, 37, 64, false),
            (1, 50, 7, 5, 3, true),
            (2, 3, 1, 2, 33, false),
            (2, 30, 5, 3, 0, true),
        ] {
            let with_product = c_out > 0;
            let c_out = if with_product { c_out } else { c_in };
            let rows = b * n;
            let data = centred(rows * c_in, 1 + n as u64);
            let mut rng = crate::test_rng::Rng(3);
            let indices: Vec<i64> =
                (0..rows * k).map(|_| ((rng.next() + 0.5) * rows as f32) as i64 % rows as i64).collect();
            let own = centred(rows * c_in, 4);
            let weight = centred(c_out * c_in, 5);
            let bias = centred(c_out, 6);
            let weights: Vec<f32> = centred(rows * k, 7).iter().map(|w| w + 1.0).collect();
            let (bi, ni, ki) = (b as i64, n as i64, k as i64);
            let shapes = (
                [rows as i64, c_in as i64],
                [rows as i64 * ki],
                [bi, ni, ki, c_in as i64],
                [bi, ni, 1, c_in as i64],
                [c_out as i64, c_in as i64],
                [c_out as i64],
                [bi, ni, ki, 1],
            );
            let layer = EdgeLayer {
                data: View { shape: &shapes.0, data: &data },
                indices: View { shape: &shapes.1, data: &indices },
                gathered: &shapes.2,
                own: View { shape: &shapes.3, data: &own },
                product: with_product.then_some(Product {
                    weight: View { shape: &shapes.4, data: &weight },
                    bias: View { shape: &shapes.5, data: &bias },
                    alpha: weighted.then_some(0.2),
                }),
                edge_weights: weighted.then_some(View { shape: &shapes.6, data: &weights }),
                alpha: 0.2,
                axis: 2,
            };
            let dims = layer.dims().unwrap();
            assert_eq!(dims.output, vec![bi, ni, c_out as i64]);
            let mut out = vec![f32::NAN; rows * c_out];
            edge_layer_max(&layer, &dims, &mut Columns::default(), &mut out, &in_reverse_order).unwrap();
            let want = reference(&layer, &dims);
            for (i, (g, w)) in out.iter().zip(&want).enumerate() {
                assert_eq!(g.to_bits(), w.to_bits(), "{b} x {n} x {k}, {c_in} -> {c_out}: output {i}");
            }
        }
    }

    #[test]
    fn shapes_other_than_the_networks_are_refused_by_name() {
        let data = centred(6 * 4, 1);
        let indices = [0i64, 1, 2, 3, 4, 5];
        let own = centred(6 * 4, 2);
        let weight = centred(3 * 4, 3);
        let bias = [0.0f32; 3];
        let layer = EdgeLayer {
            data: View { shape: &[6, 4], data: &data },
            indices: View { shape: &[6], data: &indices },
            gathered: &[1, 3, 2, 4],
            own: View { shape: &[1, 3, 1, 4], data: &own[..12] },
            product: Some(Product {
                weight: View { shape: &[3, 4], data: &weight },
                bias: View { shape: &[3], data: &bias },
                alpha: None,
            }),
            edge_weights: None,
            alpha: 0.2,
            axis: 2,
        };
        assert_eq!(layer.dims().unwrap().output, vec![1, 3, 3]);
        let refused = |l: EdgeLayer, says: &str| {
            let e = l.dims().unwrap_err();
            assert!(e.contains(says), "{e}");
        };
        refused(EdgeLayer { axis: 3, ..layer }, "not over the edges");
        let narrow = Product { weight: View { shape: &[3, 2], data: &weight[..6] }, ..layer.product.unwrap() };
        refused(EdgeLayer { product: Some(narrow), ..layer }, "weight");
        let halves =
            EdgeLayer { gathered: &[1, 3, 4, 2], own: View { shape: &[1, 3, 1, 2], data: &own[..6] }, ..layer };
        refused(halves, "not rows gathered");
        refused(EdgeLayer { own: View { shape: &[1, 3, 2, 4], data: &own }, ..layer }, "one row a point");
        let w = [1.0f32; 6];
        refused(EdgeLayer { edge_weights: Some(View { shape: &[1, 3, 2], data: &w }), ..layer }, "edge weights");
        let bad = [0i64, 1, 2, 3, 4, 6];
        let out_of_range = EdgeLayer { indices: View { shape: &[6], data: &bad }, ..layer };
        let dims = out_of_range.dims().unwrap();
        let mut out = vec![0.0; 9];
        let e = edge_layer_max(&out_of_range, &dims, &mut Columns::default(), &mut out, &in_reverse_order).unwrap_err();
        assert!(e.contains("out of 6 rows"), "{e}");
    }
}
