"""Gradient check of the Geometric-Attention modules on real training patches (markdown table).

    python3 models/experiments/grad_check.py [--ckpt models/checkpoints/ga-export.pt]

Per EdgeConv layer: gradient norms of W_q, W_k and the semantic MLP vs the layer's own conv, the spread of the
edge weights (std of k*softmax), and the overlap of the GA neighbours with the plain kNN of the same layer.
"""
import argparse
import os
import sys

import numpy as np
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
TRAINING = os.path.join(os.path.dirname(HERE), "training")
sys.path.insert(0, TRAINING)
import data  # noqa: E402
from nets import GeoNet, input_features, normalize_patch  # noqa: E402
from pca_features import knn  # noqa: E402
from train import losses  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--ckpt", default=os.path.join(os.path.dirname(HERE), "checkpoints", "ga-export.pt"))
    a = ap.parse_args()
    torch.set_num_threads(1)
    net = GeoNet("ga")
    st = torch.load(a.ckpt, map_location="cpu", weights_only=False)
    net.load_state_dict(st["model"])
    net.train()
    X, N, S = (torch.from_numpy(x) for x in data.PatchSampler([data.load_cloud(m) for m in data.TRAIN_IDS],
                                                                seed=7).sample(4))
    stats = {}
    hooks = []
    for name in ("ec1", "ec2", "ec3"):
        ga = getattr(net, name).ga

        def hook(mod, inp, out, name=name):
            stats[name] = (inp, out)
        hooks.append(ga.register_forward_hook(hook))
    n, s = net(X)
    ln, ls, _ = losses(n, s, N, S, 10.17)
    (ln + ls).backward()
    print(f"step {st['step']}, 4 training patches, loss {float(ln + ls):.4f}\n")
    print("| layer | ‖∇W_q‖ | ‖∇W_k‖ | ‖∇semantic‖ | ‖∇EdgeConv W_j‖ | std of edge weights | overlap GA vs kNN |")
    print("|---|---|---|---|---|---|---|")
    for name in ("ec1", "ec2", "ec3"):
        ec = getattr(net, name)
        ga = ec.ga
        (feat, pos, k), (idx, w) = stats[name]
        plain = knn(pos, k)
        ov = np.mean([len(np.intersect1d(a_, b_)) / k for a_, b_ in
                      zip(idx.reshape(-1, k)[:2000].numpy(), plain.reshape(-1, k)[:2000].numpy())])
        gs = torch.cat([p.grad.reshape(-1) for p in ga.sem.parameters()]).norm()
        print(f"| {name} | {ga.q.weight.grad.norm():.3e} | {ga.k.weight.grad.norm():.3e} | {gs:.3e} | "
              f"{ec.lin_j.weight.grad.norm():.3e} | {w.std():.3f} | {ov:.3f} |")


if __name__ == "__main__":
    main()
