//! The rewrites the server makes to a model file before ONNX Runtime loads it on CPU, each the same function on
//! the server's own kernels (ONNX Runtime custom operators in the `geoattn` domain):
//!
//! - every ONNX `TopK` that selects the largest entries along the last axis without sorting them, of a `MatMul` by
//!   a transposed operand (the networks' feature-space neighbour selection: the top-k of each row of `L Rᵀ`),
//!   becomes with them one `geoattn:ProductTopK` ([`super::product_top_k`]), which never writes the product
//!   matrix; any other such TopK becomes `geoattn:RowTopK` ([`super::row_top_k`]), which answers the same indices;
//! - every `LeakyRelu(Add(Reshape(Gather(data, indices)), addend))` (an EdgeConv's first activation over its
//!   edges) becomes one `geoattn:GatherAddLeakyRelu` ([`super::gather_add_leaky_relu`]);
//! - every one-axis `ReduceMax` / `ReduceSum` of gathered neighbour rows, alone, times another tensor, or as the
//!   squared difference from another tensor (a single-layer EdgeConv's max; geometric attention's scores of the
//!   chosen pairs; a sharp head's sum over its context) becomes `geoattn:GatherMax` / `GatherSum` / `GatherDot` /
//!   `GatherSquaredDistance` ([`super::gather_reduce`]);
//! - every one-axis `ReduceMax(Mul(a, b))` (geometric attention's weighted max over neighbours) becomes
//!   `geoattn:MulMax`, and any other one-axis ReduceMax `geoattn:AxisMax` ([`super::mul_max`]);
//! - then every EdgeConv layer those made — `MulMax` or `AxisMax` of `Reshape([LeakyRelu](Gemm(Reshape(
//!   GatherAddLeakyRelu(..)))))` — becomes one `geoattn:EdgeLayerWeightedMax` / `EdgeLayerMax`
//!   ([`super::edge_layer`]), which never writes the edge tensors; and every last-axis `AxisMax` of a `MatMul`
//!   by a transposed operand (the global max over points) one `geoattn:ProductMax` ([`super::product_max`]);
//! - where the CPU has AVX-512 BF16 and the configuration allows it ([`DensePrecision`]), every `Gemm` or `MatMul`
//!   by a weight matrix that no neighbour selection reads (the layers past the last selection: the last EdgeConv's
//!   per-point products, the shared layer, the heads), with the `LeakyRelu` after it, becomes
//!   `geoattn:DenseBf16`, and every `ProductMax` of such a weight (the embedding's global max)
//!   `geoattn:ProductMaxBf16` ([`super::dense_bf16`]); every layer a selection reads stays float32, so each point's
//!   neighbours are the float32 graph's.
//!
//! A chain is fused only where nothing else reads its intermediate tensors. The patterns are matched on node
//! types, not tensor types: the loader serves the file as written where ONNX Runtime refuses the rewritten graph
//! (a matched chain over integer tensors, say). The file on disk stays standard ONNX, runnable anywhere; nothing
//! else in the graph is touched.

use std::collections::HashMap;

use ort::operator::OperatorDomain;
use prost::Message;

use super::custom_op::{CustomOp, Registered};
use super::dense_bf16::{self, DenseBf16, ProductMaxBf16};
use super::edge_layer::EdgeLayerMax;
use super::gather_add_leaky_relu::GatherAddLeakyRelu;
use super::gather_reduce::{GatherReduce, Reduction};
use super::mul_max::{AxisMax, MulMax};
use super::product_max::ProductMax;
use super::product_top_k::ProductTopK;
use super::row_top_k::RowTopK;

mod onnx {
    #![allow(clippy::all, missing_docs)]
    include!(concat!(env!("OUT_DIR"), "/onnx.rs"));
}

/// The custom operators' domain in the rewritten graphs.
pub const DOMAIN: &str = "geoattn";

/// The domain to register on every CPU session: graphs without its nodes are unaffected.
pub fn operators() -> ort::Result<OperatorDomain> {
    let mut domain = OperatorDomain::new(DOMAIN)?
        .add(Registered(RowTopK))?
        .add(Registered(ProductTopK))?
        .add(Registered(ProductMax))?
        .add(Registered(GatherAddLeakyRelu))?
        .add(Registered(MulMax))?
        .add(Registered(AxisMax))?
        .add(Registered(DenseBf16))?
        .add(Registered(ProductMaxBf16))?;
    for layer in EdgeLayerMax::ALL {
        domain = domain.add(Registered(layer))?;
    }
    for reduction in Reduction::ALL {
        domain = domain.add(Registered(GatherReduce(reduction)))?;
    }
    Ok(domain)
}

/// The rewrites, each of which can be made or left alone on its own.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Rewrite {
    /// Unsorted last-axis `TopK(MatMul(l, Transpose(r)))` to `ProductTopK`.
    ProductSelection,
    /// Any other unsorted last-axis `TopK` to `RowTopK`.
    NeighbourSelection,
    /// `LeakyRelu(Add(Reshape(Gather)))` to `GatherAddLeakyRelu`.
    EdgeActivations,
    /// Reductions of gathered rows to `GatherMax` / `GatherSum` / `GatherDot` / `GatherSquaredDistance`.
    NeighbourReductions,
    /// One-axis `ReduceMax` (of a product) to `MulMax` / `AxisMax`.
    WeightedMaxima,
    /// The EdgeConv layers the last two made to `EdgeLayerMax` / `EdgeLayerWeightedMax`.
    EdgeLayers,
    /// `AxisMax(MatMul(a, Transpose(b)))` to `ProductMax`.
    ProductMaxima,
    /// The dense layers no selection reads to `DenseBf16`.
    DenseBf16,
}

/// The precision of the dense layers past the networks' last neighbour selection on CPU.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum DensePrecision {
    /// bfloat16 products with float32 sums where the CPU has AVX-512 BF16, float32 elsewhere.
    #[default]
    Auto,
    /// float32 everywhere.
    Float32,
}

impl Rewrite {
    pub const ALL: [Rewrite; 8] = [
        Rewrite::ProductSelection,
        Rewrite::NeighbourSelection,
        Rewrite::EdgeActivations,
        Rewrite::NeighbourReductions,
        Rewrite::WeightedMaxima,
        Rewrite::EdgeLayers,
        Rewrite::ProductMaxima,
        Rewrite::DenseBf16,
    ];

    /// The rewrites this CPU makes at `precision`: all of them, but the bfloat16 layers only where the CPU has
    /// AVX-512 BF16 and `precision` is `Auto`.
    pub fn chosen(precision: DensePrecision) -> Vec<Rewrite> {
        let bf16 = precision == DensePrecision::Auto && dense_bf16::has_bf16_products();
        Rewrite::ALL.into_iter().filter(|&r| r != Rewrite::DenseBf16 || bf16).collect()
    }

    pub fn as_str(self) -> &'static str {
        match self {
            Rewrite::ProductSelection => "product-selection",
            Rewrite::NeighbourSelection => "neighbour-selection",
            Rewrite::EdgeActivations => "edge-activations",
            Rewrite::NeighbourReductions => "neighbour-reductions",
            Rewrite::WeightedMaxima => "weighted-maxima",
            Rewrite::EdgeLayers => "edge-layers",
            Rewrite::ProductMaxima => "product-maxima",
            Rewrite::DenseBf16 => "dense-bf16",
        }
    }
}

/// The model with every rewrite a CPU without AVX-512 BF16 makes.
#[cfg(test)]
fn for_cpu(model: &[u8]) -> Result<Option<Vec<u8>>, String> {
    for_cpu_with(model, &Rewrite::ALL[..Rewrite::ALL.len() - 1])
}

/// The model with the rewrites in `made`; `None` where there is nothing to rewrite, or the file keeps tensors
/// outside itself (which a model loaded from memory could not find).
pub fn for_cpu_with(model: &[u8], made: &[Rewrite]) -> Result<Option<Vec<u8>>, String> {
    let mut proto = onnx::ModelProto::decode(model).map_err(|e| format!("not an ONNX model: {e}"))?;
    let Some(graph) = proto.graph.as_mut() else { return Ok(None) };
    let external = onnx::tensor_proto::DataLocation::External as i32;
    if graph.initializer.iter().any(|t| t.data_location == Some(external)) {
        return Ok(None);
    }
    let mut rewritten = false;
    if made.contains(&Rewrite::ProductSelection) {
        rewritten |= fuse(graph, product_selections);
    }
    if made.contains(&Rewrite::NeighbourSelection) {
        for node in graph.node.iter_mut().filter(|n| is_unsorted_last_axis_top_k(n)) {
            node.op_type = Some(RowTopK::SIGNATURE.name.into());
            node.domain = Some(DOMAIN.into());
            node.attribute.clear();
            rewritten = true;
        }
    }
    let fusions: [(Rewrite, FindFusions); 5] = [
        (Rewrite::EdgeActivations, edge_activations),
        (Rewrite::NeighbourReductions, neighbour_reductions),
        (Rewrite::WeightedMaxima, weighted_maxima),
        (Rewrite::EdgeLayers, edge_layers),
        (Rewrite::ProductMaxima, product_maxima),
    ];
    for (rewrite, find) in fusions {
        if made.contains(&rewrite) {
            rewritten |= fuse(graph, find);
        }
    }
    // Last, so that the layers the kernels above took in (the edge layers' Gemms) are theirs.
    if made.contains(&Rewrite::DenseBf16) && fuse(graph, dense_layers) {
        add_zero_biases(graph);
        rewritten = true;
    }
    if !rewritten {
        return Ok(None);
    }
    drop_unused_constants(graph);
    if !proto.opset_import.iter().any(|o| o.domain.as_deref() == Some(DOMAIN)) {
        proto.opset_import.push(onnx::OperatorSetIdProto { domain: Some(DOMAIN.into()), version: Some(1) });
    }
    Ok(Some(proto.encode_to_vec()))
}

/// Removes the constants no node reads any more (a fused chain's axes and shapes: `Constant` nodes and
/// initializers): ONNX Runtime would warn about each one at every session's creation.
fn drop_unused_constants(graph: &mut onnx::GraphProto) {
    let read: std::collections::HashSet<String> = graph
        .node
        .iter()
        .flat_map(|n| n.input.iter().cloned())
        .chain(graph.output.iter().filter_map(|o| o.name.clone()))
        .collect();
    graph.node.retain(|n| !is_standard(n, "Constant") || n.output.iter().any(|o| read.contains(o)));
    let unused: std::collections::HashSet<String> =
        graph.initializer.iter().filter_map(|t| t.name.clone()).filter(|name| !read.contains(name)).collect();
    graph.initializer.retain(|t| t.name.as_ref().is_none_or(|name| !unused.contains(name)));
    graph.input.retain(|i| i.name.as_ref().is_none_or(|name| !unused.contains(name)));
}

/// ONNX `TopK` (opset >= 11 form: K as an input) with largest = 1, sorted = 0, axis = -1, and nothing else.
fn is_unsorted_last_axis_top_k(node: &onnx::NodeProto) -> bool {
    if !is_standard(node, "TopK") || node.input.len() != 2 || node.output.len() != 2 {
        return false;
    }
    let known = node.attribute.iter().all(|a| matches!(a.name.as_deref(), Some("largest" | "sorted" | "axis")));
    known
        && matches!(int_attribute(node, "largest"), None | Some(1))
        && int_attribute(node, "sorted") == Some(0)
        && matches!(int_attribute(node, "axis"), None | Some(-1))
}

/// A node of this server's domain, `op`.
fn is_ours(node: &onnx::NodeProto, op: &str) -> bool {
    node.op_type.as_deref() == Some(op) && node.domain.as_deref() == Some(DOMAIN)
}

fn is_standard(node: &onnx::NodeProto, op: &str) -> bool {
    node.op_type.as_deref() == Some(op) && node.domain.as_deref().unwrap_or("").is_empty()
}

fn int_attribute(node: &onnx::NodeProto, name: &str) -> Option<i64> {
    node.attribute.iter().find(|a| a.name.as_deref() == Some(name)).map(|a| a.i.unwrap_or(0))
}

/// A pattern's matches in a graph.
type FindFusions = fn(&Wiring) -> Vec<Fusion>;

/// A fused chain: the node that takes the place of the chain's last one, and the chain's other nodes.
struct Fusion {
    last: usize,
    node: onnx::NodeProto,
    earlier: Vec<usize>,
}

/// Who makes and who reads each tensor of a graph.
struct Wiring<'g> {
    graph: &'g onnx::GraphProto,
    producer: HashMap<&'g str, usize>,
    readers: HashMap<&'g str, usize>,
    /// The nodes that read each tensor (a node once however many of its inputs it is).
    reading: HashMap<&'g str, Vec<usize>>,
    outputs: std::collections::HashSet<&'g str>,
}

impl<'g> Wiring<'g> {
    fn new(graph: &'g onnx::GraphProto) -> Self {
        let producer =
            graph.node.iter().enumerate().flat_map(|(i, n)| n.output.iter().map(move |o| (o.as_str(), i))).collect();
        let mut readers: HashMap<&str, usize> = HashMap::new();
        let outputs: std::collections::HashSet<&str> = graph.output.iter().filter_map(|o| o.name.as_deref()).collect();
        for name in graph.node.iter().flat_map(|n| n.input.iter().map(String::as_str)).chain(outputs.iter().copied()) {
            *readers.entry(name).or_default() += 1;
        }
        let mut reading: HashMap<&str, Vec<usize>> = HashMap::new();
        for (i, n) in graph.node.iter().enumerate() {
            for name in &n.input {
                let r = reading.entry(name.as_str()).or_default();
                if r.last() != Some(&i) {
                    r.push(i);
                }
            }
        }
        Self { graph, producer, readers, reading, outputs }
    }

    /// The standard `op` node with `inputs` inputs and one output that makes `name`, when nothing else reads it.
    fn made_by(&self, name: &str, op: &str, inputs: usize) -> Option<usize> {
        let &i = self.producer.get(name)?;
        let n = &self.graph.node[i];
        let only_reader = self.readers.get(name) == Some(&1);
        (is_standard(n, op) && n.input.len() == inputs && n.output.len() == 1 && only_reader).then_some(i)
    }

    /// `name` = MatMul(left, Transpose(right, perm = [.., last, last - 1])), each read by the next node alone:
    /// (matmul, transpose, [left, right]).
    fn product_by_transposed(&self, name: &str) -> Option<(usize, usize, [String; 2])> {
        let g = self.graph;
        let matmul = self.made_by(name, "MatMul", 2)?;
        let transpose = self.made_by(&g.node[matmul].input[1], "Transpose", 1)?;
        let tn = &g.node[transpose];
        let perm = tn.attribute.iter().find(|a| a.name.as_deref() == Some("perm")).map(|a| a.ints.as_slice());
        perm.is_some_and(swaps_the_last_two_axes)
            .then(|| (matmul, transpose, [g.node[matmul].input[0].clone(), tn.input[0].clone()]))
    }

    /// `edges` = GatherAddLeakyRelu(d, i, s, o), read by nothing else: (its node, its inputs, its alpha).
    #[allow(clippy::type_complexity)]
    fn activated_edges(&self, edges: &str) -> Option<(Vec<usize>, Vec<String>, Vec<onnx::AttributeProto>)> {
        let &i = self.producer.get(edges)?;
        let n = &self.graph.node[i];
        if !is_ours(n, GatherAddLeakyRelu::SIGNATURE.name)
            || n.output.len() != 1
            || self.readers.get(edges) != Some(&1)
            || self.outputs.contains(edges)
        {
            return None;
        }
        let alpha = n.attribute.iter().filter(|a| a.name.as_deref() == Some("alpha")).cloned().collect();
        Some((vec![i], n.input.clone(), alpha))
    }

    /// `edges` = Reshape([LeakyRelu](Gemm(Reshape(GatherAddLeakyRelu(d, i, s, o), f), W, b)), u), each tensor read
    /// by the next node alone but for `Shape` nodes that only size the two Reshapes (`shape_only_readers`), the
    /// Gemm `transB` and unscaled: (the chain's nodes with those, the inputs (d, i, s, o, W, b), the attributes
    /// alpha and product_alpha where there are).
    #[allow(clippy::type_complexity)]
    fn edge_layer(&self, edges: &str) -> Option<(Vec<usize>, Vec<String>, Vec<onnx::AttributeProto>)> {
        let g = self.graph;
        let made = |name: &str, op: &str, inputs: usize| {
            let &i = self.producer.get(name)?;
            let n = &g.node[i];
            (is_standard(n, op) && n.input.len() == inputs && n.output.len() == 1).then_some(i)
        };
        let unflat = made(edges, "Reshape", 2)?;
        let product = &g.node[unflat].input[0];
        let (activation, gemm) = match made(product, "LeakyRelu", 1) {
            Some(a) => (Some(a), made(&g.node[a].input[0], "Gemm", 3)?),
            None => (None, made(product, "Gemm", 3)?),
        };
        let gn = &g.node[gemm];
        let float = |name: &str| gn.attribute.iter().find(|a| a.name.as_deref() == Some(name)).map(|a| a.f);
        let unit = |f: Option<Option<f32>>| matches!(f, None | Some(Some(1.0)));
        let plain = matches!(int_attribute(gn, "transA"), None | Some(0))
            && int_attribute(gn, "transB") == Some(1)
            && unit(float("alpha"))
            && unit(float("beta"));
        if !plain {
            return None;
        }
        let flat = made(&gn.input[0], "Reshape", 2)?;
        let &activated = self.producer.get(g.node[flat].input[0].as_str())?;
        let an = &g.node[activated];
        if !is_ours(an, GatherAddLeakyRelu::SIGNATURE.name) || an.output.len() != 1 {
            return None;
        }
        // Each tensor of the chain and the one node of it that reads it.
        let mut links = vec![(activated, flat), (flat, gemm)];
        links.extend(match activation {
            Some(a) => vec![(gemm, a), (a, unflat)],
            None => vec![(gemm, unflat)],
        });
        let (sizes, read_by) = ([flat, unflat], links.iter().map(|&(_, r)| r).collect::<Vec<_>>());
        let mut nodes = self.shape_only_readers(&links, &sizes)?;
        if self.readers.get(edges) != Some(&1) {
            return None;
        }
        let mut input = an.input.clone();
        input.extend([&gn.input[1], &gn.input[2]].map(String::clone));
        let mut attribute: Vec<_> =
            an.attribute.iter().filter(|a| a.name.as_deref() == Some("alpha")).cloned().collect();
        if let Some(a) = activation {
            let alpha = g.node[a].attribute.iter().find(|a| a.name.as_deref() == Some("alpha")).and_then(|a| a.f);
            attribute.push(float_attribute_proto("product_alpha", alpha.unwrap_or(0.01)));
        }
        nodes.extend(read_by);
        nodes.push(activated);
        Some((nodes, input, attribute))
    }

    /// Where each chain tensor (the output of `link.0`) is read by `link.1` and otherwise by `Shape` nodes only, and
    /// everything those make is read only by each other and as the shape input of the nodes `sizes`: those nodes
    /// (which go with the chain, its Reshapes taken to flatten and restore the edges). None otherwise.
    fn shape_only_readers(&self, links: &[(usize, usize)], sizes: &[usize]) -> Option<Vec<usize>> {
        let g = self.graph;
        let chain: std::collections::HashSet<usize> = links.iter().flat_map(|&(a, b)| [a, b]).collect();
        let mut found: Vec<usize> = Vec::new();
        let mut seen = std::collections::HashSet::new();
        for &(maker, reader) in links {
            let tensor = g.node[maker].output[0].as_str();
            if self.outputs.contains(tensor) {
                return None;
            }
            for &r in self.reading.get(tensor).into_iter().flatten() {
                if r == reader {
                    // The chain's next node reads it once, as its data.
                    if g.node[r].input.iter().filter(|i| i.as_str() == tensor).count() != 1
                        || g.node[r].input[0] != tensor
                    {
                        return None;
                    }
                } else if is_standard(&g.node[r], "Shape") && seen.insert(r) {
                    found.push(r);
                } else if !seen.contains(&r) {
                    return None;
                }
            }
        }
        // Follow what the Shape nodes make to where it is read.
        let mut next = 0;
        while next < found.len() {
            let node = &g.node[found[next]];
            next += 1;
            for out in &node.output {
                if self.outputs.contains(out.as_str()) {
                    return None;
                }
                for &r in self.reading.get(out.as_str()).into_iter().flatten() {
                    let rn = &g.node[r];
                    if sizes.contains(&r) && rn.input[1] == *out && rn.input[0] != *out {
                        continue;
                    }
                    if chain.contains(&r) {
                        return None;
                    }
                    if seen.insert(r) {
                        found.push(r);
                    }
                }
            }
        }
        // Nothing that sizes the Reshapes reads a chain tensor but through a Shape.
        let tensors: std::collections::HashSet<&str> =
            links.iter().map(|&(m, _)| g.node[m].output[0].as_str()).collect();
        let direct = found.iter().any(|&i| {
            !is_standard(&g.node[i], "Shape") && g.node[i].input.iter().any(|t| tensors.contains(t.as_str()))
        });
        (!direct).then_some(found)
    }

    /// `name` = Reshape(Gather(data, indices, axis 0), shape), read by one node only each: (gather, reshape).
    fn gathered_rows(&self, name: &str) -> Option<(usize, usize)> {
        let reshape = self.made_by(name, "Reshape", 2)?;
        let gather = self.made_by(&self.graph.node[reshape].input[0], "Gather", 2)?;
        let plain_reshape = matches!(int_attribute(&self.graph.node[reshape], "allowzero"), None | Some(0));
        let axis_zero = matches!(int_attribute(&self.graph.node[gather], "axis"), None | Some(0));
        (plain_reshape && axis_zero).then_some((gather, reshape))
    }

    /// Of a two-input node, the operand that is gathered rows (`gathered_rows`), with its rows' nodes, and the
    /// other operand: `(gather, reshape, other)`, the first operand tried first.
    fn gathered_operand<'n>(&self, node: &'n onnx::NodeProto) -> Option<(usize, usize, &'n String)> {
        (0..2).find_map(|side| {
            let (gather, reshape) = self.gathered_rows(&node.input[side])?;
            Some((gather, reshape, &node.input[1 - side]))
        })
    }

    /// The single axis a reduction with keepdims = 0 reduces: an `axes` attribute (ReduceMax, opset < 18) or a
    /// constant `axes` input (ReduceSum, opset >= 13).
    fn reduced_axis(&self, reduce: &onnx::NodeProto) -> Option<i64> {
        if int_attribute(reduce, "keepdims") != Some(0)
            || int_attribute(reduce, "noop_with_empty_axes").unwrap_or(0) != 0
        {
            return None;
        }
        let from_attribute =
            reduce.attribute.iter().find(|a| a.name.as_deref() == Some("axes")).map(|a| a.ints.clone());
        let axes = match (reduce.input.len(), from_attribute) {
            (1, Some(axes)) => axes,
            (2, None) => self.constant_ints(&reduce.input[1])?,
            _ => return None,
        };
        match axes[..] {
            [axis] => Some(axis),
            _ => None,
        }
    }

    /// The int64 values of a Constant node's output or an initializer.
    fn constant_ints(&self, name: &str) -> Option<Vec<i64>> {
        let tensor = match self.producer.get(name) {
            Some(&i) if is_standard(&self.graph.node[i], "Constant") => {
                self.graph.node[i].attribute.iter().find(|a| a.name.as_deref() == Some("value"))?.t.as_ref()?
            }
            Some(_) => return None,
            None => self.graph.initializer.iter().find(|t| t.name.as_deref() == Some(name))?,
        };
        if tensor.data_type != Some(onnx::tensor_proto::DataType::Int64 as i32) {
            return None;
        }
        match &tensor.raw_data {
            Some(raw) => {
                Some(raw.chunks_exact(8).map(|b| i64::from_le_bytes(b.try_into().expect("8 bytes"))).collect())
            }
            None => Some(tensor.int64_data.clone()),
        }
    }
}

fn custom_node(
    op: &str,
    last: &onnx::NodeProto,
    input: Vec<String>,
    attribute: Vec<onnx::AttributeProto>,
) -> onnx::NodeProto {
    onnx::NodeProto {
        name: last.name.as_ref().map(|n| format!("{n}/{op}")),
        op_type: Some(op.into()),
        domain: Some(DOMAIN.into()),
        input,
        output: last.output.clone(),
        attribute,
        ..Default::default()
    }
}

fn float_attribute_proto(name: &str, value: f32) -> onnx::AttributeProto {
    onnx::AttributeProto {
        name: Some(name.into()),
        f: Some(value),
        r#type: Some(onnx::attribute_proto::AttributeType::Float as i32),
        ..Default::default()
    }
}

fn int_attribute_proto(name: &str, value: i64) -> onnx::AttributeProto {
    onnx::AttributeProto {
        name: Some(name.into()),
        i: Some(value),
        r#type: Some(onnx::attribute_proto::AttributeType::Int as i32),
        ..Default::default()
    }
}

/// `TopK(MatMul(left, Transpose(right, perm = [.., last, last - 1])), K)`, unsorted along the last axis ->
/// `ProductTopK(left, right, K)`.
fn product_selections(w: &Wiring) -> Vec<Fusion> {
    let g = w.graph;
    let mut fusions = Vec::new();
    for (t, top_k) in g.node.iter().enumerate() {
        if !is_unsorted_last_axis_top_k(top_k) {
            continue;
        }
        let Some((matmul, transpose, [left, right])) = w.product_by_transposed(&top_k.input[0]) else { continue };
        let input = vec![left, right, top_k.input[1].clone()];
        let node = custom_node(ProductTopK::SIGNATURE.name, top_k, input, vec![]);
        fusions.push(Fusion { last: t, node, earlier: vec![matmul, transpose] });
    }
    fusions
}

/// `AxisMax(MatMul(a, Transpose(b, perm = [.., last, last - 1])))` -> `ProductMax(a, b)` (the axis checked by
/// the kernel: the product's last).
fn product_maxima(w: &Wiring) -> Vec<Fusion> {
    let g = w.graph;
    let mut fusions = Vec::new();
    for (l, reduce) in g.node.iter().enumerate() {
        if !is_ours(reduce, AxisMax::SIGNATURE.name) || reduce.input.len() != 1 || reduce.output.len() != 1 {
            continue;
        }
        let Some((matmul, transpose, input)) = w.product_by_transposed(&reduce.input[0]) else { continue };
        let input = input.to_vec();
        let node = custom_node(ProductMax::SIGNATURE.name, reduce, input, reduce.attribute.clone());
        fusions.push(Fusion { last: l, node, earlier: vec![matmul, transpose] });
    }
    fusions
}

/// `perm` = [0, 1, .., r - 3, r - 1, r - 2].
fn swaps_the_last_two_axes(perm: &[i64]) -> bool {
    let r = perm.len();
    r >= 2
        && perm[..r - 2].iter().enumerate().all(|(i, &p)| p == i as i64)
        && perm[r - 2] == r as i64 - 1
        && perm[r - 1] == r as i64 - 2
}

/// `LeakyRelu(Add(Reshape(Gather(data, indices)), addend))` (either Add operand) -> `GatherAddLeakyRelu(data,
/// indices, shape, addend)`.
fn edge_activations(w: &Wiring) -> Vec<Fusion> {
    let g = w.graph;
    let mut fusions = Vec::new();
    for (l, leaky) in g.node.iter().enumerate() {
        if !is_standard(leaky, "LeakyRelu") || leaky.input.len() != 1 || leaky.output.len() != 1 {
            continue;
        }
        let Some(add) = w.made_by(&leaky.input[0], "Add", 2) else { continue };
        let Some((gather, reshape, addend)) = w.gathered_operand(&g.node[add]) else { continue };
        let (gn, rn) = (&g.node[gather], &g.node[reshape]);
        let input = vec![gn.input[0].clone(), gn.input[1].clone(), rn.input[1].clone(), addend.clone()];
        let alpha = leaky.attribute.iter().filter(|a| a.name.as_deref() == Some("alpha")).cloned().collect();
        let node = custom_node(GatherAddLeakyRelu::SIGNATURE.name, leaky, input, alpha);
        fusions.push(Fusion { last: l, node, earlier: vec![add, reshape, gather] });
    }
    fusions
}

/// `ReduceMax(Reshape(Gather(data, indices)))` -> `GatherMax(data, indices, shape)`, `ReduceSum` of the same ->
/// `GatherSum(data, indices, shape)`;
/// `ReduceSum(Mul(Reshape(Gather(data, indices)), other))` (either operand) -> `GatherDot(data, indices, shape,
/// other)`; `ReduceSum(Mul(d, d))`, `d = Sub(Reshape(Gather(data, indices)), other)` (either operand: the
/// square is the same) -> `GatherSquaredDistance(data, indices, shape, other)`.
fn neighbour_reductions(w: &Wiring) -> Vec<Fusion> {
    let g = w.graph;
    let mut fusions = Vec::new();
    for (l, reduce) in g.node.iter().enumerate() {
        let (max, sum) = (is_standard(reduce, "ReduceMax"), is_standard(reduce, "ReduceSum"));
        if !(max || sum) || reduce.output.len() != 1 {
            continue;
        }
        let Some(axis) = w.reduced_axis(reduce) else { continue };
        let attribute = vec![int_attribute_proto("axis", axis)];
        let fusion =
            |reduction: Reduction, (gather, reshape): (usize, usize), other: Option<&String>, more: &[usize]| {
                let (gn, rn) = (&g.node[gather], &g.node[reshape]);
                let mut input = vec![gn.input[0].clone(), gn.input[1].clone(), rn.input[1].clone()];
                input.extend(other.cloned());
                let mut earlier = more.to_vec();
                earlier.extend([reshape, gather]);
                Fusion { last: l, node: custom_node(reduction.op_type(), reduce, input, attribute.clone()), earlier }
            };
        if let Some(rows) = w.gathered_rows(&reduce.input[0]) {
            fusions.push(fusion(if max { Reduction::Max } else { Reduction::Sum }, rows, None, &[]));
            continue;
        }
        if max {
            continue;
        }
        let Some(mul) = w.made_by(&reduce.input[0], "Mul", 2) else { continue };
        let mn = &g.node[mul];
        if let Some((gather, reshape, other)) = w.gathered_operand(mn) {
            fusions.push(fusion(Reduction::Dot, (gather, reshape), Some(other), &[mul]));
            continue;
        }
        // d * d: one Sub read twice by the Mul, and by nothing else.
        let Some(&sub) = w.producer.get(mn.input[0].as_str()) else { continue };
        let sn = &g.node[sub];
        let squared = mn.input[0] == mn.input[1] && w.readers.get(mn.input[0].as_str()) == Some(&2);
        if !squared || !is_standard(sn, "Sub") || sn.input.len() != 2 || sn.output.len() != 1 {
            continue;
        }
        if let Some((gather, reshape, other)) = w.gathered_operand(sn) {
            fusions.push(fusion(Reduction::SquaredDistance, (gather, reshape), Some(other), &[mul, sub]));
        }
    }
    fusions
}

/// `ReduceMax(Mul(a, b))` over one axis -> `MulMax(a, b)` (geometric attention's weighted max over neighbours);
/// any other one-axis ReduceMax -> `AxisMax`.
fn weighted_maxima(w: &Wiring) -> Vec<Fusion> {
    let g = w.graph;
    let mut fusions = Vec::new();
    for (l, reduce) in g.node.iter().enumerate() {
        if !is_standard(reduce, "ReduceMax") || reduce.output.len() != 1 {
            continue;
        }
        let Some(axis) = w.reduced_axis(reduce) else { continue };
        let attribute = vec![int_attribute_proto("axis", axis)];
        match w.made_by(&reduce.input[0], "Mul", 2) {
            Some(mul) => {
                let node = custom_node(MulMax::SIGNATURE.name, reduce, g.node[mul].input.clone(), attribute);
                fusions.push(Fusion { last: l, node, earlier: vec![mul] });
            }
            None => {
                let node = custom_node(AxisMax::SIGNATURE.name, reduce, vec![reduce.input[0].clone()], attribute);
                fusions.push(Fusion { last: l, node, earlier: vec![] });
            }
        }
    }
    fusions
}

/// `MulMax(Reshape(LeakyRelu(Gemm(Reshape(GatherAddLeakyRelu(d, i, s, o), f), W, b)), u), w)` (either MulMax
/// operand) -> `EdgeLayerWeightedMax(d, i, s, o, W, b, w)`; `AxisMax(Reshape([LeakyRelu](Gemm(..)), u))` ->
/// `EdgeLayerMax(d, i, s, o, W, b)`; `MulMax(GatherAddLeakyRelu(d, i, s, o), w)` -> `EdgeWeightedMax(d, i, s, o,
/// w)`. The Gemm transposes W and nothing else, unscaled; the two Reshapes flatten the edges for it and shape its
/// product back (what an exporter writes there, sized by `Shape` nodes of the chain's own tensors, which go with it).
fn edge_layers(w: &Wiring) -> Vec<Fusion> {
    let g = w.graph;
    let mut fusions = Vec::new();
    for (l, reduce) in g.node.iter().enumerate() {
        let (weighted, plain) = (is_ours(reduce, MulMax::SIGNATURE.name), is_ours(reduce, AxisMax::SIGNATURE.name));
        if !(weighted || plain) || reduce.output.len() != 1 {
            continue;
        }
        let layer = |edges: &String| {
            let with_product = w.edge_layer(edges).map(|layer| (layer, true));
            with_product.or_else(|| weighted.then(|| w.activated_edges(edges).map(|layer| (layer, false))).flatten())
        };
        let found = if weighted {
            (0..2).find_map(|side| Some((layer(&reduce.input[side])?, Some(&reduce.input[1 - side]))))
        } else {
            layer(&reduce.input[0]).map(|layer| (layer, None))
        };
        let Some((((earlier, mut input, mut attribute), product), edge_weights)) = found else { continue };
        input.extend(edge_weights.cloned());
        attribute.extend(reduce.attribute.iter().filter(|a| a.name.as_deref() == Some("axis")).cloned());
        let signature = EdgeLayerMax { product, weighted }.signature();
        let node = custom_node(signature.name, reduce, input, attribute);
        fusions.push(Fusion { last: l, node, earlier });
    }
    fusions
}

/// Applies one pass of fusions (disjoint chains): each chain's last node becomes the fused node, which keeps the
/// graph's order topological (every input of the chain is made before its last node), and its other nodes go.
/// Whether anything was fused.
/// `Gemm(x, W, b)` (`transA` 0, unscaled, `b` [columns] or none) and `MatMul(x, W)`, `W` a float32 matrix among the
/// initializers and not a graph input, that no neighbour selection reads (`read_by_selections`), with the `LeakyRelu` that alone reads
/// it where there is one -> `DenseBf16(x, W, b)`; a MatMul's bias is `zero_bias(W)`, which `add_zero_biases` makes.
fn dense_layers(w: &Wiring) -> Vec<Fusion> {
    let g = w.graph;
    let selected = read_by_selections(w);
    // A weight is an initializer that no feed can override (not also a graph input): the kernel packs it once.
    let weight = |name: &str| {
        let fed = g.input.iter().any(|i| i.name.as_deref() == Some(name));
        let matrix = |t: &&onnx::TensorProto| t.data_type == Some(FLOAT) && t.dims.len() == 2;
        g.initializer.iter().find(|t| t.name.as_deref() == Some(name)).filter(matrix).filter(|_| !fed)
    };
    let mut fusions = Vec::new();
    for (i, node) in g.node.iter().enumerate() {
        if selected[i] || node.output.len() != 1 {
            continue;
        }
        if is_ours(node, ProductMax::SIGNATURE.name) && weight(&node.input[0]).is_some() {
            let mut embedding = node.clone();
            embedding.op_type = Some(ProductMaxBf16::SIGNATURE.name.into());
            embedding.name = node.name.as_ref().map(|n| format!("{n}/{}", ProductMaxBf16::SIGNATURE.name));
            fusions.push(Fusion { last: i, node: embedding, earlier: vec![] });
            continue;
        }
        let (transposed, bias) = if is_standard(node, "MatMul") && node.input.len() == 2 {
            (false, None)
        } else if is_standard(node, "Gemm") && (2..=3).contains(&node.input.len()) {
            let float = |name: &str| node.attribute.iter().find(|a| a.name.as_deref() == Some(name)).map(|a| a.f);
            let unit = |f: Option<Option<f32>>| matches!(f, None | Some(Some(1.0)));
            if !matches!(int_attribute(node, "transA"), None | Some(0)) || !unit(float("alpha")) || !unit(float("beta"))
            {
                continue;
            }
            let bias = node.input.get(2).filter(|b| !b.is_empty()).cloned();
            (int_attribute(node, "transB") == Some(1), bias)
        } else {
            continue;
        };
        let Some(w_tensor) = weight(&node.input[1]) else { continue };
        let columns = if transposed { w_tensor.dims[0] } else { w_tensor.dims[1] };
        if let Some(b) = &bias {
            let is_vector = g.initializer.iter().any(|t| t.name.as_ref() == Some(b) && t.dims == [columns]);
            if !is_vector {
                continue;
            }
        }
        let bias = bias.unwrap_or_else(|| zero_bias(&node.input[1], columns));
        let out = node.output[0].as_str();
        let activation = w.reading.get(out).and_then(|r| match r[..] {
            [a] if w.readers.get(out) == Some(&1) && !w.outputs.contains(out) => {
                let an = &g.node[a];
                (is_standard(an, "LeakyRelu") && an.input.len() == 1 && an.output.len() == 1).then_some(a)
            }
            _ => None,
        });
        let mut attribute = vec![int_attribute_proto("transposed", transposed as i64)];
        let input = vec![node.input[0].clone(), node.input[1].clone(), bias];
        let fusion = match activation {
            Some(a) => {
                let alpha = g.node[a].attribute.iter().find(|t| t.name.as_deref() == Some("alpha")).and_then(|t| t.f);
                attribute.push(float_attribute_proto("alpha", alpha.unwrap_or(0.01)));
                let mut fused = custom_node(DenseBf16::SIGNATURE.name, &g.node[a], input, attribute);
                fused.name = node.name.as_ref().map(|n| format!("{n}/{}", DenseBf16::SIGNATURE.name));
                Fusion { last: a, node: fused, earlier: vec![i] }
            }
            None => Fusion {
                last: i,
                node: custom_node(DenseBf16::SIGNATURE.name, node, input, attribute),
                earlier: vec![],
            },
        };
        fusions.push(fusion);
    }
    fusions
}

const FLOAT: i32 = onnx::tensor_proto::DataType::Float as i32;

/// The name of the zero bias of a layer of weight `weight` and `columns` columns.
fn zero_bias(weight: &str, columns: i64) -> String {
    format!("{weight}/zero_bias_{columns}")
}

/// The zero biases (`zero_bias`) the `DenseBf16` nodes read, as initializers.
fn add_zero_biases(graph: &mut onnx::GraphProto) {
    let have: std::collections::HashSet<String> = graph.initializer.iter().filter_map(|t| t.name.clone()).collect();
    let mut made = std::collections::HashSet::new();
    for node in graph.node.iter().filter(|n| is_ours(n, DenseBf16::SIGNATURE.name)) {
        let name = &node.input[2];
        let Some((_, columns)) = name.rsplit_once("/zero_bias_") else { continue };
        let Ok(columns) = columns.parse::<i64>() else { continue };
        if have.contains(name) || !made.insert(name.clone()) {
            continue;
        }
        graph.initializer.push(onnx::TensorProto {
            name: Some(name.clone()),
            data_type: Some(FLOAT),
            dims: vec![columns],
            raw_data: Some(vec![0; columns as usize * 4]),
            ..Default::default()
        });
    }
}

/// For each node, whether a neighbour selection (`TopK`, `RowTopK`, `ProductTopK`) reads what it makes, directly
/// or through other nodes.
fn read_by_selections(w: &Wiring) -> Vec<bool> {
    let g = w.graph;
    let is_selection = |n: &onnx::NodeProto| {
        is_standard(n, "TopK") || is_ours(n, RowTopK::SIGNATURE.name) || is_ours(n, ProductTopK::SIGNATURE.name)
    };
    let mut marked = vec![false; g.node.len()];
    let mut pending: Vec<&str> =
        g.node.iter().filter(|n| is_selection(n)).flat_map(|n| n.input.iter().map(String::as_str)).collect();
    while let Some(tensor) = pending.pop() {
        if let Some(&p) = w.producer.get(tensor)
            && !marked[p]
        {
            marked[p] = true;
            pending.extend(g.node[p].input.iter().map(String::as_str));
        }
    }
    marked
}

fn fuse(graph: &mut onnx::GraphProto, find: FindFusions) -> bool {
    let fusions = find(&Wiring::new(graph));
    if fusions.is_empty() {
        return false;
    }
    let mut remove = vec![false; graph.node.len()];
    let mut replacement = HashMap::new();
    for f in fusions {
        for &i in &f.earlier {
            remove[i] = true;
        }
        replacement.insert(f.last, f.node);
    }
    let nodes = std::mem::take(&mut graph.node);
    graph.node = nodes
        .into_iter()
        .enumerate()
        .filter(|(i, _)| !remove[*i])
        .map(|(i, n)| replacement.remove(&i).unwrap_or(n))
        .collect();
    true
}

#[cfg(test)]
mod tests {
    use super::*;

    fn shipped(name: &str) -> Vec<u8> {
        std::fs::read(concat!(env!("CARGO_MANIFEST_DIR"), "/models/").to_owned() + name).expect("the shipped model")
    }

    fn count(model: &[u8], op: &str) -> usize {
        let graph = onnx::ModelProto::decode(model).unwrap().graph.unwrap();
        graph.node.iter().filter(|n| n.op_type.as_deref() == Some(op)).count()
    }

    #[test]
    fn the_layers_no_selection_reads_go_to_bf16_with_their_activations() {
        for file in ["ga.onnx", "dgcnn.onnx"] {
            let model = shipped(file);
            let float = for_cpu(&model).unwrap().expect("something to rewrite");
            let bf16 = for_cpu_with(&model, &Rewrite::ALL).unwrap().expect("something to rewrite");
            let graph = onnx::ModelProto::decode(&*bf16).unwrap().graph.unwrap();
            assert_well_formed(&graph, file);
            // Walking back from every selection's operands meets standard layers only.
            let producer: HashMap<&str, &onnx::NodeProto> =
                graph.node.iter().flat_map(|n| n.output.iter().map(move |o| (o.as_str(), n))).collect();
            let mut pending: Vec<&str> = graph
                .node
                .iter()
                .filter(|n| is_ours(n, ProductTopK::SIGNATURE.name))
                .flat_map(|n| n.input.iter().map(String::as_str))
                .collect();
            let mut seen = std::collections::HashSet::new();
            while let Some(t) = pending.pop() {
                if let Some(n) = producer.get(t).filter(|_| seen.insert(t)) {
                    assert!(!is_ours(n, DenseBf16::SIGNATURE.name), "{file}: a selection reads {:?}", n.name);
                    pending.extend(n.input.iter().map(String::as_str));
                }
            }
            // Every other layer by a weight is bfloat16, with the LeakyRelu that alone reads it where there is one.
            let dense: Vec<&onnx::NodeProto> =
                graph.node.iter().filter(|n| is_ours(n, DenseBf16::SIGNATURE.name)).collect();
            let layers =
                count(&float, "Gemm") + count(&float, "MatMul") - count(&bf16, "Gemm") - count(&bf16, "MatMul");
            assert_eq!(dense.len(), layers, "{file}");
            let activated =
                dense.iter().filter(|n| n.attribute.iter().any(|a| a.name.as_deref() == Some("alpha"))).count();
            assert_eq!(count(&float, "LeakyRelu") - count(&bf16, "LeakyRelu"), activated, "{file}");
            // GA: layer 3's two per-point products, the shared layer's two, the heads' first layer, the sharp
            // context's two, two layers of each head. DGCNN: no per-point products past its last selection (its
            // layer 3 takes the max first), no sharp context. Both: the heads' middle layers with their LeakyRelu.
            let want = if file == "ga.onnx" { (11, 2) } else { (9, 3) };
            assert_eq!((dense.len(), activated), want, "{file}");
            // And the embedding's global max over points.
            assert_eq!((count(&bf16, "ProductMax"), count(&bf16, "ProductMaxBf16")), (0, 1), "{file}");
            for n in &dense {
                let name = n.name.as_deref().unwrap_or("");
                assert!(!name.contains("/select/") && !name.starts_with("/ec1/"), "{file}: {name}");
                // Its bias is an initializer of its width (zeros for a MatMul's).
                let bias = graph.initializer.iter().find(|t| t.name.as_ref() == Some(&n.input[2])).expect("a bias");
                assert_eq!(bias.dims.len(), 1, "{file}: {name}");
            }
        }
    }

    #[test]
    fn the_selections_and_edge_activations_are_rewritten_and_nothing_else() {
        // GA selects three times in feature space, DGCNN twice (its layer 1 takes the server's xyz kNN). Both
        // activate edge features after a gather in layers 1 and 2; GA in layer 3 too, where DGCNN takes the max
        // over neighbours first. GA's layers 2 and 3 score their chosen pairs (a dot product and a squared
        // distance each); its sharp head takes the max and the sum of its neighbours' shared features.
        // The other maxima (DGCNN's layers 1 and 2 over neighbours, both nets' global max over points) are AxisMax.
        let fused =
            ["GatherAddLeakyRelu", "GatherMax", "GatherSum", "GatherDot", "GatherSquaredDistance", "MulMax", "AxisMax"];
        let cases = [("ga.onnx", 3, [3, 1, 1, 2, 2, 3, 1]), ("dgcnn.onnx", 2, [2, 1, 0, 0, 0, 0, 3])];
        for (file, selections, counts) in cases {
            let model = shipped(file);
            assert_eq!((count(&model, "TopK"), count(&model, "ProductTopK")), (selections, 0), "{file}");
            let later = [Rewrite::EdgeLayers, Rewrite::ProductMaxima, Rewrite::DenseBf16];
            let before_layers: Vec<Rewrite> = Rewrite::ALL.into_iter().filter(|r| !later.contains(r)).collect();
            let rewritten = for_cpu_with(&model, &before_layers).unwrap().expect("something to rewrite");
            // Each selection is the top-k of a product by a transposed operand: the three nodes become one.
            assert_eq!((count(&rewritten, "TopK"), count(&rewritten, "RowTopK")), (0, 0), "{file}");
            assert_eq!(count(&rewritten, "ProductTopK"), selections, "{file}");
            assert_eq!(count(&model, "MatMul") - count(&rewritten, "MatMul"), selections, "{file}");
            assert_eq!(count(&model, "Transpose") - count(&rewritten, "Transpose"), selections, "{file}");
            let without = for_cpu_with(&model, &[Rewrite::NeighbourSelection]).unwrap().expect("selections");
            assert_eq!((count(&without, "TopK"), count(&without, "RowTopK")), (0, selections), "{file}");
            let [edges, maxima, sums, dots, distances, weighted, whole] = counts;
            for (op, n) in fused.iter().zip(counts) {
                assert_eq!(count(&rewritten, op), n, "{file}: {op}");
            }
            assert_eq!(count(&model, "LeakyRelu") - count(&rewritten, "LeakyRelu"), edges, "{file}");
            let gathers = edges + maxima + sums + dots + distances;
            assert_eq!(count(&model, "Gather") - count(&rewritten, "Gather"), gathers, "{file}");
            assert_eq!(count(&rewritten, "ReduceMax"), 0, "{file}");
            assert_eq!(count(&model, "ReduceMax"), maxima + weighted + whole, "{file}");
            assert_eq!(count(&model, "ReduceSum") - count(&rewritten, "ReduceSum"), sums + dots + distances, "{file}");
            assert_eq!(count(&model, "Sub") - count(&rewritten, "Sub"), distances, "{file}");
            let (before, after) =
                (onnx::ModelProto::decode(&*model).unwrap(), onnx::ModelProto::decode(&*rewritten).unwrap());
            let (g0, g1) = (before.graph.unwrap(), after.graph.unwrap());
            assert_eq!(g0.initializer, g1.initializer);
            // Each chain of n standard nodes became one node, and the constants only a chain read went with it
            // (GA's sharp head sums its neighbours over axes a Constant node gives).
            let gone = 2 * selections + 3 * edges + 2 * (maxima + sums) + 3 * dots + 4 * distances + weighted;
            let constants = |g: &onnx::GraphProto| g.node.iter().filter(|n| is_standard(n, "Constant")).count();
            let unread = constants(&g0) - constants(&g1);
            assert_eq!(unread, if file == "ga.onnx" { 1 } else { 0 }, "{file}");
            assert_eq!(g0.node.len(), g1.node.len() + gone + unread, "{file}");
            let read: std::collections::HashSet<&String> = g1.node.iter().flat_map(|n| &n.input).collect();
            let dead =
                g1.node.iter().filter(|n| is_standard(n, "Constant") && !n.output.iter().any(|o| read.contains(o)));
            assert_eq!(dead.count(), 0, "{file}: a constant nobody reads (ONNX Runtime warns of each)");
            assert_eq!(before.metadata_props, after.metadata_props);
            assert!(after.opset_import.iter().any(|o| o.domain.as_deref() == Some(DOMAIN)));
            assert_well_formed(&g1, file);

            // Then the layers with a Gemm past their edge activation (GA's and DGCNN's layers 1 and 2) become one
            // node each, with the Shape nodes that sized their Reshapes, and GA's layer 3 (the activated edges'
            // weighted max, no Gemm) one too. The global max over points (of a MatMul by the transposed features)
            // becomes a ProductMax.
            let layered = for_cpu(&model).unwrap().expect("something to rewrite");
            let (weighted_layers, plain_layers, edge_maxima) = if file == "ga.onnx" { (2, 0, 1) } else { (0, 2, 0) };
            assert_eq!(count(&layered, "EdgeLayerWeightedMax"), weighted_layers, "{file}");
            assert_eq!(count(&layered, "EdgeLayerMax"), plain_layers, "{file}");
            assert_eq!(count(&layered, "EdgeWeightedMax"), edge_maxima, "{file}");
            assert_eq!(count(&layered, "GatherAddLeakyRelu"), edges - 2 - edge_maxima, "{file}");
            assert_eq!(count(&layered, "MulMax"), weighted - weighted_layers - edge_maxima, "{file}");
            assert_eq!(count(&layered, "AxisMax"), whole - plain_layers - 1, "{file}");
            assert_eq!(count(&layered, "ProductMax"), 1, "{file}");
            assert_eq!(count(&rewritten, "MatMul") - count(&layered, "MatMul"), 1, "{file}");
            assert_eq!(count(&rewritten, "Gemm") - count(&layered, "Gemm"), 2, "{file}");
            assert_eq!(count(&rewritten, "LeakyRelu") - count(&layered, "LeakyRelu"), weighted_layers, "{file}");
            assert!(count(&rewritten, "Shape") > count(&layered, "Shape"), "{file}");
            assert_well_formed(&onnx::ModelProto::decode(&*layered).unwrap().graph.unwrap(), file);
        }
    }

    /// Every tensor a node reads is made before it (or is a graph input or weight).
    fn assert_well_formed(g: &onnx::GraphProto, file: &str) {
        let mut known: std::collections::HashSet<String> = g
            .input
            .iter()
            .filter_map(|i| i.name.clone())
            .chain(g.initializer.iter().filter_map(|t| t.name.clone()))
            .collect();
        known.insert(String::new());
        for node in &g.node {
            for input in &node.input {
                assert!(known.contains(input), "{file}: {input} read before it is made");
            }
            known.extend(node.output.iter().cloned());
        }
        for output in g.output.iter().filter_map(|o| o.name.as_ref()) {
            assert!(known.contains(output), "{file}: output {output} not made");
        }
    }

    /// A graph of `nodes` whose outputs are `outputs`.
    fn graph(nodes: Vec<onnx::NodeProto>, outputs: &[&str]) -> onnx::GraphProto {
        onnx::GraphProto {
            node: nodes,
            output: outputs
                .iter()
                .map(|o| onnx::ValueInfoProto { name: Some(o.to_string()), ..Default::default() })
                .collect(),
            ..Default::default()
        }
    }

    fn node(op: &str, inputs: &[&str], output: &str) -> onnx::NodeProto {
        onnx::NodeProto {
            op_type: Some(op.into()),
            input: inputs.iter().map(|s| s.to_string()).collect(),
            output: vec![output.into()],
            ..Default::default()
        }
    }

    #[test]
    fn an_edge_chain_whose_parts_are_read_elsewhere_stays() {
        let chain = || {
            vec![
                node("Gather", &["data", "idx"], "g"),
                node("Reshape", &["g", "shape"], "r"),
                node("Add", &["own", "r"], "a"),
                node("LeakyRelu", &["a"], "y"),
            ]
        };
        let mut g = graph(chain(), &["y"]);
        assert!(fuse(&mut g, edge_activations), "the addend on either side");
        assert_eq!(g.node.len(), 1);
        assert_eq!(g.node[0].input, vec!["data", "idx", "shape", "own"]);
        assert_eq!(g.node[0].output, vec!["y"]);
        for read_elsewhere in ["g", "r", "a"] {
            let mut nodes = chain();
            nodes.push(node("Neg", &[read_elsewhere], "other"));
            let mut g = graph(nodes, &["y", "other"]);
            assert!(!fuse(&mut g, edge_activations), "{read_elsewhere} is read by another node");
            let mut g = graph(chain(), &["y", read_elsewhere]);
            assert!(!fuse(&mut g, edge_activations), "{read_elsewhere} is a graph output");
        }
        let mut nodes = chain();
        nodes[0].attribute = vec![onnx::AttributeProto { name: Some("axis".into()), i: Some(1), ..Default::default() }];
        assert!(!fuse(&mut graph(nodes, &["y"]), edge_activations), "a gather along another axis");
    }

    #[test]
    fn a_gathered_sum_becomes_gather_sum_and_a_plain_sum_stays() {
        let keepdims = onnx::AttributeProto { name: Some("keepdims".into()), i: Some(0), ..Default::default() };
        let mut sum = node("ReduceSum", &["r", "axes"], "y");
        sum.attribute = vec![keepdims.clone()];
        let mut plain = node("ReduceSum", &["x", "axes"], "z");
        plain.attribute = vec![keepdims];
        let axes = onnx::TensorProto {
            name: Some("axes".into()),
            dims: vec![1],
            data_type: Some(onnx::tensor_proto::DataType::Int64 as i32),
            int64_data: vec![2],
            ..Default::default()
        };
        let mut g = onnx::GraphProto {
            node: vec![node("Gather", &["data", "idx"], "g"), node("Reshape", &["g", "shape"], "r"), sum, plain],
            initializer: vec![axes],
            output: ["y", "z"]
                .iter()
                .map(|o| onnx::ValueInfoProto { name: Some(o.to_string()), ..Default::default() })
                .collect(),
            ..Default::default()
        };
        assert!(fuse(&mut g, neighbour_reductions));
        let ops: Vec<_> = g.node.iter().map(|n| n.op_type.clone().unwrap()).collect();
        assert_eq!(ops, ["GatherSum", "ReduceSum"]);
        assert_eq!(g.node[0].input, vec!["data", "idx", "shape"]);
        assert_eq!(g.node[0].attribute[0].i, Some(2));
    }

    #[test]
    fn a_selection_from_a_product_by_a_transposed_operand_fuses_and_other_products_stay() {
        let ints = |name: &str, v: &[i64]| onnx::AttributeProto {
            name: Some(name.into()),
            ints: v.to_vec(),
            ..Default::default()
        };
        let int = int_attribute_proto;
        let chain = |perm: &[i64]| {
            let mut transpose = node("Transpose", &["r"], "rt");
            transpose.attribute = vec![ints("perm", perm)];
            let mut top_k = node("TopK", &["s", "k"], "v");
            top_k.output.push("i".into());
            top_k.attribute = vec![int("sorted", 0), int("axis", -1)];
            vec![transpose, node("MatMul", &["l", "rt"], "s"), top_k]
        };
        for perm in [&[0, 2, 1][..], &[1, 0], &[0, 1, 3, 2]] {
            let mut g = graph(chain(perm), &["i"]);
            assert!(fuse(&mut g, product_selections), "{perm:?}");
            assert_eq!(g.node.len(), 1);
            assert_eq!(g.node[0].op_type.as_deref(), Some("ProductTopK"));
            assert_eq!(g.node[0].input, vec!["l", "r", "k"]);
            assert_eq!(g.node[0].output, vec!["v", "i"]);
        }
        for perm in [&[1, 0, 2][..], &[0, 1, 2], &[2, 1, 0]] {
            assert!(
                !fuse(&mut graph(chain(perm), &["i"]), product_selections),
                "{perm:?} is not a swap of the last two axes"
            );
        }
        for read_elsewhere in ["s", "rt"] {
            assert!(
                !fuse(&mut graph(chain(&[0, 2, 1]), &["i", read_elsewhere]), product_selections),
                "{read_elsewhere}"
            );
        }
    }

    #[test]
    fn an_edge_layer_fuses_with_the_shape_nodes_that_size_it_and_nothing_else() {
        let ours = |op: &str, inputs: &[&str], output: &str| onnx::NodeProto {
            domain: Some(DOMAIN.into()),
            ..node(op, inputs, output)
        };
        let with = |mut n: onnx::NodeProto, attribute: Vec<onnx::AttributeProto>| {
            n.attribute = attribute;
            n
        };
        let int = int_attribute_proto;
        // GA's layer: the activated edges, flattened for a Gemm (sized by a Shape of the edges), activated, shaped
        // back (sized by a Shape of the edges too), weighted and reduced.
        let chain = |trans_b: i64| {
            vec![
                ours("GatherAddLeakyRelu", &["data", "idx", "gathered", "own"], "e"),
                node("Shape", &["e"], "e_shape"),
                node("Gather", &["e_shape", "last"], "c"),
                node("Concat", &["minus_one", "c"], "flat_shape"),
                node("Reshape", &["e", "flat_shape"], "flat"),
                with(node("Gemm", &["flat", "w", "b"], "p"), vec![int("transB", trans_b)]),
                node("LeakyRelu", &["p"], "pa"),
                node("Slice", &["e_shape", "start", "end"], "lead"),
                node("Concat", &["lead", "minus_one"], "unflat_shape"),
                node("Reshape", &["pa", "unflat_shape"], "edges"),
                with(ours("MulMax", &["edges", "weights"], "y"), vec![int("axis", 2)]),
            ]
        };
        let mut g = graph(chain(1), &["y"]);
        assert!(fuse(&mut g, edge_layers));
        assert_eq!(g.node.len(), 1, "the Shape, Gather, Slice and Concat nodes that sized the Reshapes go too");
        assert_eq!(g.node[0].op_type.as_deref(), Some("EdgeLayerWeightedMax"));
        assert_eq!(g.node[0].input, vec!["data", "idx", "gathered", "own", "w", "b", "weights"]);
        assert_eq!(g.node[0].output, vec!["y"]);
        assert!(!fuse(&mut graph(chain(0), &["y"]), edge_layers), "a Gemm that does not transpose W");
        for read_elsewhere in ["e", "flat", "p", "pa", "e_shape", "c", "unflat_shape"] {
            let mut nodes = chain(1);
            nodes.push(node("Neg", &[read_elsewhere], "other"));
            assert!(!fuse(&mut graph(nodes, &["y", "other"]), edge_layers), "{read_elsewhere} read by another node");
            assert!(!fuse(&mut graph(chain(1), &["y", read_elsewhere]), edge_layers), "{read_elsewhere} an output");
        }
        let mut nodes = chain(1);
        nodes.push(node("Reshape", &["weights", "flat_shape"], "other"));
        assert!(!fuse(&mut graph(nodes, &["y", "other"]), edge_layers), "a size another Reshape reads");
        // GA's layer 3: the weighted max of the activated edges themselves.
        let layer_3 = || {
            vec![
                ours("GatherAddLeakyRelu", &["data", "idx", "gathered", "own"], "e"),
                with(ours("MulMax", &["e", "weights"], "y"), vec![int("axis", 2)]),
            ]
        };
        let mut g = graph(layer_3(), &["y"]);
        assert!(fuse(&mut g, edge_layers));
        assert_eq!(g.node.len(), 1);
        assert_eq!(g.node[0].op_type.as_deref(), Some("EdgeWeightedMax"));
        assert_eq!(g.node[0].input, vec!["data", "idx", "gathered", "own", "weights"]);
        assert!(!fuse(&mut graph(layer_3(), &["y", "e"]), edge_layers), "the activated edges an output");
    }

    #[test]
    fn a_sorted_top_k_stays() {
        let mut node = onnx::NodeProto {
            op_type: Some("TopK".into()),
            input: vec!["x".into(), "k".into()],
            output: vec!["v".into(), "i".into()],
            ..Default::default()
        };
        let attribute =
            |name: &str, i: i64| onnx::AttributeProto { name: Some(name.into()), i: Some(i), ..Default::default() };
        node.attribute = vec![attribute("sorted", 0), attribute("axis", -1)];
        assert!(is_unsorted_last_axis_top_k(&node));
        node.attribute = vec![attribute("sorted", 1)];
        assert!(!is_unsorted_last_axis_top_k(&node), "sorted");
        node.attribute = vec![attribute("sorted", 0), attribute("largest", 0)];
        assert!(!is_unsorted_last_axis_top_k(&node), "smallest");
        node.attribute = vec![attribute("sorted", 0), attribute("axis", 1)];
        assert!(!is_unsorted_last_axis_top_k(&node), "another axis");
    }

    #[test]
    fn a_file_that_is_not_onnx_is_an_error() {
        assert!(for_cpu(b"\xff\xff\xff not protobuf").is_err());
    }
}
