#!/usr/bin/env python3
"""Calibrate the classical `pca` model's noise-aware sharp threshold on the 12 training ABC parts.

    python3 models/experiments/pca_threshold.py [--out models/eval/pca_threshold.md]

The `pca` model calls a point sharp when its surface variation sv = l0 / (l0 + l1 + l2) over its 16 nearest points
exceeds a threshold. Noise raises every point's sv (sigma = 0.5 h puts a flat face's sv near 0.05, eight times the
clean threshold), so a fixed threshold calls a noisy cloud sharp everywhere. The server's threshold is therefore
t0 + c x q-quantile(sv of the cloud): noise adds about the same floor to every point's sv, and on a CAD part at
least a quarter of the points lie on flat or gently curved faces, whose sv is that floor. This script picks t0 on
the clean parts, then q and c on the parts clean and with Gaussian noise of 0.25, 0.5 and 1 x the sampling distance
h (the pair maximising the mean balanced accuracy over the four conditions), and prints the table with, per noise
level, the mean of each part's own best threshold (an oracle no rule of sv alone can beat).
"""
from __future__ import annotations

import argparse
import os
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
TRAINING = os.path.join(os.path.dirname(HERE), "training")
sys.path.insert(0, TRAINING)
import data  # noqa: E402
from evaluate import balanced_accuracy, best_threshold, pca_cloud, with_noise  # noqa: E402

NOISE = (0.0, 0.25, 0.5, 1.0)
QUANTILES = (0.1, 0.25, 0.5)
FACTORS = (1.0, 1.5, 2.0, 2.5, 3.0)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=os.path.join(os.path.dirname(HERE), "eval", "pca_threshold.md"))
    a = ap.parse_args()
    parts = {s: [] for s in NOISE}  # noise -> [(sv, labels)]
    for mid in data.TRAIN_IDS:
        c = data.load_cloud(mid)
        for s in NOISE:
            cloud = with_noise(c, mid, s) if s else c
            parts[s].append((pca_cloud(cloud["points"])[1], c["sharp"].astype(bool)))
    t0, _ = best_threshold(np.concatenate([sv for sv, _ in parts[0.0]]), np.concatenate([y for _, y in parts[0.0]]))

    def score(q, c):
        """Mean balanced accuracy per noise level, each part thresholded at t0 + c x its q-quantile sv."""
        return [float(np.mean([balanced_accuracy(sv > t0 + c * np.quantile(sv, q), y) for sv, y in parts[s]]))
                for s in NOISE]

    rows = {(q, c): score(q, c) for q in QUANTILES for c in FACTORS}
    best = max(rows, key=lambda qc: np.mean(rows[qc]))
    fixed = [float(np.mean([balanced_accuracy(sv > t0, y) for sv, y in parts[s]])) for s in NOISE]
    oracle = [float(np.mean([best_threshold(sv, y)[1] for sv, y in parts[s]])) for s in NOISE]
    lines = [f"`python3 models/experiments/pca_threshold.py`: surface variation over 16 neighbours, the 12 training "
             f"ABC parts (~32k points), Gaussian noise of sigma x h. t0 = {t0:.5g} (best clean threshold); chosen "
             f"q = {best[0]}, c = {best[1]} (threshold t0 + c x q-quantile of the cloud's sv). Mean balanced "
             "accuracy of the sharp labels per noise level:", "",
             "| threshold | " + " | ".join(f"sigma = {s} h" for s in NOISE) + " | mean |",
             "|---|" + "---:|" * (len(NOISE) + 1),
             "| fixed t0 | " + " | ".join(f"{x:.3f}" for x in fixed) + f" | {np.mean(fixed):.3f} |"]
    for (q, c), r in rows.items():
        mark = "**" if (q, c) == best else ""
        lines.append(f"| {mark}t0 + {c} x q{q}{mark} | " + " | ".join(f"{x:.3f}" for x in r) + f" | {np.mean(r):.3f} |")
    lines.append("| each part's own best threshold (oracle) | " + " | ".join(f"{x:.3f}" for x in oracle)
                 + f" | {np.mean(oracle):.3f} |")
    text = "\n".join(lines) + "\n"
    os.makedirs(os.path.dirname(a.out), exist_ok=True)
    with open(a.out, "w") as fh:
        fh.write(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
