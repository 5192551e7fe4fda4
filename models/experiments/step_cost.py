#!/usr/bin/env python3
"""Seconds of one training step (forward, losses, backward, Adam) on random patches, per architecture.

    OMP_NUM_THREADS=1 python3 models/experiments/step_cost.py [--arch ga,dgcnn] [--batch 8] [--P 1024] [--repeat 5]

Multi-scale nets in float32 on one thread, as train.py runs them on a CPU without bf16; prints the median and the
range of the process CPU time per step (the time the step itself used, whatever else the machine runs).
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import torch

HERE = os.path.dirname(os.path.abspath(__file__))
TRAINING = os.path.join(os.path.dirname(HERE), "training")
sys.path.insert(0, TRAINING)
import train  # noqa: E402
from nets import GeoNet  # noqa: E402


def step_seconds(arch, batch, P, repeat):
    torch.manual_seed(0)
    net = GeoNet(arch, multiscale=True)
    opt = torch.optim.Adam(net.parameters(), 1e-4)
    X = torch.randn(batch, P, 3)
    N = torch.nn.functional.normalize(torch.randn(batch, P, 3), dim=-1)
    S = (torch.rand(batch, P) > 0.9).float()

    def step():
        n, s = net(X)
        ln, ls, _ = train.losses(n, s, N, S, 9.0)
        opt.zero_grad(set_to_none=True)
        (ln + ls).backward()
        opt.step()

    step()  # allocations and first-call dispatch
    times = []
    for _ in range(repeat):
        t0 = time.process_time()
        step()
        times.append(time.process_time() - t0)
    return sorted(times)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--arch", default="ga,dgcnn")
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--P", type=int, default=1024)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    for arch in a.arch.split(","):
        t = step_seconds(arch, a.batch, a.P, a.repeat)
        print(f"{arch}: {t[len(t) // 2]:.2f} s per step (median of {len(t)}, {t[0]:.2f}-{t[-1]:.2f}), "
              f"batch {a.batch} x {a.P} points, {a.threads} thread(s)", flush=True)


if __name__ == "__main__":
    main()
