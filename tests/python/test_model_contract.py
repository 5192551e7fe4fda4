"""The server's side of the ONNX contract (models/README.md, "Contract"): a graph with a `neighbours` input gets
each patch's xyz kNN from the server, nearest first and the point itself first; a graph whose `neighbours` input
is not int64 [B, N, geoattn.k] is refused at load with the reason in /v1/models.

The graphs here are tiny probes built with onnx.helper, not networks: `probe` answers, as each point's "normal",
the vector to the point in column 1 of its neighbours row (its nearest other point)."""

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


@pytest.fixture(scope="module")
def probe_server(tmp_path_factory):
    d = tmp_path_factory.mktemp("models")
    probe(d / "probe.onnx", "probe")
    probe(d / "int32.onnx", "int32", neighbours_type=TensorProto.INT32)
    probe(d / "wide.onnx", "wide", k=K + 1)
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
