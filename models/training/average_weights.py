#!/usr/bin/env python3
"""The mean of several weight files of one run or one lineage of fine-tunes, as one weights-only file.

    python3 models/training/average_weights.py --out ga-avg.pt cache/snapshots/ga-ms7_2000.pt ... checkpoints/ga-ms7.pt

Averaging the last snapshots of a run (stochastic weight averaging) lands nearer the centre of the basin the run
wanders in than any one snapshot; the mean is over floating-point tensors, BatchNorm's running statistics included
(they are means and variances over the same data, so their mean is that of the pooled batches up to the spread of
the means); integer buffers (batch counters) come from the last file. The step recorded is the last file's; export.py
and served_curve.py read the output like any snapshot. The data tags of the files (train.py's `data`) are kept as
one tag naming each file's, so geoattn.data says what the mean was trained on. `--widen` first gives a file with fewer
inputs than the last one the last one's shapes, new weights zero (nets.widen: the same function), so that a net
fine-tuned with more inputs can be averaged with the weights it started from.
"""
from __future__ import annotations

import argparse
import os

import torch

from nets import saved_flags, widened


def average(paths, widen=False):
    """(state_dict mean, last step, the net's shape flags (nets.SHAPE_FLAGS), data) over the weight files, which
    must share one architecture (with `widen`: up to the inputs the last file has more of)."""
    states = [torch.load(p, map_location="cpu", weights_only=False) for p in paths]
    models = [s["model"] for s in states]
    if widen:
        models = [widened(m, models[-1]) if m.keys() == models[-1].keys() else m for m in models]
    keys = models[0].keys()
    for p, m in zip(paths, models):
        if m.keys() != keys or any(m[k].shape != models[0][k].shape for k in keys):
            raise ValueError(f"{p}: not the architecture of {paths[0]}")
    mean = {}
    for k in keys:
        if models[0][k].is_floating_point():
            mean[k] = torch.stack([m[k].double() for m in models]).mean(0).to(models[0][k].dtype)
        else:
            mean[k] = models[-1][k].clone()
    tags = [f"{os.path.splitext(os.path.basename(p))[0]} ({s['data']})" for p, s in zip(paths, states) if s.get("data")]
    data = "mean of " + " and ".join(tags) if tags else None
    return mean, int(states[-1]["step"]), saved_flags(states[-1]), data


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("weights", nargs="+", help="weight files (train.py snapshots or checkpoints) of one run")
    ap.add_argument("--out", required=True)
    ap.add_argument("--widen", action="store_true",
                    help="zero-pad files with fewer inputs to the last file's shapes first (nets.widen)")
    a = ap.parse_args(argv)
    if len(a.weights) < 2:
        ap.error("averaging needs at least two weight files")
    mean, step, flags, data = average(a.weights, a.widen)
    torch.save({"model": mean, "step": step, **flags, "data": data, "averaged": list(a.weights)}, a.out)
    print(f"{a.out}: mean of {len(a.weights)} files, step {step}")


if __name__ == "__main__":
    main()
