"""The table of shipped evaluations is the set of result files that ship, and evaluate_all.sh's jobs are all of it
but the clean --embed run, longest first."""
import glob
import json
import os

import eval_suites


def test_every_shipped_result_file_is_an_evaluation_and_every_evaluation_ships():
    shipped = {os.path.basename(p)[:-5] for p in glob.glob(os.path.join(eval_suites.EVAL_DIR, "results*.json"))}
    shipped.discard("results_d4bfe2b")  # an older build's binary, kept for the history
    assert shipped == {stem for _, stem in eval_suites.evaluations()}


def test_the_stems_are_evaluate_pys():
    # evaluate.py writes results[_<set>][_<condition>][_rot<N>] (the clean condition and abc-val set unnamed)
    assert eval_suites.arguments("clean") == ("", "results")
    assert eval_suites.arguments("step-test-noisy", 8) == (
        "--set step-test --condition noisy --models ga dgcnn --rotations 8", "results_step-test_noisy_rot8")
    assert eval_suites.arguments("sheets-val") == ("--set sheets-val", "results_sheets-val")


def test_jobs_are_the_rest_longest_first(tmp_path):
    walls = {"results_noisy": 30.0, "results_scan": 500.0, "results_dense_rot8": 90.0}
    for stem, wall in walls.items():
        (tmp_path / f"{stem}.json").write_text(json.dumps({"wall_s": wall}))
    jobs = eval_suites.jobs(str(tmp_path))
    assert len(jobs) == len(eval_suites.evaluations()) - 1 and "" not in jobs
    # files with no recorded time first (their cost is unknown), then by wall time, longest first
    known = [j for j in jobs if j in ("--condition noisy", "--condition scan",
                                      "--condition dense --models ga dgcnn --rotations 8")]
    assert known == ["--condition scan", "--condition dense --models ga dgcnn --rotations 8", "--condition noisy"]
    assert jobs.index("--condition scan") == len(jobs) - 3
