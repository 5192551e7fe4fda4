//! The one rewrite the server makes to a model file before ONNX Runtime loads it on CPU: every ONNX `TopK` that
//! selects the largest entries along the last axis without sorting them (the networks' feature-space neighbour
//! selection) becomes `geoattn:RowTopK` ([`super::row_top_k`]), which answers the same indices. The file on disk
//! stays standard ONNX, runnable anywhere; nothing else in the graph is touched.

use prost::Message;

use super::row_top_k::DOMAIN;

mod onnx {
    #![allow(clippy::all, missing_docs)]
    include!(concat!(env!("OUT_DIR"), "/onnx.rs"));
}

/// The model with its unsorted last-axis TopKs swapped for `geoattn:RowTopK`; `None` where there is nothing to
/// swap, or the file keeps tensors outside itself (which a model loaded from memory could not find).
pub fn with_row_top_k(model: &[u8]) -> Result<Option<Vec<u8>>, String> {
    let mut proto = onnx::ModelProto::decode(model).map_err(|e| format!("not an ONNX model: {e}"))?;
    let Some(graph) = proto.graph.as_mut() else { return Ok(None) };
    let external = onnx::tensor_proto::DataLocation::External as i32;
    if graph.initializer.iter().any(|t| t.data_location == Some(external)) {
        return Ok(None);
    }
    let mut swapped = false;
    for node in graph.node.iter_mut().filter(|n| is_unsorted_last_axis_top_k(n)) {
        node.op_type = Some("RowTopK".into());
        node.domain = Some(DOMAIN.into());
        node.attribute.clear();
        swapped = true;
    }
    if !swapped {
        return Ok(None);
    }
    if !proto.opset_import.iter().any(|o| o.domain.as_deref() == Some(DOMAIN)) {
        proto.opset_import.push(onnx::OperatorSetIdProto { domain: Some(DOMAIN.into()), version: Some(1) });
    }
    Ok(Some(proto.encode_to_vec()))
}

/// ONNX `TopK` (opset >= 11 form: K as an input) with largest = 1, sorted = 0, axis = -1, and nothing else.
fn is_unsorted_last_axis_top_k(node: &onnx::NodeProto) -> bool {
    if node.op_type.as_deref() != Some("TopK") || !node.domain.as_deref().unwrap_or("").is_empty() {
        return false;
    }
    if node.input.len() != 2 || node.output.len() != 2 {
        return false;
    }
    let int = |name: &str| node.attribute.iter().find(|a| a.name.as_deref() == Some(name)).map(|a| a.i);
    let known = node.attribute.iter().all(|a| matches!(a.name.as_deref(), Some("largest" | "sorted" | "axis")));
    known
        && matches!(int("largest"), None | Some(Some(1)))
        && int("sorted") == Some(Some(0))
        && matches!(int("axis"), None | Some(Some(-1)))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn shipped(name: &str) -> Vec<u8> {
        std::fs::read(concat!(env!("CARGO_MANIFEST_DIR"), "/models/").to_owned() + name).expect("the shipped model")
    }

    fn top_ks(model: &[u8]) -> (usize, usize) {
        let graph = onnx::ModelProto::decode(model).unwrap().graph.unwrap();
        let count = |op: &str| graph.node.iter().filter(|n| n.op_type.as_deref() == Some(op)).count();
        (count("TopK"), count("RowTopK"))
    }

    #[test]
    fn the_feature_space_selections_are_swapped_and_nothing_else() {
        // GA selects three times in feature space, DGCNN twice (its layer 1 takes the server's xyz kNN).
        for (file, selections) in [("ga.onnx", 3), ("dgcnn.onnx", 2)] {
            let model = shipped(file);
            assert_eq!(top_ks(&model), (selections, 0), "{file}");
            let rewritten = with_row_top_k(&model).unwrap().expect("something to swap");
            assert_eq!(top_ks(&rewritten), (0, selections), "{file}");
            let (before, after) =
                (onnx::ModelProto::decode(&*model).unwrap(), onnx::ModelProto::decode(&*rewritten).unwrap());
            let (g0, g1) = (before.graph.unwrap(), after.graph.unwrap());
            assert_eq!(g0.initializer, g1.initializer);
            assert_eq!(g0.node.len(), g1.node.len());
            assert_eq!(before.metadata_props, after.metadata_props);
            assert!(after.opset_import.iter().any(|o| o.domain.as_deref() == Some(DOMAIN)));
        }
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
        assert!(with_row_top_k(b"\xff\xff\xff not protobuf").is_err());
    }
}
