"""`train.py --train-only sharp-head`: a step moves the sharp head and nothing else, BatchNorm statistics included."""
import torch

from nets import GeoNet
from train import losses, train_mode, trained_parameters


def test_sharp_head_step_leaves_trunk_and_normals_unchanged():
    torch.manual_seed(0)
    net = GeoNet("ga", multiscale=True)
    before = {k: v.clone() for k, v in net.state_dict().items()}
    x = torch.randn(2, 128, 3)
    net.eval()
    with torch.no_grad():
        n0, s0 = net(x)
    params = trained_parameters(net, head_only=True)
    opt = torch.optim.Adam(params, lr=1e-2)
    train_mode(net, head_only=True)
    n, s = net(x)
    _, bce, _ = losses(n, s, torch.nn.functional.normalize(torch.randn(2, 128, 3), dim=-1),
                       (torch.rand(2, 128) < 0.1).float(), pos_weight=10.0)
    bce.backward()
    opt.step()
    after = net.state_dict()
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    assert changed and all(k.startswith("head_sharp.") for k in changed), changed
    assert any(k.endswith("running_mean") for k in changed)  # the head's own BatchNorm does train
    net.eval()
    with torch.no_grad():
        n1, s1 = net(x)
    assert torch.equal(n0, n1)
    assert not torch.equal(s0, s1)
