#!/usr/bin/env python3
"""The learned models' validation accuracy with their dense layers in bfloat16 against float32, through one build.

    python3 bench/dense_precision.py [--binary target/release/geoattn] [--conditions clean,noisy,dense,scan]
                                     [--out bench/results/dense_precision.md]

For every condition, models/training/evaluate.py sends the validation clouds through `geoattn predict` twice, with
GEOATTN_DENSE_PRECISION=float32 and =auto (bfloat16 products where the CPU has AVX-512 BF16, `--dense-precision`),
and the table gives each network's angular loss, near-sharp angular loss and sharp balanced accuracy both ways and
the relative change. The bfloat16 layers ship only while every change stays within 1%. On a CPU without AVX-512
BF16 both runs are float32 and the changes are zero.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FILES = {"clean": "results.json", "noisy": "results_noisy.json", "dense": "results_dense.json", "scan": "results_scan.json"}
METRICS = [("normals", "ang_loss", "angular loss"), ("normals", "ang_loss_sharp", "near-sharp loss"),
           ("sharp", "balanced_accuracy", "sharp balanced accuracy")]


def evaluate(binary: str, condition: str, precision: str, out: str) -> dict:
    env = dict(os.environ, GEOATTN_DENSE_PRECISION=precision)
    cmd = [sys.executable, os.path.join(REPO, "models", "training", "evaluate.py"), "--binary", binary,
           "--condition", condition, "--models", "ga", "dgcnn", "--out", out]
    subprocess.run(cmd, check=True, env=env, stdout=subprocess.DEVNULL)
    with open(os.path.join(out, FILES[condition])) as fh:
        return json.load(fh)["models"]


def cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as fh:
            info = fh.read()
    except OSError:
        return "unknown CPU"
    name = next((line.split(":", 1)[1].strip() for line in info.splitlines() if line.startswith("model name")), "?")
    flags = next((line.split(":", 1)[1].split() for line in info.splitlines() if line.startswith("flags")), [])
    return f"{name}, {'with' if 'avx512_bf16' in flags else 'without'} AVX-512 BF16"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--binary", default=os.path.join(REPO, "target", "release", "geoattn"))
    ap.add_argument("--conditions", default="clean,noisy,dense,scan")
    ap.add_argument("--out", default=os.path.join(REPO, "bench", "results", "dense_precision.md"))
    args = ap.parse_args()
    rows, worst = [], 0.0
    with tempfile.TemporaryDirectory() as tmp:
        for condition in args.conditions.split(","):
            runs = {p: evaluate(args.binary, condition, p, os.path.join(tmp, f"{condition}-{p}")) for p in ("float32", "auto")}
            for net in ("ga", "dgcnn"):
                for task, key, label in METRICS:
                    f32 = runs["float32"][f"{net}-{task}"]["mean"][key]
                    bf16 = runs["auto"][f"{net}-{task}"]["mean"][key]
                    change = (bf16 - f32) / f32 * 100
                    worst = max(worst, abs(change))
                    rows.append(f"| {condition} | {net} | {label} | {f32:.5f} | {bf16:.5f} | {change:+.3f}% |")
                    print(rows[-1], flush=True)
    lines = [
        f"`python3 bench/dense_precision.py --conditions {args.conditions}` ({cpu_name()}): the validation clouds "
        "through `geoattn predict`, `--dense-precision float32` against `auto`.",
        "",
        "| condition | net | metric | float32 | bfloat16 | change |",
        "|---|---|---|---:|---:|---:|",
        *rows,
        "",
        f"Largest relative change: {worst:.3f}% (the bfloat16 layers ship while it stays within 1%).",
        "",
    ]
    with open(args.out, "w") as fh:
        fh.write("\n".join(lines))
    print(f"largest relative change {worst:.3f}%; wrote {args.out}")


if __name__ == "__main__":
    main()
