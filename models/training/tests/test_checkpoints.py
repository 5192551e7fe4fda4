"""The weights committed under models/checkpoints/ are weights only: an optimizer's state (twice the weights again)
and a run's random states belong to a run's own checkpoint, which stays out of git."""

import glob
import os

import torch

CHECKPOINTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "checkpoints")


def test_committed_checkpoints_hold_weights_only():
    files = sorted(glob.glob(os.path.join(CHECKPOINTS, "*.pt")))
    assert files, f"no checkpoints in {CHECKPOINTS}"
    for f in files:
        st = torch.load(f, map_location="cpu", weights_only=False)
        assert "model" in st, f
        extra = {"opt", "np_rng", "torch_rng"} & set(st)
        assert not extra, f"{os.path.basename(f)} holds {sorted(extra)}"
