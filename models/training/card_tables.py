#!/usr/bin/env python3
"""The model card's result tables, printed as markdown from evaluate.py's files, so the card's figures are the files'.

    python3 models/training/card_tables.py conditions     # validation parts, every condition, pca / dgcnn / ga
    python3 models/training/card_tables.py step           # the held-out STEP parts
    python3 models/training/card_tables.py previous --previous models/eval/ms7   # shipped against earlier files
    python3 models/training/card_tables.py rotations      # R = 1 / 4 / 8 (results*_rot4, results*_rot8)
    python3 models/training/card_tables.py per-model      # clean, each validation part
    python3 models/training/card_tables.py readme         # the top-level README's table (validation parts)
    python3 models/training/card_tables.py readme-rotations   # the top-level README's ensemble table (ga)

`--eval DIR` reads another directory of results (default models/eval).
"""
from __future__ import annotations

import argparse
import json
import math
import os

HERE = os.path.dirname(os.path.abspath(__file__))
EVAL = os.path.join(os.path.dirname(HERE), "eval")

VAL_CONDITIONS = [("results", "clean, ~32k"), ("results_noisy", "noisy σ = 0.5 h, ~32k"),
                  ("results_scan", "one scanner view"), ("results_dense", "dense, ~100k"),
                  ("results_strays", "2% stray points"), ("results_uneven", "uneven density")]
STEP_CONDITIONS = [("results_step-test", "clean, ~32k"), ("results_step-test_noisy", "noisy σ = 0.5 h"),
                   ("results_step-test_scan", "one scanner view"), ("results_step-test_dense", "dense, ~100k")]
ROT_CONDITIONS = [("results", "clean, ~32k"), ("results_noisy", "noisy σ = 0.5 h"), ("results_scan", "one scanner view"),
                  ("results_dense", "dense, ~100k"), ("results_step-test", "STEP parts, clean"),
                  ("results_step-test_noisy", "STEP parts, noisy"), ("results_step-test_scan", "STEP parts, one view")]
README_CONDITIONS = [("results", "clean, ~32k"), ("results_noisy", "noisy σ = 0.5 h"),
                     ("results_scan", "one scanner view, depth noise 0.5 h"), ("results_dense", "dense, ~100k"),
                     ("results_strays", "2% stray points 1–8 h off the surface"),
                     ("results_uneven", "uneven density (e³ : 1 across the part)")]
README_ROT_CONDITIONS = [("results", "clean, ~32k"), ("results_noisy", "noisy σ = 0.5 h"),
                         ("results_dense", "dense, ~100k"), ("results_step-test", "held-out STEP parts, clean"),
                         ("results_step-test_noisy", "held-out STEP parts, noisy")]
PREVIOUS_CONDITIONS = [("results", "clean"), ("results_noisy", "noisy σ = 0.5 h"), ("results_scan", "one scanner view"),
                       ("results_dense", "dense"), ("results_strays", "2% stray points"),
                       ("results_uneven", "uneven density"), ("results_step-test", "STEP parts, clean"),
                       ("results_step-test_noisy", "STEP parts, noisy"), ("results_step-test_scan", "STEP parts, one view"),
                       ("results_step-test_dense", "STEP parts, dense")]
MODELS = ["pca", "dgcnn", "ga"]


def load(eval_dir, stem):
    path = os.path.join(eval_dir, f"{stem}.json")
    if not os.path.exists(path):
        return None
    with open(path) as fh:
        return json.load(fh)["models"]


def ensemble(eval_dir, stem):
    """The results of one suite served plainly and as rotation ensembles of 4 and 8 (None where a file is missing)."""
    return [load(eval_dir, stem), load(eval_dir, f"{stem}_rot4"), load(eval_dir, f"{stem}_rot8")]


def figure(models, model, head, metric):
    """One mean figure, or nan where the file or the figure is missing."""
    if models is None or f"{model}-{head}" not in models:
        return math.nan
    v = models[f"{model}-{head}"]["mean"].get(metric)
    return math.nan if v is None else float(v)


def fmt(v, digits):
    return "–" if v is None or math.isnan(v) else f"{v:.{digits}f}"


def conditions(eval_dir):
    lines = ["| condition | model | angular loss | near-sharp angular loss | smooth angular loss | mean angle | sharp "
             "balanced accuracy | sharp IoU | false pos. > 4 h | false pos. on walls < 3 h | patches per cloud |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for stem, label in VAL_CONDITIONS:
        m = load(eval_dir, stem)
        for model in MODELS:
            n = lambda k: figure(m, model, "normals", k)  # noqa: E731
            s = lambda k: figure(m, model, "sharp", k)  # noqa: E731
            lines.append(f"| {label} | `{model}` | {fmt(n('ang_loss'), 4)} | {fmt(n('ang_loss_sharp'), 3)} | "
                         f"{fmt(n('ang_loss_smooth'), 4)} | {fmt(n('mean_angle_deg'), 2)}° | "
                         f"{fmt(s('balanced_accuracy'), 4)} | {fmt(s('iou'), 3)} | {fmt(s('fpr_smooth'), 4)} | "
                         f"{fmt(s('fpr_thin'), 4)} | {fmt(n('patches'), 1)} |")
    return lines


def triple(values, digits, best):
    """'a / b / c' with the best figure in bold, every one that ties with it as printed (best: min or max, None for
    no bold)."""
    texts = [fmt(v, digits) for v in values]
    shown = [round(v, digits) for v in values if not math.isnan(v)]
    if best and shown:
        top = best(shown)
        texts = [f"**{t}**" if not math.isnan(v) and round(v, digits) == top else t for t, v in zip(texts, values)]
    return " / ".join(texts)


def triples(eval_dir, conditions_, thin_column):
    """One row per condition: each figure as pca / dgcnn / ga, the best in bold."""
    lines = ["| condition | model | angular loss | near-sharp angular loss | sharp balanced accuracy | sharp IoU |"
             + (" false pos. on walls < 3 h |" if thin_column else ""),
             "|---|---|---|---|---|---|" + ("---|" if thin_column else "")]
    for stem, label in conditions_:
        m = load(eval_dir, stem)
        col = lambda head, k: [figure(m, x, head, k) for x in MODELS]  # noqa: E731
        row = (f"| {label} | `pca` / `dgcnn` / `ga` | {triple(col('normals', 'ang_loss'), 4, min)} | "
               f"{triple(col('normals', 'ang_loss_sharp'), 3, min)} | "
               f"{triple(col('sharp', 'balanced_accuracy'), 3, max)} | {triple(col('sharp', 'iou'), 3, max)} |")
        if thin_column:
            thin = col("sharp", "fpr_thin")
            row += f" {'–' if all(math.isnan(v) for v in thin) else triple(thin, 3, None)} |"
        lines.append(row)
    return lines


def readme_rotations(eval_dir):
    lines = ["| `ga`, R = 1 / 4 / 8 | angular loss | sharp balanced accuracy |", "|---|---|---|"]
    for stem, label in README_ROT_CONDITIONS:
        files = ensemble(eval_dir, stem)
        row = lambda head, k, d: " / ".join(fmt(figure(m, "ga", head, k), d) for m in files)  # noqa: E731
        lines.append(f"| {label} | {row('normals', 'ang_loss', 4)} | {row('sharp', 'balanced_accuracy', 3)} |")
    return lines


def previous(eval_dir, previous_dir):
    lines = ["| condition | `ga` angular loss | `ga` near-sharp | `ga` balanced acc. / IoU | `dgcnn` angular loss | "
             "`dgcnn` near-sharp | `dgcnn` balanced acc. / IoU |", "|---|---|---|---|---|---|---|"]
    for stem, label in PREVIOUS_CONDITIONS:
        old, new = load(previous_dir, stem), load(eval_dir, stem)
        if old is None or new is None:
            continue
        cells = []
        for model in ("ga", "dgcnn"):
            f = lambda m, head, k: figure(m, model, head, k)  # noqa: E731
            cells += [f"{fmt(f(old, 'normals', 'ang_loss'), 4)} → {fmt(f(new, 'normals', 'ang_loss'), 4)}",
                      f"{fmt(f(old, 'normals', 'ang_loss_sharp'), 3)} → {fmt(f(new, 'normals', 'ang_loss_sharp'), 3)}",
                      f"{fmt(f(old, 'sharp', 'balanced_accuracy'), 3)} / {fmt(f(old, 'sharp', 'iou'), 3)} → "
                      f"{fmt(f(new, 'sharp', 'balanced_accuracy'), 3)} / {fmt(f(new, 'sharp', 'iou'), 3)}"]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return lines


def rotations(eval_dir):
    lines = ["| condition | model | angular loss, R = 1 / 4 / 8 | near-sharp | sharp balanced accuracy | sharp IoU |",
             "|---|---|---|---|---|---|"]
    for stem, label in ROT_CONDITIONS:
        files = ensemble(eval_dir, stem)
        for model in ("ga", "dgcnn"):
            row = lambda head, k, d: " / ".join(fmt(figure(m, model, head, k), d) for m in files)  # noqa: E731
            lines.append(f"| {label} | `{model}` | {row('normals', 'ang_loss', 4)} | "
                         f"{row('normals', 'ang_loss_sharp', 3)} | {row('sharp', 'balanced_accuracy', 3)} | "
                         f"{row('sharp', 'iou', 3)} |")
    return lines


def per_model(eval_dir):
    m = load(eval_dir, "results")
    lines = ["| model | pca | dgcnn | ga | pca bal. acc | dgcnn bal. acc | ga bal. acc |", "|---|---|---|---|---|---|---|"]
    for part in sorted(m["ga-normals"]["per_model"]):
        normals = [m[f"{x}-normals"]["per_model"][part] for x in MODELS]
        sharp = [m[f"{x}-sharp"]["per_model"][part]["balanced_accuracy"] for x in MODELS]
        lines.append(f"| {part} | " + " | ".join(f"{n['ang_loss']:.4f} / {n['ang_loss_sharp']:.3f}" for n in normals)
                     + " | " + " | ".join(f"{b:.4f}" for b in sharp) + " |")
    return lines


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("table", choices=["conditions", "step", "previous", "rotations", "per-model", "readme",
                                      "readme-rotations"])
    ap.add_argument("--eval", default=EVAL, help="the directory of evaluate.py's results")
    ap.add_argument("--previous", help="with `previous`: the directory of the earlier shipped files")
    a = ap.parse_args(argv)
    if a.table == "previous" and not a.previous:
        ap.error("previous needs --previous DIR")
    lines = {"conditions": lambda: conditions(a.eval), "step": lambda: triples(a.eval, STEP_CONDITIONS, True),
             "readme": lambda: triples(a.eval, README_CONDITIONS, False),
             "readme-rotations": lambda: readme_rotations(a.eval),
             "previous": lambda: previous(a.eval, a.previous), "rotations": lambda: rotations(a.eval),
             "per-model": lambda: per_model(a.eval)}[a.table]()
    print("\n".join(lines))


if __name__ == "__main__":
    main()
