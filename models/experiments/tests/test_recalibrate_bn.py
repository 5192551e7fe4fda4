"""recalibrate_bn.py: only BatchNorm statistics change, and they become those of the batches shown."""
import torch

from nets import GeoNet
from recalibrate_bn import recalibrated


def test_recalibrated_statistics_are_the_batch_statistics():
    torch.manual_seed(0)
    net = GeoNet("ga", multiscale=True)
    state = {k: v.clone() for k, v in net.state_dict().items()}
    for k, v in state.items():  # statistics that belong to some other net
        if k.endswith("running_mean"):
            v.fill_(0.3)
        elif k.endswith("running_var"):
            v.fill_(4.0)
    x = torch.randn(2, 512, 3)
    new = recalibrated({"model": state, "multiscale": True}, "ga", [x])
    changed = {k for k in state if not torch.equal(state[k], new[k])}
    assert changed and all(k.rsplit(".", 1)[1] in ("running_mean", "running_var", "num_batches_tracked")
                           for k in changed), changed
    net.load_state_dict(new)
    with torch.no_grad():
        n_eval, s_eval = net.eval()(x)
        n_train, s_train = net.train()(x)  # normalised by this very batch's statistics
    # eval uses the unbiased variance of the batch, train the biased one: equal to ~1/(points per channel)
    assert (n_eval - n_train).abs().max() < 1e-2
    assert (s_eval - s_train).abs().max() < 1e-2 * s_train.abs().max()
    net.load_state_dict(state)
    with torch.no_grad():
        _, s_stale = net.eval()(x)
    assert (s_stale - s_train).abs().max() > 10 * (s_eval - s_train).abs().max()
