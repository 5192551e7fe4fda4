"""The shipped models/*.onnx: metadata and parity with PyTorch on the exact exported weights."""
import json
import os

import numpy as np
import pytest
import torch

onnx = pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")

from nets import GeoNet  # noqa: E402

MODELS = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
FILES = [(a, t) for a in ("dgcnn", "ga") for t in ("normals", "sharp")]
KEYS = ["geoattn.arch", "geoattn.task", "geoattn.patch_points", "geoattn.k", "geoattn.version", "geoattn.data",
        "geoattn.metrics"]


def meta(path):
    return {e.key: e.value for e in onnx.load(path, load_external_data=False).metadata_props}


@pytest.mark.parametrize("arch,task", FILES)
def test_metadata(arch, task):
    m = meta(os.path.join(MODELS, f"{arch}-{task}.onnx"))
    for k in KEYS:
        assert k in m and m[k], k
    assert m["geoattn.arch"] == arch and m["geoattn.task"] == task
    assert int(m["geoattn.patch_points"]) == 1024 and int(m["geoattn.k"]) == 16
    json.loads(m["geoattn.metrics"])


def patches():
    import data
    import synth
    m3 = pytest.importorskip("manifold3d")
    shape = m3.Manifold.cube([1.0, 0.6, 0.3], True) - m3.Manifold.cylinder(1.0, 0.15, 0.15, 64, True)
    c = data.make_cloud(synth.to_mesh_dict(shape), 4000, seed=3)
    X, _, _ = data.PatchSampler([c], P=1024, seed=0).sample(2)
    return X * 7.0 + 3.0  # raw, un-normalised coordinates


@pytest.mark.parametrize("arch,task", FILES)
def test_parity(arch, task):
    path = os.path.join(MODELS, f"{arch}-{task}.onnx")
    st = torch.load(os.path.join(MODELS, "checkpoints", f"{arch}-export.pt"), map_location="cpu", weights_only=False)
    assert meta(path)["geoattn.version"].endswith(f"+step{st['step']}")
    net = GeoNet(arch).eval()
    net.load_state_dict(st["model"])
    X = patches().astype(np.float32)
    with torch.no_grad():
        n, s = net(torch.from_numpy(X))
    ref = (n if task == "normals" else s).numpy()
    y = ort.InferenceSession(path, providers=["CPUExecutionProvider"]).run(None, {"points": X})[0]
    assert y.shape == ref.shape
    d = np.abs(y - ref)
    # tolerance 1e-4 on unit normals; on logits (unbounded, |logit| up to ~10) 1e-4 relative to max(1, |logit|)
    tol = 1e-4 if task == "normals" else 1e-4 * np.maximum(1.0, np.abs(ref))
    bad = (d > tol).any(-1) if d.ndim == 3 else (d > tol)
    # only kNN near-ties may differ: a small fraction of points, no more
    assert bad.mean() < 0.02, f"{bad.mean():.4f} of points differ"
    # and a different N / B works
    y2 = ort.InferenceSession(path, providers=["CPUExecutionProvider"]).run(None, {"points": X[:1, :300]})[0]
    assert y2.shape[:2] == (1, 300)
