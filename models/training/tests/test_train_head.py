"""`train.py --train-only sharp-head | normals-head`: a step moves that head and nothing else, BatchNorm statistics
included, and leaves the other head's outputs bit-identical."""
import numpy as np
import pytest
import torch

from nets import GeoNet
from train import HEADS, losses, train_mode, trained_parameters


@pytest.mark.parametrize("head", sorted(HEADS))
def test_one_head_step_leaves_trunk_and_other_head_unchanged(head):
    torch.manual_seed(0)
    net = GeoNet("ga", multiscale=True)
    before = {k: v.clone() for k, v in net.state_dict().items()}
    x = torch.randn(2, 128, 3)
    net.eval()
    with torch.no_grad():
        n0, s0 = net(x)
    params = trained_parameters(net, head)
    opt = torch.optim.Adam(params, lr=1e-2)
    train_mode(net, head)
    n, s = net(x)
    normals_loss, bce, _ = losses(n, s, torch.nn.functional.normalize(torch.randn(2, 128, 3), dim=-1),
                                  (torch.rand(2, 128) < 0.1).float(), pos_weight=10.0)
    (bce if head == "sharp-head" else normals_loss).backward()
    opt.step()
    after = net.state_dict()
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    assert changed and all(k.startswith(HEADS[head] + ".") for k in changed), changed
    assert any(k.endswith("running_mean") for k in changed)  # the head's own BatchNorm does train
    net.eval()
    with torch.no_grad():
        n1, s1 = net(x)
    moved, kept = (s0, s1), (n0, n1)
    if head == "normals-head":
        moved, kept = kept, moved
    assert torch.equal(*kept)
    assert not torch.equal(*moved)


def test_distilled_targets_mix_the_labels_with_the_teachers_mean_probability(tmp_path):
    from train import distilled_targets, load_teachers
    torch.manual_seed(1)
    specs = []
    for arch in ("ga", "dgcnn"):
        path = tmp_path / f"{arch}.pt"
        torch.save({"model": GeoNet(arch, multiscale=True).state_dict(), "multiscale": True}, path)
        specs.append(f"{arch}={path}")
    teachers = load_teachers(specs, torch.device("cpu"))
    assert all(not t.training and not any(p.requires_grad for p in t.parameters()) for t in teachers)
    student = GeoNet("ga", multiscale=True)
    x = torch.randn(2, 128, 3)
    inputs = student.inputs(x)
    labels = (torch.rand(2, 128) < 0.1).float()
    args = (4.0, x, student, inputs, torch.device("cpu"), False)
    assert distilled_targets(labels, teachers, 0.0, *args) is labels
    with torch.no_grad():
        # a logit of z under pos_weight 4 is odds e^z / 4 of sharp
        mean = torch.stack([torch.sigmoid(t(x)[1] - np.log(4.0)) for t in teachers]).mean(0)
    assert torch.allclose(distilled_targets(labels, teachers, 1.0, *args), mean, atol=1e-6)
    assert torch.allclose(distilled_targets(labels, teachers, 0.25, *args), 0.75 * labels + 0.25 * mean, atol=1e-6)
