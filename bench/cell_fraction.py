#!/usr/bin/env python3
"""Accuracy and patch count against the tiling's cell fraction (`--cell-fraction`), through the release binary.

    python3 bench/cell_fraction.py [--fractions 0.72 0.8 0.88] [--work bench/out/cell_fraction]
                                   [--out bench/results/cell_fraction.md]

For each fraction, `models/training/evaluate.py --models ga dgcnn --condition clean|noisy` runs with
GEOATTN_CELL_FRACTION set (the 4 validation ABC parts, ~32k points; noisy: sigma = 0.5 h). A larger cell leaves a
patch's border points less context but cuts the patches, so the cost, by about 1 / fraction. Results of a fraction
already under `--work` are reused.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MODELS = ("ga", "dgcnn")


def results(work: str, fraction: str, condition: str) -> dict:
    out = os.path.join(work, fraction)
    path = os.path.join(out, "results.json" if condition == "clean" else f"results_{condition}.json")
    if not os.path.exists(path):
        env = dict(os.environ, GEOATTN_CELL_FRACTION=fraction)
        cmd = [sys.executable, os.path.join(REPO, "models", "training", "evaluate.py"), "--models", *MODELS,
               "--condition", condition, "--out", out]
        subprocess.run(cmd, env=env, check=True, stdout=subprocess.DEVNULL)
    with open(path) as fh:
        return json.load(fh)["models"]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--fractions", nargs="+", default=["0.72", "0.8", "0.88"])
    ap.add_argument("--work", default=os.path.join(REPO, "bench", "out", "cell_fraction"))
    ap.add_argument("--out", default=os.path.join(REPO, "bench", "results", "cell_fraction.md"))
    a = ap.parse_args()
    rows = ["| condition | cell fraction | patches per part | ga angular loss | ga near-sharp | ga sharp bal. acc. "
            "| dgcnn angular loss | dgcnn near-sharp | dgcnn sharp bal. acc. |", "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for condition in ("clean", "noisy"):
        for f in a.fractions:
            r = results(a.work, f, condition)
            cells = [f"{r['ga-normals']['mean']['patches']:.1f}"]
            for m in MODELS:
                n, s = r[f"{m}-normals"]["mean"], r[f"{m}-sharp"]["mean"]
                cells += [f"{n['ang_loss']:.4f}", f"{n['ang_loss_sharp']:.4f}", f"{s['balanced_accuracy']:.4f}"]
            rows.append(f"| {condition} | {f} | " + " | ".join(cells) + " |")
    text = (f"`python3 bench/cell_fraction.py --fractions {' '.join(a.fractions)}`: the 4 validation ABC parts "
            "(~32k points) through `geoattn predict`, noisy = Gaussian noise of 0.5 x the sampling distance; "
            "means over the parts.\n\n" + "\n".join(rows) + "\n")
    os.makedirs(os.path.dirname(a.out), exist_ok=True)
    with open(a.out, "w") as fh:
        fh.write(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
