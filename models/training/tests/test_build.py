"""build.py: recipes are checked against train.py's arguments, a missing data cache stops a build with the command
that builds it, a build run again resumes where it stopped and refuses to skip a job whose recipe or inputs changed,
and the ga recipe's smoke runs end to end to an ONNX file that answers."""

import hashlib
import os
import subprocess
import sys

import pytest
import torch

import brep_parts
import build
import data
import server_patches
import synth
import train

HERE = os.path.dirname(os.path.abspath(__file__))
TRAINING = os.path.dirname(HERE)

MINIMAL = """
arch = "ga"
[[stage]]
name = "a"
steps = 10
[export]
output = "models/ga.onnx"
"""


def write(tmp_path, text, name="r.toml"):
    p = tmp_path / name
    p.write_text(text)
    return str(p)


def recipe(tmp_path, text):
    return build.Recipe(write(tmp_path, text))


@pytest.mark.parametrize("text, message", [
    (MINIMAL.replace('steps = 10', 'steps = 10\nstepz = 3'), "unknown key 'stepz'"),
    (MINIMAL + "[data]\nnoize = 0.5\n", "unknown key 'noize'"),
    (MINIMAL + "[net]\nwide = true\n", "unknown key 'wide'"),
    ("colour = 1\n" + MINIMAL, "unknown key 'colour'"),
    (MINIMAL + "[evaluate]\nsuites = ['clean', 'noisey']\n", "noisey"),
    (MINIMAL.replace('steps = 10', ''), "missing required key 'steps'"),
    (MINIMAL.replace('output = "models/ga.onnx"', 'patch_points = 2048'), "missing required key 'output'"),
    (MINIMAL.split("[export]")[0], "missing required key 'export'"),
    (MINIMAL.replace('arch = "ga"', ''), "missing required key 'arch'"),
    (MINIMAL.replace('steps = 10', 'steps = 10\ntrain_only = "head"'), "'train_only' is one of"),
    (MINIMAL.replace('steps = 10', 'steps = 10\nlr = "fast"'), "'lr' takes float"),
    (MINIMAL.replace('steps = 10', 'steps = 10\ninit = "nowhere"'), "'nowhere' is no earlier stage"),
    (MINIMAL + "[data]\nbrep_weight = 0.7\nsheets_weight = 0.4\n", "add up to more than 1"),
    (MINIMAL.replace("models/ga.onnx", "models/net.onnx"), "ending in ga.onnx"),
    (MINIMAL + "version = '0.5.0'\n", "export.py versions a net"),
    (MINIMAL + '[[stage]]\nname = "b"\nsteps = 5\ncontinue = "a"\n[stage.net]\nmultiscale = true\n',
     "other shape flags"),
    (MINIMAL.replace('steps = 10', 'steps = 10\n[stage.net]\nmultiscale = true')
     + '[[stage]]\nname = "b"\nsteps = 5\ninit = "a"\n', "cannot be narrowed"),
])
def test_recipe_errors_name_what_is_wrong(tmp_path, text, message):
    with pytest.raises(build.BuildError, match=message):
        recipe(tmp_path, text)


def test_the_committed_recipes_are_valid_and_name_only_train_py_arguments():
    names = sorted(f[:-5] for f in os.listdir(build.RECIPES_DIR) if f.endswith(".toml"))
    assert {"ga", "dgcnn", "ga-shipped", "dgcnn-shipped"} <= set(names)
    parser = train.argument_parser()
    for name in names:
        r = build.Recipe(build.recipe_path(name))
        b = build.Build(r, "/tmp/never-written")
        for _, kind, argv, *_ in b.jobs():
            if kind == "train":
                parser.parse_args(argv)  # every flag is train.py's
    shipped = build.Recipe(build.recipe_path("ga-shipped"))
    assert shipped.export["version"] == "0.5.0" and shipped.export["stage"] == "ga-ms23ctx"
    assert build.Recipe(build.recipe_path("dgcnn-shipped")).export["version"] == "0.3.0"


def test_a_missing_data_cache_stops_the_build_with_its_command(tmp_path, monkeypatch, capsys):
    path = write(tmp_path, MINIMAL + "[data]\nsynth_weight = 0.1\nbrep_weight = 0.3\nsheets_weight = 0.1\n"
                 "server_patches = 0.5\n")
    monkeypatch.setattr(data, "CACHE_DIR", str(tmp_path / "no-cache"))
    monkeypatch.setattr(synth, "SYNTH_DIR", str(tmp_path / "no-synth"))
    monkeypatch.setattr(brep_parts, "cached_seeds", lambda *args, **kwargs: [])
    monkeypatch.setattr(server_patches, "available", lambda *args, **kwargs: False)
    monkeypatch.setattr(build, "run_script", lambda *args: pytest.fail("no job may run"))
    out = tmp_path / "out"
    assert build.main([path, "--out", str(out)]) == 1
    err = capsys.readouterr().err
    for command in ("python3 models/training/data.py", "python3 models/training/synth.py --n 60",
                    "brep_parts.py --seeds 0:1000", "brep_parts.py --family sheets --seeds 0:300",
                    "cargo build --release"):
        assert command in err
    assert not (out / "checkpoints").exists()


# ----------------------------------------------------------------------------------------- resumption
LINEAGE = """
arch = "ga"
[[stage]]
name = "a"
steps = 10
[[stage]]
name = "b"
continue = "a"
steps = 20
[[stage]]
name = "ab"
average = ["a", "b"]
[[stage]]
name = "c"
init = "ab"
steps = 5
[export]
output = "models/ga.onnx"
"""


class Stub:
    """train.py, average_weights.py and export.py as far as a build sees them: checkpoints with a step, one step
    at a time, resumed from the one there; `crash` = (stage, step) exits 1 there, `stall` = stage exits 0 early."""

    def __init__(self, crash=None, stall=None):
        self.crash, self.stall, self.calls = crash, stall, []

    def __call__(self, kind, argv):
        if kind == "train":
            a = train.argument_parser().parse_args(argv)
            path = os.path.join(a.run_dir, "checkpoints", f"{a.name}.pt")
            step = torch.load(path)["step"] if os.path.exists(path) else 0
            self.calls.append((a.name, step))
            stop = min(a.steps, a.stop_at or a.steps)
            while step < stop:
                step += 1
                torch.save({"step": step}, path)
                if (a.name, step) == self.crash:
                    return 1
                if a.name == self.stall and step == stop - 1:
                    return 0
            return 0
        if kind == "average":
            self.calls.append((argv[argv.index("--out") + 1].split("/")[-1][:-3], None))
            torch.save({"step": 0}, argv[argv.index("--out") + 1])
            return 0
        self.calls.append((kind, None))
        out = argv[argv.index("--out-dir") + 1]
        with open(os.path.join(out, "ga.onnx"), "w") as fh:
            fh.write("onnx")
        return 0


def run(tmp_path, text, stub):
    b = build.Build(recipe(tmp_path, text), str(tmp_path / "out"), runner=stub, binary="/nonexistent")
    b.load_state()
    return b.run_jobs()


def test_a_build_run_again_resumes_the_stage_it_stopped_in_and_skips_finished_ones(tmp_path):
    with pytest.raises(build.BuildError, match="b: train.py exited with status 1"):
        run(tmp_path, LINEAGE, Stub(crash=("b", 15)))
    again = Stub()
    assert run(tmp_path, LINEAGE, again) == [False, True, True, True, True]
    assert again.calls == [("b", 15), ("ab", None), ("c", 0), ("export", None)]
    assert torch.load(tmp_path / "out" / "checkpoints" / "b.pt")["step"] == 20
    assert torch.load(tmp_path / "out" / "checkpoints" / "a.pt")["step"] == 10  # b went on from a copy
    done = Stub()
    assert run(tmp_path, LINEAGE, done) == [False] * 5 and done.calls == []


def test_a_stage_that_ends_early_is_not_done(tmp_path):
    with pytest.raises(build.BuildError, match="a: stopped at step 9 of 10"):
        run(tmp_path, LINEAGE, Stub(stall="a"))
    again = Stub()
    run(tmp_path, LINEAGE, again)
    assert again.calls[0] == ("a", 9)


def test_a_finished_stage_whose_recipe_changed_is_an_error(tmp_path):
    run(tmp_path, LINEAGE, Stub())
    changed = LINEAGE.replace("steps = 5", "steps = 5\nlr = 5e-4")
    with pytest.raises(build.BuildError, match="c: finished with other arguments"):
        run(tmp_path, changed, Stub())


def test_a_finished_job_whose_input_was_rebuilt_is_an_error(tmp_path):
    run(tmp_path, LINEAGE, Stub())
    os.remove(tmp_path / "out" / "checkpoints" / "b.pt")
    stub = Stub()
    with pytest.raises(build.BuildError, match="ab: finished from other versions"):
        run(tmp_path, LINEAGE, stub)
    assert stub.calls == [("b", 10)]  # b again from a copy of a's checkpoint


def test_the_build_directory_is_never_the_shipped_one(tmp_path):
    r = recipe(tmp_path, MINIMAL)
    for out in (build.MODELS_DIR, train.CKPT_DIR, os.path.join(train.CKPT_DIR, "x")):
        with pytest.raises(build.BuildError, match="a build directory of its own"):
            build.Build(r, out)


# ----------------------------------------------------------------------------------------- the smoke
def digest(path):
    with open(path, "rb") as fh:
        return hashlib.sha256(fh.read()).hexdigest()


def test_the_ga_smoke_builds_an_onnx_file_that_answers(tmp_path):
    shipped = [os.path.join(build.MODELS_DIR, f) for f in ("ga.onnx", "dgcnn.onnx")]
    shipped += [os.path.join(train.CKPT_DIR, f) for f in sorted(os.listdir(train.CKPT_DIR))]
    before = {p: digest(p) for p in shipped if os.path.exists(p)}
    out = tmp_path / "smoke"
    cmd = [sys.executable, os.path.join(TRAINING, "build.py"), "ga", "--smoke", "--out", str(out)]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    run1 = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert run1.returncode == 0, run1.stdout[-3000:] + run1.stderr[-3000:]
    how = "geoattn predict" if os.access(build.BINARY, os.X_OK) else "onnxruntime"
    assert f"answers through {how}" in run1.stdout
    assert (out / "models" / "ga.onnx").exists()
    assert torch.load(out / "checkpoints" / "ga-scratch.pt", weights_only=False)["step"] == build.SMOKE_STEPS
    run2 = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert run2.returncode == 0, run2.stderr[-3000:]
    assert "ga-scratch: done, skipped" in run2.stdout and "export: done, skipped" in run2.stdout
    assert {p: digest(p) for p in before} == before  # the shipped files and checkpoints are untouched


# ----------------------------------------------------------------------------------------- the GPU lease
def test_the_lease_command_runs_on_cpu_for_two_steps(tmp_path):
    """build.py --print-lease's command as printed, on the CPU for 2 steps (--trial-steps) on a small pack holding
    every group, with no release binary (as on the lent machine)."""
    import gpu_pack
    clouds = [build.thinned(data.load_cloud(m), 2048, i) for i, m in enumerate(data.TRAIN_IDS[:2])]
    pack = tmp_path / "pack.npz"
    gpu_pack.write(str(pack), {g: clouds for g in gpu_pack.GROUPS})
    printed = subprocess.run([sys.executable, os.path.join(TRAINING, "build.py"), "ga", "--print-lease",
                              "--pack", str(pack)], capture_output=True, text=True, timeout=60)
    assert printed.returncode == 0, printed.stderr
    cmd = printed.stdout.splitlines()[0]
    assert "--device cuda" in cmd and f"--pack {pack}" in cmd and "--max-minutes" in cmd and "$OUT/build" in cmd
    cmd = cmd.replace("--device cuda", "--device cpu --trial-steps 2").replace("--threads 4", "--threads 2")
    out = tmp_path / "out"
    out.mkdir()
    env = dict(os.environ, OUT=str(out), GEOATTN_BINARY="/nonexistent", OMP_NUM_THREADS="2", CUDA_VISIBLE_DEVICES="")
    run = subprocess.run(["bash", "-c", cmd], cwd=build.REPO, capture_output=True, text=True, env=env, timeout=600)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    assert "server_patches left out" in run.stdout and "answers through onnxruntime" in run.stdout
    assert torch.load(out / "build" / "checkpoints" / "ga-scratch.pt", weights_only=False)["step"] == 2
    assert (out / "build.log").read_text() == run.stdout
