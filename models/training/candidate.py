#!/usr/bin/env python3
"""Candidate weights against the shipped ones, on every evaluation the card reports, through the binary.

    python3 models/training/candidate.py --checkpoint ga=models/checkpoints/ga-ms8.pt \
        [--checkpoint dgcnn=models/checkpoints/dgcnn-ms8.pt] --out /tmp/ms8 [--suites clean noisy ...] [--reuse]

Exports each named checkpoint into <out>/models with export.py, runs evaluate.py there for every suite (the shipped
files' set and condition) into <out>/eval, and writes <out>/compare.md: for each suite and arch, each figure of the
candidate beside the shipped one from models/eval/<stem>.json, with the change signed so that + is better. The
decision to ship is made on the validation suites; the held-out STEP parts are reported beside them, not tuned on.
`--reuse` skips evaluations whose files already exist under <out>/eval (a resumed comparison).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
MODELS_DIR = os.path.dirname(HERE)
SHIPPED_EVAL = os.path.join(MODELS_DIR, "eval")
sys.path.insert(0, HERE)
from eval_suites import SUITES, stem  # noqa: E402

# (head, metric, label, +1 when higher is better)
FIGURES = [("normals", "ang_loss", "ang. loss", -1), ("normals", "ang_loss_sharp", "near-sharp", -1),
           ("sharp", "balanced_accuracy", "bal. acc.", +1), ("sharp", "iou", "IoU", +1),
           ("sharp", "fpr_thin", "thin-wall FP", -1)]


def run(args):
    print("+", " ".join(args), flush=True)
    subprocess.run([sys.executable, *args], check=True, stdout=subprocess.DEVNULL)


def means(path):
    with open(path) as fh:
        return {k: v["mean"] for k, v in json.load(fh)["models"].items()}


def compare_rows(suite, archs, shipped, candidate):
    """Markdown rows: one per arch and figure present in both result files."""
    rows = []
    for arch in archs:
        for head, metric, label, sign in FIGURES:
            key = f"{arch}-{head}"
            old, new = shipped.get(key, {}).get(metric), candidate.get(key, {}).get(metric)
            if old is None or new is None:
                continue
            better = sign * (new - old) + 0.0  # no "-0.0000" for an unchanged figure
            rows.append(f"| {suite} | {arch} | {label} | {old:.4f} | {new:.4f} | {better:+.4f} |")
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint", action="append", required=True, metavar="ARCH=PATH")
    ap.add_argument("--out", required=True, help="a work directory (models/ and eval/ are written under it)")
    ap.add_argument("--suites", nargs="+", default=list(SUITES), choices=list(SUITES))
    ap.add_argument("--threads", type=int, default=1, help="the binary's --threads")
    ap.add_argument("--reuse", action="store_true", help="keep evaluation files already under <out>/eval")
    a = ap.parse_args(argv)
    checkpoints = dict(c.split("=", 1) for c in a.checkpoint)
    for arch, path in checkpoints.items():
        if arch not in ("ga", "dgcnn"):
            ap.error(f"--checkpoint {arch}=...: the arch is ga or dgcnn")
        if not os.path.exists(path):
            ap.error(f"--checkpoint {arch}={path}: no such file")
    archs = sorted(checkpoints)
    models_dir, eval_dir = os.path.join(a.out, "models"), os.path.join(a.out, "eval")
    os.makedirs(eval_dir, exist_ok=True)
    os.makedirs(models_dir, exist_ok=True)
    if not (a.reuse and all(os.path.exists(os.path.join(models_dir, f"{x}.onnx")) for x in archs)):
        run([os.path.join(HERE, "export.py"), "--arch", *archs, "--out-dir", models_dir, "--metrics", "",
             "--checkpoint", *(f"{x}={checkpoints[x]}" for x in archs)])
    lines = ["| suite | arch | figure | shipped | candidate | better by |", "|---|---|---|---|---|---|"]
    for suite in a.suites:
        set_name, condition = SUITES[suite]
        name = stem(set_name, condition)
        shipped_path = os.path.join(SHIPPED_EVAL, f"{name}.json")
        candidate_path = os.path.join(eval_dir, f"{name}.json")
        if not (a.reuse and os.path.exists(candidate_path)):
            run([os.path.join(HERE, "evaluate.py"), "--models-dir", models_dir, "--models", *archs,
                 "--threads", str(a.threads), "--set", set_name, "--condition", condition, "--out", eval_dir])
        if not os.path.exists(shipped_path):
            print(f"{suite}: no shipped {shipped_path} to compare with", flush=True)
            continue
        lines += compare_rows(suite, archs, means(shipped_path), means(candidate_path))
    table = "\n".join(lines) + "\n"
    with open(os.path.join(a.out, "compare.md"), "w") as fh:
        fh.write(f"Candidate {', '.join(f'{x}={checkpoints[x]}' for x in archs)} against models/eval "
                 f"(`candidate.py`; + is better).\n\n" + table)
    print(table)


if __name__ == "__main__":
    main()
