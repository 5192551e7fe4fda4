"""`train.py --train-only sharp-head | normals-head`: a step moves that head and nothing else, BatchNorm statistics
included, and leaves the other head's outputs bit-identical."""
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
