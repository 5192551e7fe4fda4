"""Network shapes, in-graph PCA and attention gradients (tiny inputs, no training)."""
import numpy as np
import pytest
import torch

from nets import GeoNet
from serving_net import ServingNet
from pca_features import knn, local_pca


@pytest.mark.parametrize("arch", ["dgcnn", "ga"])
def test_output_shapes(arch):
    net = GeoNet(arch).eval()
    x = torch.randn(2, 100, 3)
    with torch.no_grad():
        n, s = net(x)
        assert n.shape == (2, 100, 3) and s.shape == (2, 100)
        assert torch.allclose(n.norm(dim=-1), torch.ones(2, 100), atol=1e-5)
        n, s = ServingNet(net)(x)
        assert n.shape == (2, 100, 3) and s.shape == (2, 100)


def test_pca_normal_of_plane():
    g = torch.Generator().manual_seed(0)
    uv = torch.rand(1, 400, 2, generator=g) * 2 - 1
    normal = torch.tensor([0.3, -0.5, 0.81])
    normal = normal / normal.norm()
    a = torch.linalg.cross(normal, torch.tensor([1.0, 0, 0])); a = a / a.norm()
    b = torch.linalg.cross(normal, a)
    x = uv[..., :1] * a + uv[..., 1:] * b + 0.2
    n, sv, eig = local_pca(x, knn(x, 16))
    assert (n @ normal).abs().min() > 0.9999
    assert sv.max() < 1e-5
    assert torch.all(eig[..., 0] <= eig[..., 1] + 1e-6) and torch.all(eig[..., 1] <= eig[..., 2] + 1e-6)


def test_untrained_normals_equal_pca():
    net = GeoNet("dgcnn").eval()
    x = torch.randn(1, 200, 3)
    from nets import input_features, normalize_patch
    xyz = normalize_patch(x)
    _, n16 = input_features(xyz, knn(xyz, 16))
    with torch.no_grad():
        n, _ = net(x)
    assert torch.allclose(n, n16, atol=1e-5)


def test_ga_attention_gets_gradients():
    torch.manual_seed(0)
    net = GeoNet("ga").train()
    x = torch.randn(2, 256, 3)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        n, s = net(x)
    target = torch.nn.functional.normalize(torch.randn(2, 256, 3), dim=-1)
    loss = (1 - (n.float() * target).sum(-1) ** 2).mean() + torch.nn.functional.binary_cross_entropy_with_logits(
        s.float(), (torch.rand(2, 256) > 0.9).float())
    loss.backward()
    for name in ("ec1", "ec2", "ec3"):
        ga = getattr(net, name).ga
        for p in (ga.q.weight, ga.k.weight, ga.sem[0].weight, ga.sem[2].weight):
            assert p.grad is not None and torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0, name
