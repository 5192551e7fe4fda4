#!/usr/bin/env python3
"""A run's learning curve as the product serves it: every snapshot exported and evaluated through the binary.

    python3 models/experiments/served_curve.py --run ga-ms7 [--conditions clean noisy scan] [--threads 1]
    python3 models/experiments/served_curve.py --run ga-ms7 --weights ga-avg.pt   # score files, print, write nothing

train.py's validation rows score kNN patches of all points in Python; what a client gets is the served pipeline
(server patches, overlap merge, thresholds). This script takes each weights-only snapshot of the run
(cache/snapshots/<run>_<step>.pt) and its checkpoint (checkpoints/<run>.pt, the last step), exports each to a
temporary directory with export.py, scores it with evaluate.py on the 4 validation ABC parts under each condition,
and appends one row per step to runs/<run>-served.csv (steps already there are skipped, so it resumes). Only the
validation set: choosing weights by the held-out STEP parts would spend the test set.
"""
from __future__ import annotations

import argparse
import csv
import glob
import json
import os
import re
import subprocess
import sys
import tempfile

HERE = os.path.dirname(os.path.abspath(__file__))
MODELS_DIR = os.path.dirname(HERE)
TRAINING = os.path.join(MODELS_DIR, "training")
RUNS_DIR = os.path.join(TRAINING, "runs")
SNAP_DIR = os.path.join(TRAINING, "cache", "snapshots")
CKPT_DIR = os.path.join(MODELS_DIR, "checkpoints")
# (column suffix, evaluate.py head, metric)
FIGURES = [("ang", "normals", "ang_loss"), ("ang_sharp", "normals", "ang_loss_sharp"),
           ("ang_smooth", "normals", "ang_loss_smooth"), ("balacc", "sharp", "balanced_accuracy"),
           ("iou", "sharp", "iou")]


def weights_of(run):
    """{step: path} over the run's snapshots and its checkpoint (whose step is read from the file)."""
    import torch
    found = {}
    for p in glob.glob(os.path.join(SNAP_DIR, f"{glob.escape(run)}_*.pt")):
        m = re.fullmatch(re.escape(run) + r"_(\d+)\.pt", os.path.basename(p))
        if m:
            found[int(m.group(1))] = p
    ckpt = os.path.join(CKPT_DIR, f"{run}.pt")
    if os.path.exists(ckpt):
        found.setdefault(int(torch.load(ckpt, map_location="cpu", weights_only=False)["step"]), ckpt)
    return dict(sorted(found.items()))


def served_figures(arch, weights, conditions, threads):
    """{column: value} of one set of weights, exported and evaluated through the binary."""
    row = {}
    with tempfile.TemporaryDirectory() as work:
        subprocess.run([sys.executable, os.path.join(TRAINING, "export.py"), "--arch", arch, "--out-dir", work,
                        "--checkpoint", f"{arch}={weights}", "--metrics", ""],
                       check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        for cond in conditions:
            out = os.path.join(work, cond)
            subprocess.run([sys.executable, os.path.join(TRAINING, "evaluate.py"), "--models-dir", work,
                            "--models", arch, "--threads", str(threads), "--condition", cond, "--out", out],
                           check=True, stdout=subprocess.DEVNULL)
            stem = "results" if cond == "clean" else f"results_{cond}"
            with open(os.path.join(out, f"{stem}.json")) as fh:
                models = json.load(fh)["models"]
            for col, head, metric in FIGURES:
                row[f"{cond}_{col}"] = f"{models[f'{arch}-{head}']['mean'][metric]:.5f}"
    return row


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--run", required=True, help="a train.py --name, e.g. ga-ms7 (the arch is its prefix)")
    ap.add_argument("--conditions", nargs="+", default=["clean", "noisy", "scan"])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--weights", nargs="+", help="score these weight files of the run instead of its snapshots")
    a = ap.parse_args(argv)
    arch = a.run.split("-")[0]
    if arch not in ("ga", "dgcnn"):
        ap.error(f"run {a.run!r}: the name must start with ga- or dgcnn-")
    if a.weights:
        for weights in a.weights:
            row = served_figures(arch, weights, a.conditions, a.threads)
            print(weights, " ".join(f"{k}={v}" for k, v in row.items()), flush=True)
        return
    path = os.path.join(RUNS_DIR, f"{a.run}-served.csv")
    columns = ["step"] + [f"{c}_{col}" for c in a.conditions for col, _, _ in FIGURES]
    done = set()
    if os.path.exists(path):
        with open(path) as fh:
            reader = csv.DictReader(fh)
            if reader.fieldnames != columns:
                sys.exit(f"{path} has columns {reader.fieldnames}; pass the conditions it was made with")
            done = {int(r["step"]) for r in reader}
    todo = {s: p for s, p in weights_of(a.run).items() if s not in done}
    if not todo and not done:
        sys.exit(f"no snapshots or checkpoint for run {a.run!r}")
    new = not os.path.exists(path)
    with open(path, "a", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=columns)
        if new:
            w.writeheader()
        for step, weights in todo.items():
            row = {"step": step, **served_figures(arch, weights, a.conditions, a.threads)}
            w.writerow(row); fh.flush()
            print(" ".join(f"{k}={v}" for k, v in row.items()), flush=True)


if __name__ == "__main__":
    main()
