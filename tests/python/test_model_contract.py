"""The server's side of the ONNX contract (models/README.md, "Contract"): a graph with a `neighbours` input gets
each patch's xyz kNN from the server, nearest first and the point itself first; a graph with a `features` input
(geoattn.features = local-pca-v1) gets the local-PCA features and normals the server computes; a graph whose inputs
do not fit the contract is refused at load with the reason in /v1/models.

The graphs here are tiny probes built with onnx.helper, not networks: `probe` answers, as each point's "normal",
the vector to the point in column 1 of its neighbours row (its nearest other point); `pca_probe` answers the k = 64
PCA normal it is handed and, as the logit, the k = 16 surface variation."""

import json
import urllib.request

import numpy as np
import pytest

onnx = pytest.importorskip("onnx")
from onnx import TensorProto, helper  # noqa: E402

from conftest import _serve  # noqa: E402

K = 4
PATCH_POINTS = 256


def probe(path, arch, neighbours_type=TensorProto.INT64, k=K):
    points = helper.make_tensor_value_info("points", TensorProto.FLOAT, ["B", "N", 3])
    neighbours = helper.make_tensor_value_info("neighbours", neighbours_type, ["B", "N", k])
    normals = helper.make_tensor_value_info("normals", TensorProto.FLOAT, ["B", "N", 3])
    logits = helper.make_tensor_value_info("sharp_logit", TensorProto.FLOAT, ["B", "N"])
    const = lambda name, values: helper.make_tensor(name, TensorProto.INT64, [len(values)], values)  # noqa: E731
    nodes = [
        helper.make_node("Slice", ["neighbours", "one", "two", "axis2"], ["nearest"]),  # [B, N, 1]
        helper.make_node("GatherND", ["points", "nearest"], ["other"], batch_dims=1),  # [B, N, 3]
        helper.make_node("Sub", ["other", "points"], ["normals"]),
        helper.make_node("ReduceSum", ["points", "axis2"], ["sum"], keepdims=0),
        helper.make_node("Mul", ["sum", "zero"], ["sharp_logit"]),
    ]
    inits = [const("one", [1]), const("two", [2]), const("axis2", [2]),
             helper.make_tensor("zero", TensorProto.FLOAT, [], [0.0])]
    graph = helper.make_graph(nodes, arch, [points, neighbours], [normals, logits], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    for key, value in {"geoattn.arch": arch, "geoattn.tasks": "normals,sharp", "geoattn.patch_points": PATCH_POINTS,
                       "geoattn.k": K, "geoattn.version": "0", "geoattn.data": "probe", "geoattn.metrics": "{}"}.items():
        e = model.metadata_props.add()
        e.key, e.value = key, str(value)
    onnx.save(model, str(path))


def pca_probe(path, arch, width=37, features="local-pca-v1", integer_max=False):
    feats = helper.make_tensor_value_info("features", TensorProto.FLOAT, ["B", "N", width])
    pca = helper.make_tensor_value_info("pca_normals", TensorProto.FLOAT, ["B", "N", 6])
    normals = helper.make_tensor_value_info("normals", TensorProto.FLOAT, ["B", "N", 3])
    logits = helper.make_tensor_value_info("sharp_logit", TensorProto.FLOAT, ["B", "N"])
    const = lambda name, values: helper.make_tensor(name, TensorProto.INT64, [len(values)], values)  # noqa: E731
    nodes = [
        helper.make_node("Slice", ["pca_normals", "three", "six", "axis2"], ["normals"]),  # n64
        helper.make_node("Slice", ["features", "sv16", "sv16_end", "axis2"], ["sv"]),  # [B, N, 1]
        helper.make_node("Squeeze", ["sv", "axis2"], ["sv_flat" if integer_max else "sharp_logit"]),
    ]
    if integer_max:
        # + 0 x the largest dimension of the features: a one-axis ReduceMax over an int64 tensor, the pattern of
        # the server's float AxisMax kernel on a tensor it cannot take.
        nodes += [
            helper.make_node("Shape", ["features"], ["dims"]),
            helper.make_node("ReduceMax", ["dims"], ["largest"], axes=[0], keepdims=0),
            helper.make_node("Cast", ["largest"], ["largest_f"], to=TensorProto.FLOAT),
            helper.make_node("Mul", ["largest_f", "zero"], ["nothing"]),
            helper.make_node("Add", ["sv_flat", "nothing"], ["sharp_logit"]),
        ]
    inits = [const("three", [3]), const("six", [6]), const("axis2", [2]), const("sv16", [15]), const("sv16_end", [16]),
             helper.make_tensor("zero", TensorProto.FLOAT, [], [0.0])]
    graph = helper.make_graph(nodes, arch, [feats, pca], [normals, logits], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    meta = {"geoattn.arch": arch, "geoattn.tasks": "normals,sharp", "geoattn.patch_points": PATCH_POINTS,
            "geoattn.k": 64, "geoattn.version": "0", "geoattn.data": "probe", "geoattn.metrics": "{}"}
    if features:
        meta["geoattn.features"] = features
    for key, value in meta.items():
        e = model.metadata_props.add()
        e.key, e.value = key, str(value)
    onnx.save(model, str(path))


@pytest.fixture(scope="module")
def probe_server(tmp_path_factory):
    d = tmp_path_factory.mktemp("models")
    probe(d / "probe.onnx", "probe")
    probe(d / "int32.onnx", "int32", neighbours_type=TensorProto.INT32)
    probe(d / "wide.onnx", "wide", k=K + 1)
    pca_probe(d / "pca_probe.onnx", "pca_probe")
    pca_probe(d / "undeclared.onnx", "undeclared", features=None)
    pca_probe(d / "width30.onnx", "width30", width=30)
    pca_probe(d / "integer_max.onnx", "integer_max", integer_max=True)
    yield from _serve(models_dir=d)


def get_json(server, path, body=None):
    req = urllib.request.Request(f"http://{server.http}{path}", data=body,
                                 headers={"Content-Type": "application/json"} if body else {})
    with urllib.request.urlopen(req, timeout=60) as r:
        return json.load(r)


def twin_cloud():
    """Points in pairs: a 30 x 30 grid of spacing 1, each point with a twin 0.01 above it, so that every point's
    nearest other point is its twin, straight along z."""
    g = np.stack(np.meshgrid(np.arange(30.0), np.arange(30.0)), -1).reshape(-1, 2)
    rng = np.random.default_rng(0)
    g += rng.uniform(-0.2, 0.2, g.shape)  # no exact ties between grid neighbours
    low = np.c_[g, np.zeros(len(g))]
    return np.concatenate([low, low + [0, 0, 0.01]])


def test_the_server_hands_each_patch_its_nearest_neighbours(probe_server):
    pts = twin_cloud()
    body = json.dumps({"model": "probe", "points": pts.tolist(), "outputs": ["normals"]}).encode()
    out = get_json(probe_server, "/v1/predict", body)
    assert out["patches"] > 1  # tiled: the rows index into each patch, not the cloud
    n = np.asarray(out["normals"])
    assert n.shape == pts.shape
    assert np.all(np.abs(n[:, 2]) > 0.999), np.abs(n[:, 2]).min()


def test_a_neighbours_input_other_than_int64_k_columns_is_refused(probe_server):
    models = get_json(probe_server, "/v1/models")
    served = {m["name"] for m in models["models"]}
    assert "probe" in served and "int32" not in served and "wide" not in served
    skipped = " ".join(models["skipped"])
    assert "int32.onnx" in skipped and "wide.onnx" in skipped and "neighbours" in skipped, skipped


@pytest.mark.parametrize("model", ["pca_probe", "integer_max"])
def test_a_features_graph_gets_the_local_pca_of_each_point(probe_server, model):
    # A tilted plane, raw coordinates far from the origin: every point's k = 64 PCA normal is the plane's, and
    # its k = 16 surface variation zero. `integer_max` holds a node chain the server's load-time rewrite would
    # put on a float kernel although its tensor is int64: ONNX Runtime refuses the rewritten graph, and the file
    # is served as written.
    rng = np.random.default_rng(1)
    uv = rng.uniform(-5, 5, (3000, 2))
    pts = np.c_[uv[:, 0] + 100.0, uv[:, 1] - 40.0, 0.3 * uv[:, 0] - 0.2 * uv[:, 1]]
    body = json.dumps({"model": model, "points": pts.tolist(), "outputs": ["normals", "sharp"]}).encode()
    out = get_json(probe_server, "/v1/predict", body)
    assert out["patches"] > 1
    want = np.array([-0.3, 0.2, 1.0]) / np.linalg.norm([-0.3, 0.2, 1.0])
    cos = np.abs(np.asarray(out["normals"]) @ want)
    assert cos.min() > 1 - 1e-4, cos.min()
    # sharp probability = sigmoid(logit) = sigmoid(sv16) = 1/2 where sv16 = 0
    assert np.allclose(np.asarray(out["sharp_probability"]), 0.5, atol=1e-4)


def test_a_features_input_outside_the_contract_is_refused(probe_server):
    models = get_json(probe_server, "/v1/models")
    served = {m["name"] for m in models["models"]}
    assert "pca_probe" in served and "undeclared" not in served and "width30" not in served
    skipped = " ".join(models["skipped"])
    assert "undeclared.onnx" in skipped and "geoattn.features" in skipped, skipped
    assert "width30.onnx" in skipped and "20, 37 or 43" in skipped, skipped
