#!/usr/bin/env python3
"""How the served patch size was chosen (export.SERVED_PATCH_POINTS, the ONNX files' geoattn.patch_points).

    python3 models/experiments/patch_sweep.py [--sizes 1024 1536 2048 3072] [--models ga dgcnn] \
        [--out models/eval/patch_sweep.md]

The networks take patches of any size (their kNN, attention and global max run over whatever N they are given); the
server cuts the cloud into patches of the size the file declares. For each size, copies of models/<model>.onnx that
declare it are served by the release binary (`geoattn predict`, its defaults otherwise) on evaluate.py's validation
parts (clean, noisy at sigma = 0.5 h, one scanner view) and on the held-out STEP parts (the same three), and scored as
evaluate.py scores them (mean over the clouds): angular loss, near-sharp angular loss, sharp balanced accuracy, and
the mean wall time of one `geoattn predict` of a cloud (both cores; the process's start and model load included).
"""
from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
TRAINING = os.path.join(os.path.dirname(HERE), "training")
sys.path.insert(0, TRAINING)
import data  # noqa: E402
import evaluate  # noqa: E402
from export import set_patch_points  # noqa: E402

SETS = ["abc-val", "step-test"]
CONDITIONS = {k: evaluate.CORRUPTIONS[k] for k in ("clean", "noisy", "scan")}


def models_declaring(size, models, work):
    """A directory with copies of models/<model>.onnx whose geoattn.patch_points is `size`."""
    out = os.path.join(work, f"p{size}")
    os.makedirs(out, exist_ok=True)
    for name in models:
        path = os.path.join(out, f"{name}.onnx")
        shutil.copyfile(os.path.join(evaluate.MODELS_DIR, f"{name}.onnx"), path)
        set_patch_points(path, size)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--binary", default=os.path.join(evaluate.REPO, "target", "release", "geoattn"))
    ap.add_argument("--sizes", nargs="+", type=int, default=[1024, 1536, 2048, 3072])
    ap.add_argument("--models", nargs="+", default=["ga", "dgcnn"])
    ap.add_argument("--out", default=os.path.join(evaluate.MODELS_DIR, "eval", "patch_sweep.md"))
    a = ap.parse_args(argv)
    lines = ["# Served patch size", "",
             "`python3 models/experiments/patch_sweep.py` (its docstring says how): the same weights served with "
             "patches of each size. Mean over the clouds; seconds: one `geoattn predict` of a cloud, both cores.", ""]
    with tempfile.TemporaryDirectory() as work:
        dirs = {size: models_declaring(size, a.models, work) for size in a.sizes}
        for set_name in SETS:
            lines += [f"## {set_name}", "", "| condition | model | patch points | angular loss | near-sharp angular loss "
                      "| sharp balanced accuracy | seconds per cloud |", "|---|---|---|---|---|---|---|"]
            for condition, corrupt in CONDITIONS.items():
                clouds = [(mid, corrupt(c, mid)) for mid, c in evaluate.evaluation_set(set_name, condition,
                                                                                         data.N_CLOUD)[0]]
                for model in a.models:
                    for size in a.sizes:
                        rows = []
                        for mid, c in clouds:
                            t = time.time()
                            normals, prob, _ = evaluate.predict_with_binary(a.binary, dirs[size], model, c["points"],
                                                                            0, work)
                            seconds = time.time() - t
                            gt_s = c["sharp"].astype(bool)
                            m = evaluate.normal_metrics(normals, c["normals"], gt_s)
                            ba = evaluate.sharp_metrics(prob >= 0.5, gt_s)["balanced_accuracy"]
                            rows.append((m["ang_loss"], m.get("ang_loss_sharp", np.nan), ba, seconds))
                        loss, near, ba, seconds = np.nanmean(rows, 0)
                        line = (f"| {condition} | `{model}` | {size} | {loss:.4f} | {near:.3f} | {ba:.4f} | "
                                f"{seconds:.2f} |")
                        lines.append(line)
                        print(set_name, line, flush=True)
            lines.append("")
    with open(a.out, "w") as fh:
        fh.write("\n".join(lines))
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
