"""The candidate comparison covers every result file that ships, reads them by evaluate.py's names, and signs
each change so that + is better."""
import glob
import os
import re

import candidate


def test_every_shipped_result_is_a_suite():
    shipped = {os.path.basename(p)[:-5] for p in glob.glob(os.path.join(candidate.SHIPPED_EVAL, "results*.json"))}
    covered = {candidate.stem(*candidate.SUITES[s]) for s in candidate.SUITES}
    # results_d4bfe2b is an older build's binary, results_*_rot<N> the same suites served as a rotation ensemble
    plain = {s for s in shipped if s != "results_d4bfe2b" and not re.search(r"_rot\d+$", s)}
    assert plain == covered


def test_change_is_signed_by_direction():
    shipped = {"ga-normals": {"ang_loss": 0.02, "ang_loss_sharp": 0.2}, "ga-sharp": {"balanced_accuracy": 0.9}}
    better = {"ga-normals": {"ang_loss": 0.01, "ang_loss_sharp": 0.2}, "ga-sharp": {"balanced_accuracy": 0.95}}
    rows = candidate.compare_rows("clean", ["ga"], shipped, better)
    assert len(rows) == 3  # figures absent from either file are left out
    assert rows[0].endswith("| +0.0100 |") and rows[2].endswith("| +0.0500 |")
    assert candidate.compare_rows("clean", ["ga"], better, shipped)[0].endswith("| -0.0100 |")
