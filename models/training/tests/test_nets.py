"""Network shapes, in-graph PCA and attention gradients (tiny inputs, no training)."""
import numpy as np
import pytest
import torch

from nets import GeoNet, predicted_normal, widen
from serving_net import ServingNet
from pca_features import knn, local_pca


@pytest.mark.parametrize("multiscale", [False, True])
@pytest.mark.parametrize("arch", ["dgcnn", "ga"])
def test_output_shapes(arch, multiscale):
    net = GeoNet(arch, multiscale=multiscale).eval()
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
    _, n16, _ = input_features(xyz, knn(xyz, 16))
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


@pytest.mark.parametrize("arch", ["dgcnn", "ga"])
def test_widened_net_answers_as_the_single_scale_one(arch):
    # Fine-tuning starts from exactly the shipped function: the new inputs and the wide-normal term are zero.
    torch.manual_seed(1)
    small = GeoNet(arch)
    for p in small.parameters():  # a non-trivial head (the fresh one is zero-initialised)
        p.data.add_(0.05 * torch.randn_like(p))
    small.eval()
    wide = widen(small.state_dict(), GeoNet(arch, multiscale=True)).eval()
    x = torch.randn(2, 300, 3)
    with torch.no_grad():
        n0, s0 = small(x)
        n1, s1 = wide(x)
    assert torch.allclose(n0, n1, atol=1e-5) and torch.allclose(s0, s1, atol=1e-4)


def test_multiscale_normal_is_sign_equivariant_and_uses_the_wide_normal():
    a = torch.zeros(1, 2, 18)
    a[..., 9:18] = torch.eye(3).reshape(9)  # B = I: n = n16 + m
    n16 = torch.tensor([[[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]]])
    n64 = torch.tensor([[[0.6, 0.0, -0.8], [0.6, 0.0, -0.8]]])
    n = predicted_normal(a, n16, n64)
    # n64 is turned to n16's side before it is added; flipping n16 flips the answer
    assert torch.allclose(n[0, 0], -n[0, 1], atol=1e-6)
    assert n[0, 0, 2] > 0.9 and n[0, 0, 0] < -0.3


def perturbed(arch, seed, **shape):
    """A multi-scale GeoNet of `shape` in inference mode, its weights moved off their initial values (the zero
    last layer of the normals head among them), as a trained net's are."""
    torch.manual_seed(seed)
    net = GeoNet(arch, multiscale=True, **shape)
    for p in net.parameters():
        p.data.add_(0.05 * torch.randn_like(p))
    return net.eval()


@pytest.mark.parametrize("arch", ["dgcnn", "ga"])
def test_the_offset_inputs_start_from_the_multiscale_function(arch):
    base = perturbed(arch, 3)
    wide = widen(base.state_dict(), GeoNet(arch, multiscale=True, offsets=True)).eval()
    x = torch.randn(2, 300, 3)
    with torch.no_grad():
        n0, s0 = base(x)
        n1, s1 = wide(x)
    assert torch.equal(n0, n1) and torch.equal(s0, s1)


def test_centroid_offsets_point_out_of_a_thin_plate():
    # Two parallel grids half a step apart: the PCA inputs of the two sides are the same, their offsets opposite.
    from nets import centroid_offset
    g = torch.stack(torch.meshgrid(torch.arange(16.0), torch.arange(16.0), indexing="ij"), -1).reshape(-1, 2)
    side = lambda z: torch.cat([g, torch.full((256, 1), z)], -1)
    x = torch.cat([side(0.0), side(0.5)]).unsqueeze(0)
    off = centroid_offset(x, knn(x, 16))[0]
    assert (off[:256, 2] < -0.05).all() and (off[256:, 2] > 0.05).all()
    flat = side(0.0).unsqueeze(0)
    assert centroid_offset(flat, knn(flat, 16))[0, :, 2].abs().max() < 1e-6


@pytest.mark.parametrize("arch", ["dgcnn", "ga"])
def test_the_sharp_context_starts_from_the_plain_head_and_reads_the_neighbours(arch):
    base = perturbed(arch, 4)
    ctx = widen(base.state_dict(), GeoNet(arch, multiscale=True, sharp_context=True)).eval()
    x = torch.randn(2, 300, 3)
    with torch.no_grad():
        n0, s0 = base(x)
        n1, s1 = ctx(x)
        assert torch.equal(n0, n1) and torch.allclose(s0, s1, atol=1e-5)
        # Its pooled columns read the neighbours' features: a point's logit moves with theirs.
        ctx.head_sharp[0].weight[:, 256:].normal_(0, 0.05)
        inputs = ctx.inputs(x)
        h = ctx.trunk(x, inputs)[0]
        moved = ctx.sharp_inputs(h, inputs[1])
        idx = inputs[1][..., :16]
        pooled_max = torch.stack([h[b][idx[b]].max(dim=1)[0] for b in range(2)])
        pooled_mean = torch.stack([h[b][idx[b]].mean(dim=1) for b in range(2)])
        assert torch.equal(moved[..., :256], h) and torch.equal(moved[..., 256:512], pooled_max)
        assert torch.allclose(moved[..., 512:], pooled_mean, atol=1e-6)
        assert not torch.allclose(ctx(x)[1], s1)


@pytest.mark.parametrize("arch", ["dgcnn", "ga"])
@pytest.mark.parametrize("offsets,sharp_context", [(False, False), (True, False), (False, True)])
def test_multiscale_serving_net_is_the_trained_function(arch, offsets, sharp_context):
    net = perturbed(arch, 2, offsets=offsets, sharp_context=sharp_context)
    x = torch.rand(2, 400, 3) * torch.tensor([1.0, 0.7, 0.3])
    with torch.no_grad():
        n0, s0 = net(x)
        n1, s1 = ServingNet(net)(x)
    same = ((n0 - n1).abs().max(-1)[0] < 1e-4).float().mean()
    assert same > 0.99 and ((s0 - s1).abs() < 1e-3).float().mean() > 0.97


def test_losses_ignore_points_of_weight_zero():
    import train
    g = torch.Generator().manual_seed(0)
    n = torch.nn.functional.normalize(torch.randn(2, 64, 3, generator=g), dim=-1)
    n_gt = torch.nn.functional.normalize(torch.randn(2, 64, 3, generator=g), dim=-1)
    s, s_gt = torch.randn(2, 64, generator=g), (torch.rand(2, 64, generator=g) > 0.8).float()
    w = torch.ones(2, 64)
    w[:, 32:] = 0
    garbage = n.clone(); garbage[:, 32:] = -n[:, 32:].roll(1, -1)
    s2 = s.clone(); s2[:, 32:] = 50.0
    weighted = train.losses(garbage, s2, n_gt, s_gt, 3.0, w)
    first_half = train.losses(n[:, :32], s[:, :32], n_gt[:, :32], s_gt[:, :32], 3.0)
    unweighted = train.losses(n, s, n_gt, s_gt, 3.0, torch.ones(2, 64))
    for a, b in zip(weighted, first_half):
        assert torch.allclose(a, b, atol=1e-6)
    for a, b in zip(unweighted, train.losses(n, s, n_gt, s_gt, 3.0)):
        assert torch.allclose(a, b)
    bce = torch.nn.functional.binary_cross_entropy_with_logits(s, s_gt, pos_weight=torch.tensor(3.0))
    assert torch.allclose(unweighted[1], bce, atol=1e-6)
