"""The served networks against their reference, end to end: one patch through `POST /v1/predict` (the server's
kNN, its local-PCA features, its own TopK kernel in the graph, the merge; `refine: 0`) answers what ONNX Runtime's
Python API answers for the shipped graph unchanged, fed the features PyTorch computes (models/training/serving_net.py)."""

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


@pytest.mark.parametrize("model", ["ga", "dgcnn"])
def test_one_patch_through_the_server_is_the_graph_on_the_reference_features(server, model):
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
    same_normal = np.abs((got_n * normals[0]).sum(-1)) > 1 - 1e-5
    same_probability = np.abs(got_p - 1 / (1 + np.exp(-logits[0]))) < 1e-4
    assert same_normal.mean() >= 0.99, same_normal.mean()
    assert same_probability.mean() >= 0.99, same_probability.mean()
