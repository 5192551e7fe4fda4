"""Weight averaging: the mean of the float tensors, integer buffers from the last file, one architecture only."""
import pytest
import torch

from average_weights import average
from nets import GeoNet


def snapshot(path, net, step, data=None):
    torch.save({"model": net.state_dict(), "step": step, "multiscale": net.multiscale, "data": data}, path)


def test_mean_of_two_nets_and_last_counters(tmp_path):
    torch.manual_seed(0)
    a, b = GeoNet("dgcnn", multiscale=True), GeoNet("dgcnn", multiscale=True)
    for m in b.modules():
        if isinstance(m, torch.nn.BatchNorm1d):
            m.running_mean.fill_(2.0); m.num_batches_tracked.fill_(7)
    snapshot(tmp_path / "a.pt", a, 100, "noise0.5"); snapshot(tmp_path / "b.pt", b, 200, "scan0.4")
    mean, step, flags, data = average([tmp_path / "a.pt", tmp_path / "b.pt"])
    assert step == 200 and flags == {"multiscale": True, "offsets": False, "sharp_context": False}
    assert data == "mean of a (noise0.5) and b (scan0.4)"
    sa, sb = a.state_dict(), b.state_dict()
    for k, v in mean.items():
        if v.is_floating_point():
            assert torch.allclose(v, (sa[k] + sb[k]) / 2, atol=1e-6), k
        else:
            assert torch.equal(v, sb[k]), k
    GeoNet("dgcnn", multiscale=True).load_state_dict(mean)  # loads as a net


def test_refuses_two_architectures(tmp_path):
    snapshot(tmp_path / "d.pt", GeoNet("dgcnn", multiscale=True), 1)
    snapshot(tmp_path / "g.pt", GeoNet("ga", multiscale=True), 1)
    with pytest.raises(ValueError, match="not the architecture"):
        average([tmp_path / "d.pt", tmp_path / "g.pt"])


def test_export_refuses_a_missing_checkpoint(tmp_path):
    from export import load_net
    with pytest.raises(FileNotFoundError):
        load_net("ga", str(tmp_path / "missing.pt"))


def test_a_net_with_more_inputs_averages_with_the_weights_it_started_from(tmp_path):
    from nets import widen
    torch.manual_seed(4)
    base = GeoNet("ga", multiscale=True)
    torch.save({"model": base.state_dict(), "step": 10, "multiscale": True}, tmp_path / "base.pt")
    wide = widen(base.state_dict(), GeoNet("ga", multiscale=True, offsets=True))
    with torch.no_grad():
        for p in wide.parameters():
            p.add_(0.1)
    torch.save({"model": wide.state_dict(), "step": 20, "multiscale": True, "offsets": True}, tmp_path / "wide.pt")
    with pytest.raises(ValueError):
        average([tmp_path / "base.pt", tmp_path / "wide.pt"])
    mean, step, flags, _ = average([tmp_path / "base.pt", tmp_path / "wide.pt"], widen=True)
    assert step == 20 and flags == {"multiscale": True, "offsets": True, "sharp_context": False}
    w = mean["ec1.lin_j.weight"]
    assert w.shape[1] == 43 and torch.allclose(w[:, 37:], wide.state_dict()["ec1.lin_j.weight"][:, 37:] / 2)
    assert torch.allclose(w[:, :37], base.state_dict()["ec1.lin_j.weight"] + 0.05)
