"""The served networks against their reference, end to end: one patch through `POST /v1/predict` (the server's
kNN, its local-PCA features, its own kernels in the graph, the merge; `refine: 0`) answers what ONNX Runtime's
Python API answers for the shipped graph unchanged, fed the features PyTorch computes (models/training/serving_net.py):
in float32 (`--dense-precision float32`) to rounding, and with the layers past the selections in bfloat16 (the default
on a CPU with AVX-512 BF16) within what bfloat16's 8 significant bits move."""

import json
import sys
import urllib.request

import numpy as np
import pytest

torch = pytest.importorskip("torch")
ort = pytest.importorskip("onnxruntime")

from conftest import REPO  # noqa: E402

sys.path.insert(0, str(REPO / "models" / "training"))
import data  # noqa: E402
from export import feeds  # noqa: E402

PATCH = 1024


def one_patch():
    """1024 points of a real validation part (the server's one patch for a cloud of that size), millimetres."""
    c = data.load_cloud(data.VAL_IDS[2])
    x = data.PatchSampler([c], P=PATCH, seed=5, rotate=False).sample(1)[0][0]
    return (x * 40.0 + [10.0, -20.0, 5.0]).astype(np.float32)


@pytest.fixture(scope="module")
def float32_server():
    from conftest import _serve

    yield from _serve("--dense-precision", "float32")


def served_and_reference(server, model):
    pts = one_patch()
    # refine 0: the networks' own normals, which the graph answers (the server's normal filter comes after it)
    body = json.dumps({"model": model, "points": pts.tolist(), "outputs": ["normals", "sharp"], "refine": 0}).encode()
    req = urllib.request.Request(f"http://{server.http}/v1/predict", data=body, headers={"Content-Type": "application/json"})
    with urllib.request.urlopen(req, timeout=120) as r:
        out = json.load(r)
    assert out["patches"] == 1
    session = ort.InferenceSession(str(REPO / "models" / f"{model}.onnx"), providers=["CPUExecutionProvider"])
    normals, logits = session.run(["normals", "sharp_logit"], feeds(session, pts[None]))
    got_n, got_p = np.asarray(out["normals"]), np.asarray(out["sharp_probability"])
    return np.abs((got_n * normals[0]).sum(-1)), np.abs(got_p - 1 / (1 + np.exp(-logits[0])))


@pytest.mark.parametrize("model", ["ga", "dgcnn"])
def test_one_patch_through_the_server_in_float32_is_the_graph_on_the_reference_features(float32_server, model):
    cosine, probability_error = served_and_reference(float32_server, model)
    assert (cosine > 1 - 1e-5).mean() >= 0.99, (cosine > 1 - 1e-5).mean()
    assert (probability_error < 1e-4).mean() >= 0.99, (probability_error < 1e-4).mean()


@pytest.mark.parametrize("model", ["ga", "dgcnn"])
def test_one_patch_through_the_server_at_its_default_precision_is_the_graph_within_bfloat16(server, model):
    cosine, probability_error = served_and_reference(server, model)
    assert (cosine > 1 - 1e-4).mean() >= 0.99, (cosine > 1 - 1e-4).mean()
    assert (probability_error < 1e-2).mean() >= 0.99, (probability_error < 1e-2).mean()
