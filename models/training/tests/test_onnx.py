"""The shipped models/*.onnx (one graph per architecture, both heads): metadata, and parity with the trained PyTorch
net on the exact exported weights: the export's rewrites (serving_net.py) change speed, not answers."""
import json
import os
import re

import numpy as np
import pytest
import torch

onnx = pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")

from export import feeds, neighbours_of  # noqa: E402
from nets import GeoNet, from_state  # noqa: E402
from serving_net import FeaturesInput, ServingNet, serving_inputs  # noqa: E402

MODELS = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
ARCHS = ["dgcnn", "ga"]
KEYS = ["geoattn.arch", "geoattn.tasks", "geoattn.patch_points", "geoattn.k", "geoattn.version", "geoattn.data",
        "geoattn.metrics"]


def meta(path):
    return {e.key: e.value for e in onnx.load(path, load_external_data=False).metadata_props}


@pytest.mark.parametrize("arch", ARCHS)
def test_metadata(arch):
    m = meta(os.path.join(MODELS, f"{arch}.onnx"))
    for k in KEYS:
        assert k in m and m[k], k
    assert m["geoattn.arch"] == arch and m["geoattn.tasks"] == "normals,sharp"
    # served patches of at least the training patches' 1024 points (export.SERVED_PATCH_POINTS)
    assert int(m["geoattn.patch_points"]) >= 1024 and int(m["geoattn.k"]) in (16, 64)
    json.loads(m["geoattn.metrics"])


def patches(with_normals=False):
    """Two patches of a synthetic part (a box with a hole: exact planes), raw un-normalised coordinates."""
    import data
    import synth
    m3 = pytest.importorskip("manifold3d")
    shape = m3.Manifold.cube([1.0, 0.6, 0.3], True) - m3.Manifold.cylinder(1.0, 0.15, 0.15, 64, True)
    c = data.make_cloud(synth.to_mesh_dict(shape), 4000, seed=3)
    X, N, _ = data.PatchSampler([c], P=1024, seed=0).sample(2)
    return (X * 7.0 + 3.0, N) if with_normals else X * 7.0 + 3.0


def real_patches():
    """Four patches of a real validation ABC part (no exact planes: few top-k ties)."""
    import data
    c = data.load_cloud(data.VAL_IDS[0])
    X, _, _ = data.PatchSampler([c], P=1024, seed=0).sample(4)
    return X


def trained(arch):
    st = torch.load(os.path.join(MODELS, "checkpoints", f"{arch}-export.pt"), map_location="cpu", weights_only=False)
    net = from_state(st, arch).eval()
    net.load_state_dict(st["model"])
    return net, st["step"]


def relative(got, ref):
    """|got - ref| relative to max(1, |ref|): logits near 0 compared absolutely."""
    return (got - ref).abs() / ref.abs().clamp_min(1)


def rounding_spread(net, X, n, s, draws=4):
    """The most the net's normals and logits move when its input is scaled by 1 + 1e-7·ε (a rounding error)."""
    g = torch.Generator().manual_seed(0)
    spread_n = spread_s = 0.0
    with torch.no_grad():
        for _ in range(draws):
            n_p, s_p = net(X * (1 + 1e-7 * torch.randn(X.shape, generator=g)))
            spread_n = max(spread_n, float((n_p - n).abs().max()))
            spread_s = max(spread_s, float(relative(s_p, s).max()))
    return spread_n, spread_s


def differing(ref, got, logits):
    """Fraction of points whose answer differs: 1e-5 on unit normals, 1e-5 relative to max(1, |logit|)."""
    d = np.abs(got - ref)
    tol = 1e-5 * np.maximum(1.0, np.abs(ref)) if logits else 1e-5
    bad = (d > tol) if logits else (d > tol).any(-1)
    return bad.mean()


@pytest.mark.parametrize("arch", ARCHS)
def test_rewrites_are_exact(arch):
    # Equal within float rounding, but for near-ties in a top-k (a neighbour picked by its last bit, which
    # depends on the CPU's kernels): the global max over the patch carries such a flip to every point of that
    # patch, a little, so the unit of comparison is the patch.
    net, _ = trained(arch)
    serving = ServingNet(net)
    X = torch.from_numpy(real_patches().astype(np.float32))
    with torch.no_grad():
        n, s = net(X)
        n2, s2 = serving(X)
    exact = [differing(n[b].numpy(), n2[b].numpy(), False) < 0.005 and differing(s[b].numpy(), s2[b].numpy(), True) < 0.03
             for b in range(len(X))]
    assert sum(exact) >= len(X) // 2, exact
    # Where a patch differs, by no more than the reference net differs from itself when its input moves by a
    # rounding error (the same near-tie flips then), and never in a sharp decision.
    spread_n, spread_s = rounding_spread(net, X, n, s)
    assert float((n - n2).abs().max()) < max(1e-2, 2 * spread_n)
    assert float(relative(s2, s).max()) < max(0.05, 2 * spread_s)
    assert float(((s > 0) != (s2 > 0)).float().mean()) < 1e-3
    # On exact planes the attention scores tie exactly, and the two forms break the ties differently; the
    # answers may differ point by point, but not in quality.
    X, N = patches(with_normals=True)
    with torch.no_grad():
        n, _ = net(torch.from_numpy(X.astype(np.float32)))
        n2, _ = serving(torch.from_numpy(X.astype(np.float32)))
    loss = [float((1 - (m.numpy() * N).sum(-1) ** 2).mean()) for m in (n, n2)]
    assert abs(loss[0] - loss[1]) < 0.02 * loss[0] + 1e-4, loss


@pytest.mark.parametrize("arch", ARCHS)
def test_shipped_graphs_take_their_input_features(arch):
    # The server computes each patch's xyz kNN and from it the local-PCA features (geoattn.features =
    # local-pca-v1), and hands in `features` [B, N, 37] (43 with the centroid offsets), `pca_normals` [B, N, 6]
    # and, for DGCNN's layer 1 and a sharp head with context, the kNN's first 16 columns.
    path = os.path.join(MODELS, f"{arch}.onnx")
    inputs = {i.name: i for i in ort.InferenceSession(path, providers=["CPUExecutionProvider"]).get_inputs()}
    net, _ = trained(arch)
    reads_neighbours = arch == "dgcnn" or net.sharp_context
    assert set(inputs) == ({"features", "pca_normals"} | ({"neighbours"} if reads_neighbours else set()))
    assert meta(path)["geoattn.features"] == "local-pca-v1" and int(meta(path)["geoattn.k"]) == 64
    assert inputs["features"].shape[2] == (43 if net.offsets else 37) and inputs["pca_normals"].shape[2] == 6
    if reads_neighbours:
        assert inputs["neighbours"].type == "tensor(int64)" and inputs["neighbours"].shape[2] == 16


@pytest.mark.parametrize("arch", ARCHS)
def test_features_from_outside_change_nothing(arch):
    # The graph past its input features computes what the whole graph does from the same neighbours.
    net, _ = trained(arch)
    serving = ServingNet(net)
    X = torch.from_numpy(real_patches().astype(np.float32))
    wide = torch.from_numpy(neighbours_of(X.numpy(), serving.neighbours_k))
    with torch.no_grad():
        n, s = serving(X, wide)
        feat, normals = serving_inputs(X, wide, net.multiscale, net.offsets)
        graph = FeaturesInput(serving)
        n2, s2 = graph(feat, normals, wide[..., :net.k] if graph.takes_neighbours else None)
    assert torch.equal(n, n2) and torch.equal(s, s2)


@pytest.mark.parametrize("arch", ARCHS)
def test_given_neighbours_change_nothing(arch):
    # Handing in the xyz kNN computed by a k-d tree gives the function the graph's own sorted TopK gives.
    net, _ = trained(arch)
    serving = ServingNet(net)
    X = real_patches().astype(np.float32)
    with torch.no_grad():
        n, s = serving(torch.from_numpy(X))
        n2, s2 = serving(torch.from_numpy(X), torch.from_numpy(neighbours_of(X, serving.neighbours_k)))
    assert differing(n.numpy(), n2.numpy(), False) < 0.001
    assert differing(s.numpy(), s2.numpy(), True) < 0.001


@pytest.mark.parametrize("arch", ARCHS)
def test_parity(arch):
    # The shipped file computes ServingNet(net) for the exported weights.
    path = os.path.join(MODELS, f"{arch}.onnx")
    net, step = trained(arch)
    assert re.search(rf"\+([\w.-]+-)?step{step}$", meta(path)["geoattn.version"]), meta(path)["geoattn.version"]
    session = ort.InferenceSession(path, providers=["CPUExecutionProvider"])
    # ONNX Runtime's kernels round differently from PyTorch's, and a near-tie in some point's feature-space kNN
    # may then pick the other neighbour. The global max over the patch carries such a flip to every point of
    # that patch, a little: the unit of comparison is the patch. Synthetic exact planes tie everywhere (every
    # point of a face has the same features), where a flipped tie moves a few points' answers by up to a few 1e-2.
    X = patches().astype(np.float32)
    with torch.no_grad():
        n, s = ServingNet(net)(torch.from_numpy(X))
    yn, ys = session.run(["normals", "sharp_logit"], feeds(session, X))
    rel = np.abs(ys - s.numpy()) / np.maximum(1, np.abs(ys))
    assert np.abs(yn - n.numpy()).max() < 1e-2 and (rel <= 1e-4).mean(1).min() >= 0.95 and rel.max() < 0.2, rel.max()
    import data
    c = data.load_cloud(data.VAL_IDS[0])
    X = data.PatchSampler([c], P=1024, seed=0).sample(16)[0].astype(np.float32)
    with torch.no_grad():
        n, s = ServingNet(net)(torch.from_numpy(X))
    yn, ys = session.run(["normals", "sharp_logit"], feeds(session, X))
    assert yn.shape == n.shape and ys.shape == s.shape
    dn = np.abs(yn - n.numpy()).max(-1)
    ds = np.abs(ys - s.numpy()) / np.maximum(1.0, np.abs(s.numpy()))
    exact = [(dn[b] <= 1e-4).mean() >= 0.99 and (ds[b] <= 1e-4).mean() >= 0.99 for b in range(len(X))]
    assert sum(exact) >= 12, f"only {sum(exact)} of 16 patches agree within 1e-4"
    assert dn.max() < 1e-2 and ds.max() < 0.2, (dn.max(), ds.max())
    # and a different N / B works
    yn2, ys2 = session.run(["normals", "sharp_logit"], feeds(session, X[:1, :300]))
    assert yn2.shape == (1, 300, 3) and ys2.shape == (1, 300)
