#!/usr/bin/env python3
"""The learning curve of the shipped lineage of fine-tunes, per architecture, as one figure.

    python3 models/experiments/learning_curve.py [--out models/learning_curve.png] \
        [--served-out models/served_curve.png]

x: multi-scale steps since the widened single-scale nets, the runs of a lineage one after another (each run starts
from the previous run's last weights, but ga-ms10sh from the mean of ga-ms7 and ga-ms9, and it trains the sharp
head alone; ga-ms16nh trains the normals head alone, and the shipped head is its mean with the shorter ga-ms15nh's;
ga-ms23ctx trains the sharp head with context alone, from that mean);
y: the validation rows of runs/<run>-history.csv, on the 16 fixed validation patches, clean and with 0.5 h noise
(train.val_patches), with the patch PCA on the same patches for reference.
The second figure: the served figures of each run's snapshots (runs/<run>-served.csv, served_curve.py) on the 4
validation parts through the binary, where a run has them.
"""
from __future__ import annotations

import argparse
import csv
import os

HERE = os.path.dirname(os.path.abspath(__file__))
RUNS = os.path.join(os.path.dirname(HERE), "training", "runs")
LINEAGE = {"ga": ["ga-ms", "ga-ms2", "ga-ms4", "ga-ms5", "ga-ms6", "ga-ms7", "ga-ms8", "ga-ms9", "ga-ms10sh",
                  "ga-ms16nh", "ga-ms23ctx"],
           "dgcnn": ["dgcnn-ms", "dgcnn-ms2", "dgcnn-ms4", "dgcnn-ms5", "dgcnn-ms6", "dgcnn-ms7", "dgcnn-ms8", "dgcnn-ms9"]}
SERVED_PANELS = [("clean_ang", "angular loss, clean"), ("noisy_ang", "angular loss, noise 0.5 h"),
                 ("scan_ang", "angular loss, one scanner view"), ("clean_balacc", "sharp balanced accuracy, clean"),
                 ("noisy_balacc", "sharp balanced accuracy, noise 0.5 h"),
                 ("scan_balacc", "sharp balanced accuracy, one scanner view")]
PANELS = [("val_ang", "val_ang_pca", "angular loss, clean"), ("noisy_ang", "noisy_ang_pca", "angular loss, noise 0.5 h"),
          ("val_balacc", None, "sharp balanced accuracy, clean"), ("noisy_balacc", None, "sharp balanced accuracy, noise 0.5 h")]


def chained(runs):
    """(x, rows, run starts) over the runs that exist, each run's steps after the previous run's last."""
    xs, rows, starts, offset = [], [], [], 0
    for run in runs:
        path = os.path.join(RUNS, f"{run}-history.csv")
        if not os.path.exists(path):
            continue
        with open(path) as f:
            val = [r for r in csv.DictReader(f) if r.get("val_ang")]
        starts.append((offset, run))
        xs += [offset + int(r["step"]) for r in val]
        rows += val
        offset += int(val[-1]["step"])
    return xs, rows, starts


def chained_served(runs):
    """(x, rows, run starts) over the runs with a served curve, each run at its offset in `chained`."""
    xs, rows, starts = [], [], []
    for offset, run in chained(runs)[2]:
        served = os.path.join(RUNS, f"{run}-served.csv")
        if os.path.exists(served):
            with open(served) as f:
                got = sorted(csv.DictReader(f), key=lambda r: int(r["step"]))
            starts.append((offset, run))
            xs += [offset + int(r["step"]) for r in got]
            rows += got
    return xs, rows, starts


def plot_served(plt, out):
    fig, axes = plt.subplots(2, 3, figsize=(13, 6.5), sharex=True)
    for arch, colour in (("ga", "tab:red"), ("dgcnn", "tab:blue")):
        xs, rows, starts = chained_served(LINEAGE[arch])
        for ax, (key, title) in zip(axes.ravel(), SERVED_PANELS):
            ax.plot(xs, [float(r[key]) for r in rows], color=colour, lw=1.2, marker=".", label=arch)
            for x, run in starts:
                ax.axvline(x, color=colour, alpha=0.15, lw=0.8)
            ax.set_title(title, fontsize=10)
    fig.supxlabel("multi-scale fine-tune steps, as in the learning curve; faint lines: a run with a served curve "
                  "starts", fontsize=10)
    axes[0, 0].legend(fontsize=8)
    fig.suptitle("Served figures of the runs' snapshots (served_curve.py): the 4 validation parts through "
                 "geoattn predict", fontsize=10)
    fig.tight_layout()
    fig.savefig(out, dpi=90)
    print(out)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=os.path.join(os.path.dirname(HERE), "learning_curve.png"))
    ap.add_argument("--served-out", default=os.path.join(os.path.dirname(HERE), "served_curve.png"))
    a = ap.parse_args()
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(2, 2, figsize=(11, 7), sharex=True)
    for arch, colour in (("ga", "tab:red"), ("dgcnn", "tab:blue")):
        xs, rows, starts = chained(LINEAGE[arch])
        for ax, (key, ref, title) in zip(axes.ravel(), PANELS):
            ax.plot(xs, [float(r[key]) for r in rows], color=colour, lw=1.2, label=arch)
            if ref and arch == "ga":
                ax.axhline(float(rows[0][ref]), color="grey", ls=":", lw=1, label="patch PCA (k = 16)")
            for x, run in starts[1:]:
                ax.axvline(x, color=colour, alpha=0.15, lw=0.8)
            ax.set_title(title, fontsize=10)
    fig.supxlabel("multi-scale fine-tune steps (batch 8 x 1024 points); faint lines: a run starts", fontsize=10)
    axes[0, 0].legend(fontsize=8)
    fig.suptitle("Validation curves of the shipped lineage: " + " -> ".join(r.removeprefix("ga-") for r in LINEAGE["ga"])
                 + " (ga-*), and DGCNN's", fontsize=10)
    fig.tight_layout()
    fig.savefig(a.out, dpi=90)
    print(a.out)
    plot_served(plt, a.served_out)


if __name__ == "__main__":
    main()
