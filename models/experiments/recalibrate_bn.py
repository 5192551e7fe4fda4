#!/usr/bin/env python3
"""BatchNorm running statistics recomputed for a weight file, over batches of its training mix.

    OMP_NUM_THREADS=1 python3 models/experiments/recalibrate_bn.py --checkpoint models/checkpoints/ga-ms9avg.pt \
        --out ga-bn.pt --batches 200 --brep-weight 0.4 --sheets-weight 0.1 --dense 0.1 --noise 0.5 ... [train.py's
        data arguments]

The running statistics a training run leaves are those of its own last weights. A mean of weights
(average_weights.py) computes other activations than either file it averages, so the mean of the files' statistics
is not what its BatchNorms meet when served; stochastic weight averaging recomputes them with the weights fixed
(`torch.optim.swa_utils.update_bn`: every BatchNorm reset, then the equal-weight average of the batch statistics of
`--batches` training batches, no gradient). Only the running means and variances change; the output is a
weights-only file that export.py and candidate.py read like any checkpoint.
"""
from __future__ import annotations

import argparse
import os
import sys

import torch
from torch.optim.swa_utils import update_bn

HERE = os.path.dirname(os.path.abspath(__file__))
TRAINING = os.path.join(os.path.dirname(HERE), "training")
sys.path.insert(0, TRAINING)
from nets import from_state, saved_flags  # noqa: E402
from train import add_data_arguments, served_count, server_sampler, training_batch, training_data  # noqa: E402


def batches(sampler, server, n, batch, served):
    """`n` input batches of the training mix, `served` patches of each from the server's cover."""
    for _ in range(n):
        yield torch.from_numpy(training_batch(sampler, server, batch, served)[0])


def recalibrated(st, arch, inputs):
    """The weights of checkpoint `st` with every BatchNorm's running statistics recomputed over `inputs` (the other
    tensors unchanged)."""
    net = from_state(st, arch)
    net.load_state_dict(st["model"])
    with torch.no_grad():
        update_bn(inputs, net)
    return net.eval().state_dict()


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint", required=True, help="a train.py checkpoint or weights-only file")
    ap.add_argument("--out", required=True)
    ap.add_argument("--batches", type=int, default=200)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--arch", choices=["ga", "dgcnn"], help="for a weights-only file that does not name its arch")
    add_data_arguments(ap)
    a = ap.parse_args(argv)
    if a.batches < 1:
        ap.error("--batches must be at least 1")
    torch.set_num_threads(a.threads)
    st = torch.load(a.checkpoint, map_location="cpu", weights_only=False)
    arch = st.get("arch") or a.arch
    if arch is None:
        ap.error(f"{a.checkpoint} does not name its arch: pass --arch")
    if a.arch and arch != a.arch:
        ap.error(f"{a.checkpoint} holds {arch} weights, not {a.arch}")
    a.multiscale = bool(st.get("multiscale", False))
    torch.manual_seed(a.seed)
    _, _, clouds, w, data_tag, corruption, sampler, _ = training_data(a)
    served = served_count(a)
    server = server_sampler(a, clouds, w, corruption, 3000 + a.seed) if served else None
    state = recalibrated(st, arch, batches(sampler, server, a.batches, a.batch, served))
    data = st.get("data")
    torch.save({"model": state, "step": int(st["step"]), **saved_flags(st), "arch": arch,
                "data": (f"{data}; " if data else "") + f"BatchNorm statistics of {a.batches} batches of {data_tag}",
                "recalibrated_from": a.checkpoint}, a.out)
    print(f"{a.out}: {arch}, BatchNorm statistics over {a.batches} batches of {a.batch} ({data_tag})")


if __name__ == "__main__":
    main()
