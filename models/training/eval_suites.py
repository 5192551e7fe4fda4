#!/usr/bin/env python3
"""Every evaluation the model card and the README quote, as evaluate.py arguments: one table for candidate.py's
suites and for evaluate_all.sh's jobs, so that a new suite is run by both.

    python3 models/training/eval_suites.py --jobs    # evaluate_all.sh's jobs past the clean --embed run, longest first
"""
from __future__ import annotations

import argparse
import json
import os

HERE = os.path.dirname(os.path.abspath(__file__))
EVAL_DIR = os.path.join(os.path.dirname(HERE), "eval")

# suite name -> (evaluate.py --set, --condition)
SUITES = {
    "clean": ("abc-val", "clean"), "noisy": ("abc-val", "noisy"), "scan": ("abc-val", "scan"),
    "dense": ("abc-val", "dense"), "strays": ("abc-val", "strays"), "uneven": ("abc-val", "uneven"),
    "synth-test": ("synth-test", "clean"), "fandisk": ("fandisk", "clean"), "sheets-val": ("sheets-val", "clean"),
    "step-test": ("step-test", "clean"), "step-test-noisy": ("step-test", "noisy"),
    "step-test-scan": ("step-test", "scan"), "step-test-dense": ("step-test", "dense"),
}
# The suites the card also reports served as a rotation ensemble (the learned models only), and its sizes.
ROTATED = ("clean", "noisy", "scan", "dense", "step-test", "step-test-noisy", "step-test-scan")
ROTATIONS = (4, 8)


def stem(set_name, condition, rotations=1):
    """evaluate.py's output file stem for a set, condition and rotation count."""
    base = "results" if set_name == "abc-val" else f"results_{set_name}"
    base = base if condition == "clean" else f"{base}_{condition}"
    return base if rotations == 1 else f"{base}_rot{rotations}"


def arguments(suite, rotations=1):
    """evaluate.py's arguments for a suite (defaults left out), and its output stem."""
    set_name, condition = SUITES[suite]
    args = ([] if set_name == "abc-val" else ["--set", set_name]) + ([] if condition == "clean" else
                                                                    ["--condition", condition])
    if rotations != 1:
        args += ["--models", "ga", "dgcnn", "--rotations", str(rotations)]
    return " ".join(args), stem(set_name, condition, rotations)


def evaluations():
    """(arguments, stem) of every shipped evaluation, the clean suite's first (it is the --embed run)."""
    out = [arguments(s) for s in SUITES]
    out += [arguments(s, r) for s in ROTATED for r in ROTATIONS]
    return out


def wall_seconds(stem_, eval_dir=EVAL_DIR):
    """The wall time the shipped result file recorded (infinite where there is none: run it early)."""
    try:
        with open(os.path.join(eval_dir, f"{stem_}.json")) as fh:
            return float(json.load(fh).get("wall_s", float("inf")))
    except FileNotFoundError:
        return float("inf")


def jobs(eval_dir=EVAL_DIR):
    """Every evaluation but the clean suite's, longest first by the shipped files' wall times: two queues that
    take them in this order end together."""
    rest = evaluations()[1:]
    return [args for args, s in sorted(rest, key=lambda e: -wall_seconds(e[1], eval_dir))]


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--jobs", action="store_true", help="print evaluate_all.sh's jobs, one per line")
    a = ap.parse_args(argv)
    if not a.jobs:
        ap.error("nothing to do: --jobs")
    print("\n".join(jobs()))


if __name__ == "__main__":
    main()
