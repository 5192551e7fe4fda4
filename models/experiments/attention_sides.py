#!/usr/bin/env python3
"""Which side of a thin wall GA's chosen neighbours lie on: per layer, the share of the neighbours each point of a
thin wall picks whose normal faces the other way (n_i . n_j < -0.5), beside the plain xyz 16-NN (DGCNN's layer 1).

    python3 models/experiments/attention_sides.py models/checkpoints/ga-export.pt [more GA weight files]

Patches: 12 of 1024 points from the first 12 cached validation parts of the thin-walled B-rep family (brep_sheets.py),
randomly turned; thin-wall points: evaluate.thin_wall_mask (a point facing the other way within 3 h), not sharp.
"""
from __future__ import annotations

import argparse
import os
import sys

import numpy as np
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
TRAINING = os.path.join(os.path.dirname(HERE), "training")
sys.path.insert(0, TRAINING)
import brep_parts  # noqa: E402
import data  # noqa: E402
import evaluate  # noqa: E402
import nets  # noqa: E402
from pca_features import knn  # noqa: E402
from train import opposite_share  # noqa: E402


def thin_wall_patches(n_parts=12, seed=7):
    seeds = brep_parts.cached_seeds("val", 32768, family="sheets")[:n_parts]
    if not seeds:
        sys.exit("no thin-walled validation parts cached: brep_parts.py --family sheets --seeds 0:300")
    clouds = [brep_parts.load_cloud(s, 32768, family="sheets") for s in seeds]
    X, N, S = data.PatchSampler(clouds, P=1024, seed=seed, rotate=True).sample(n_parts)
    thin = np.stack([evaluate.thin_wall_mask(x.astype(np.float64), n, data.spacing(x)) for x, n in zip(X, N)])
    return torch.from_numpy(X), torch.from_numpy(N), torch.from_numpy(thin & (S < 0.5))


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("weights", nargs="+", help="GA weight files")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    X, N, thin = thin_wall_patches()
    plain = opposite_share(knn(nets.normalize_patch(X), 16), N, thin)
    print(f"{int(thin.sum())} thin-wall points; xyz 16-NN: {plain:.3f} of the neighbours on the other side")
    for path in a.weights:
        st = torch.load(path, map_location="cpu", weights_only=False)
        net = nets.from_state(st, "ga")
        net.load_state_dict(st["model"])
        chosen = []
        hooks = [m.ga.register_forward_hook(lambda mod, i, o: chosen.append(o[0])) for m in (net.ec1, net.ec2, net.ec3)]
        with torch.no_grad():
            net.eval()(X)
        for h in hooks:
            h.remove()
        shares = ", ".join(f"layer {i + 1} {opposite_share(idx, N, thin):.3f}" for i, idx in enumerate(chosen))
        print(f"{os.path.basename(path)} (step {st.get('step')}): {shares}")


if __name__ == "__main__":
    main()
