//! The rewrites the server makes to a model file before ONNX Runtime loads it on CPU, each the same function on
//! the server's own kernels (ONNX Runtime custom operators in the `geoattn` domain):
//!
//! - every ONNX `TopK` that selects the largest entries along the last axis without sorting them (the networks'
//!   feature-space neighbour selection) becomes `geoattn:RowTopK` ([`super::row_top_k`]), which answers the same
//!   indices;
//! - every `LeakyRelu(Add(Reshape(Gather(data, indices)), addend))` whose intermediate tensors nothing else reads
//!   (an EdgeConv's first activation over its edges) becomes one `geoattn:GatherAddLeakyRelu`
//!   ([`super::gather_add_leaky_relu`]).
//!
//! The file on disk stays standard ONNX, runnable anywhere; nothing else in the graph is touched.

use std::collections::HashMap;

use ort::operator::OperatorDomain;
use prost::Message;

use super::gather_add_leaky_relu::GatherAddLeakyRelu;
use super::row_top_k::RowTopK;

mod onnx {
    #![allow(clippy::all, missing_docs)]
    include!(concat!(env!("OUT_DIR"), "/onnx.rs"));
}

/// The custom operators' domain in the rewritten graphs.
pub const DOMAIN: &str = "geoattn";

/// The domain to register on every CPU session: graphs without its nodes are unaffected.
pub fn operators() -> ort::Result<OperatorDomain> {
    OperatorDomain::new(DOMAIN)?.add(RowTopK)?.add(GatherAddLeakyRelu)
}

/// The model with both rewrites made; `None` where there is nothing to rewrite, or the file keeps tensors outside
/// itself (which a model loaded from memory could not find).
pub fn for_cpu(model: &[u8]) -> Result<Option<Vec<u8>>, String> {
    let mut proto = onnx::ModelProto::decode(model).map_err(|e| format!("not an ONNX model: {e}"))?;
    let Some(graph) = proto.graph.as_mut() else { return Ok(None) };
    let external = onnx::tensor_proto::DataLocation::External as i32;
    if graph.initializer.iter().any(|t| t.data_location == Some(external)) {
        return Ok(None);
    }
    let mut rewritten = false;
    for node in graph.node.iter_mut().filter(|n| is_unsorted_last_axis_top_k(n)) {
        node.op_type = Some("RowTopK".into());
        node.domain = Some(DOMAIN.into());
        node.attribute.clear();
        rewritten = true;
    }
    rewritten |= fuse_gather_add_leaky_relu(graph);
    if !rewritten {
        return Ok(None);
    }
    if !proto.opset_import.iter().any(|o| o.domain.as_deref() == Some(DOMAIN)) {
        proto.opset_import.push(onnx::OperatorSetIdProto { domain: Some(DOMAIN.into()), version: Some(1) });
    }
    Ok(Some(proto.encode_to_vec()))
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

fn is_standard(node: &onnx::NodeProto, op: &str) -> bool {
    node.op_type.as_deref() == Some(op) && node.domain.as_deref().unwrap_or("").is_empty()
}

fn int_attribute(node: &onnx::NodeProto, name: &str) -> Option<i64> {
    node.attribute.iter().find(|a| a.name.as_deref() == Some(name)).map(|a| a.i.unwrap_or(0))
}

/// Replaces each `LeakyRelu(Add(Reshape(Gather(data, indices, axis 0), shape), addend))` chain (either Add
/// operand) whose Gather, Reshape and Add outputs have no other reader by one `GatherAddLeakyRelu(data, indices,
/// shape, addend)` in the LeakyRelu's place, which keeps the graph's order topological. Whether any was replaced.
fn fuse_gather_add_leaky_relu(graph: &mut onnx::GraphProto) -> bool {
    let producer: HashMap<&str, usize> =
        graph.node.iter().enumerate().flat_map(|(i, n)| n.output.iter().map(move |o| (o.as_str(), i))).collect();
    let mut readers: HashMap<&str, usize> = HashMap::new();
    for name in
        graph.node.iter().flat_map(|n| n.input.iter()).chain(graph.output.iter().filter_map(|o| o.name.as_ref()))
    {
        *readers.entry(name.as_str()).or_default() += 1;
    }
    let only_reader = |name: &str| readers.get(name) == Some(&1);
    let made_by = |name: &str, op: &str, inputs: usize| -> Option<usize> {
        let &i = producer.get(name)?;
        let n = &graph.node[i];
        (is_standard(n, op) && n.input.len() == inputs && n.output.len() == 1 && only_reader(name)).then_some(i)
    };
    let mut fused = Vec::new();
    for (l, leaky) in graph.node.iter().enumerate() {
        if !is_standard(leaky, "LeakyRelu") || leaky.input.len() != 1 || leaky.output.len() != 1 {
            continue;
        }
        let Some(add) = made_by(&leaky.input[0], "Add", 2) else { continue };
        let chain = (0..2).find_map(|side| {
            let reshape = made_by(&graph.node[add].input[side], "Reshape", 2)?;
            let gather = made_by(&graph.node[reshape].input[0], "Gather", 2)?;
            let plain_reshape = matches!(int_attribute(&graph.node[reshape], "allowzero"), None | Some(0));
            let axis_zero = matches!(int_attribute(&graph.node[gather], "axis"), None | Some(0));
            (plain_reshape && axis_zero).then_some((gather, reshape, 1 - side))
        });
        if let Some((gather, reshape, addend)) = chain {
            fused.push((l, add, reshape, gather, addend));
        }
    }
    if fused.is_empty() {
        return false;
    }
    let mut remove = vec![false; graph.node.len()];
    let mut replacement = HashMap::new();
    for &(l, add, reshape, gather, addend) in &fused {
        let (g, r, a, leaky) = (&graph.node[gather], &graph.node[reshape], &graph.node[add], &graph.node[l]);
        let node = onnx::NodeProto {
            name: leaky.name.as_ref().map(|n| format!("{n}/GatherAddLeakyRelu")),
            op_type: Some("GatherAddLeakyRelu".into()),
            domain: Some(DOMAIN.into()),
            input: vec![g.input[0].clone(), g.input[1].clone(), r.input[1].clone(), a.input[addend].clone()],
            output: leaky.output.clone(),
            attribute: leaky.attribute.iter().filter(|at| at.name.as_deref() == Some("alpha")).cloned().collect(),
            ..Default::default()
        };
        replacement.insert(l, node);
        for i in [add, reshape, gather] {
            remove[i] = true;
        }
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
    fn the_selections_and_edge_activations_are_rewritten_and_nothing_else() {
        // GA selects three times in feature space, DGCNN twice (its layer 1 takes the server's xyz kNN). Both
        // activate edge features after a gather in layers 1 and 2; GA in layer 3 too, where DGCNN takes the max
        // over neighbours first.
        for (file, selections, edges) in [("ga.onnx", 3, 3), ("dgcnn.onnx", 2, 2)] {
            let model = shipped(file);
            assert_eq!((count(&model, "TopK"), count(&model, "RowTopK")), (selections, 0), "{file}");
            let rewritten = for_cpu(&model).unwrap().expect("something to rewrite");
            assert_eq!((count(&rewritten, "TopK"), count(&rewritten, "RowTopK")), (0, selections), "{file}");
            assert_eq!(count(&rewritten, "GatherAddLeakyRelu"), edges, "{file}");
            assert_eq!(count(&model, "LeakyRelu") - count(&rewritten, "LeakyRelu"), edges, "{file}");
            assert_eq!(count(&model, "Gather") - count(&rewritten, "Gather"), edges, "{file}");
            let (before, after) =
                (onnx::ModelProto::decode(&*model).unwrap(), onnx::ModelProto::decode(&*rewritten).unwrap());
            let (g0, g1) = (before.graph.unwrap(), after.graph.unwrap());
            assert_eq!(g0.initializer, g1.initializer);
            assert_eq!(g0.node.len(), g1.node.len() + 3 * edges, "{file}");
            assert_eq!(before.metadata_props, after.metadata_props);
            assert!(after.opset_import.iter().any(|o| o.domain.as_deref() == Some(DOMAIN)));
            // Every tensor a node reads is still made before it (or is a graph input or weight).
            let mut known: std::collections::HashSet<String> = g1
                .input
                .iter()
                .filter_map(|i| i.name.clone())
                .chain(g1.initializer.iter().filter_map(|t| t.name.clone()))
                .collect();
            known.insert(String::new());
            for node in &g1.node {
                for input in &node.input {
                    assert!(known.contains(input), "{file}: {input} read before it is made");
                }
                known.extend(node.output.iter().cloned());
            }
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
        let graph = |nodes: Vec<onnx::NodeProto>, outputs: &[&str]| onnx::GraphProto {
            node: nodes,
            output: outputs
                .iter()
                .map(|o| onnx::ValueInfoProto { name: Some(o.to_string()), ..Default::default() })
                .collect(),
            ..Default::default()
        };
        let mut g = graph(chain(), &["y"]);
        assert!(fuse_gather_add_leaky_relu(&mut g), "the addend on either side");
        assert_eq!(g.node.len(), 1);
        assert_eq!(g.node[0].input, vec!["data", "idx", "shape", "own"]);
        assert_eq!(g.node[0].output, vec!["y"]);
        for read_elsewhere in ["g", "r", "a"] {
            let mut nodes = chain();
            nodes.push(node("Neg", &[read_elsewhere], "other"));
            let mut g = graph(nodes, &["y", "other"]);
            assert!(!fuse_gather_add_leaky_relu(&mut g), "{read_elsewhere} is read by another node");
            let mut g = graph(chain(), &["y", read_elsewhere]);
            assert!(!fuse_gather_add_leaky_relu(&mut g), "{read_elsewhere} is a graph output");
        }
        let mut nodes = chain();
        nodes[0].attribute = vec![onnx::AttributeProto { name: Some("axis".into()), i: Some(1), ..Default::default() }];
        assert!(!fuse_gather_add_leaky_relu(&mut graph(nodes, &["y"])), "a gather along another axis");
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
