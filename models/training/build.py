#!/usr/bin/env python3
"""One network built end to end from a recipe (models/recipes/*.toml): the data check, the stages through train.py,
the weight means, the export, and the evaluation through the release binary with the card's tables.

    python3 models/training/build.py ga                    # models/recipes/ga.toml -> models/build/ga/
    python3 models/training/build.py ga --smoke            # every stage a few steps on a tiny data set (CI)
    python3 models/training/build.py ga-shipped --dry-run  # the data check and the plan, as train.py commands
    python3 models/training/build.py RECIPE [--device cpu|cuda] [--threads N] [--out DIR]
    python3 models/training/build.py ga --pack gpu/pack.npz   # every stage on a gpu_pack.py file, not the caches
    python3 models/training/build.py ga --print-lease         # the device command of a GPU build of the recipe

A build run again with the same command skips the jobs it finished and resumes the stage it was in from that
stage's last checkpoint (train.py resumes from DIR/checkpoints/<stage>.pt). A finished job whose recipe arguments or
inputs changed since is an error, not rebuilt: its outputs took hours, and removing them is the caller's decision.
Each job runs in a forked child of this process, so the imports are paid once; the command each train stage runs is
exactly `python3 models/training/train.py ARGS` with the ARGS `--dry-run` prints.
"""
from __future__ import annotations

import argparse
import fcntl
import json
import os
import shlex
import shutil
import signal
import sys
import tempfile
import time
import tomllib
import traceback
import types

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import average_weights  # noqa: E402
import data  # noqa: E402
import eval_suites  # noqa: E402
import evaluate  # noqa: E402
import export  # noqa: E402
import server_patches  # noqa: E402
import train  # noqa: E402
from nets import SHAPE_FLAGS, saved_flags  # noqa: E402

MODELS_DIR = os.path.dirname(HERE)
REPO = os.path.dirname(MODELS_DIR)
RECIPES_DIR = os.path.join(MODELS_DIR, "recipes")
BUILD_DIR = os.path.join(MODELS_DIR, "build")  # git-ignored: checkpoints there hold optimizer state
SHIPPED_EVAL = os.path.join(MODELS_DIR, "eval")
BINARY = server_patches.BINARY  # target/release/geoattn, or $GEOATTN_BINARY
STATE_FILE = "build-state.json"

# --smoke: each train stage runs SMOKE_STEPS steps on from where it starts, SMOKE_BATCH patches of SMOKE_P points
# (above the 64 neighbours of the multi-scale inputs), on a pack of SMOKE_ABC ABC training clouds, one validation
# cloud and one B-rep part, each thinned to SMOKE_POINTS points.
SMOKE_STEPS = 3
SMOKE_BATCH = 2
SMOKE_P = 128
SMOKE_POINTS = 4096
SMOKE_ABC = 2


class BuildError(Exception):
    pass


# ----------------------------------------------------------------------------------------- the recipe's schema
# Every recipe key of a stage is a train.py argument of the same name (dashes as underscores), checked against
# train.py's own parser, so a recipe can only say what train.py can do.
TRAIN_ARGS = {a.dest: a for a in train.argument_parser()._actions}
_data_parser = argparse.ArgumentParser(add_help=False)
train.add_data_arguments(_data_parser)
DATA_KEYS = tuple(a.dest for a in _data_parser._actions if a.dest not in ("P", "pack"))
NET_KEYS = SHAPE_FLAGS
STAGE_KEYS = ("steps", "stop_at", "batch", "P", "lr", "seed", "train_only", "attention_weight", "attention_lr_scale",
              "teacher", "teacher_weight", "precision", "val_every", "ckpt_every", "snap_every")
assert all(k in TRAIN_ARGS for k in DATA_KEYS + NET_KEYS + STAGE_KEYS)

SHARES = ("synth_weight", "brep_weight", "sheets_weight", "dense", "noise", "sparse", "scan", "uneven", "outliers",
          "server_patches")  # fractions of the patches
GROUPS = ("synth_weight", "brep_weight", "sheets_weight", "dense")  # the ABC clouds take the rest of the patches
TOP_KEYS = {"arch": True, "data": False, "net": False, "stage": True, "export": True, "evaluate": False}
TRAIN_STAGE_KEYS = {"name": True, "steps": True, "init": False, "continue": False, "data": False, "net": False,
                    **{k: False for k in STAGE_KEYS if k != "steps"}}
AVERAGE_STAGE_KEYS = {"name": True, "average": True, "widen": False}
EXPORT_KEYS = {"output": True, "stage": False, "patch_points": False, "version": False, "contract": False}
EVALUATE_KEYS = {"suites": False}


def check_keys(where, table, schema):
    if not isinstance(table, dict):
        raise BuildError(f"{where}: a table expected, not {type(table).__name__}")
    for k in table:
        if k not in schema:
            raise BuildError(f"{where}: unknown key '{k}' (known: {', '.join(sorted(schema))})")
    for k, required in schema.items():
        if required and k not in table:
            raise BuildError(f"{where}: missing required key '{k}'")


def check_value(where, key, value):
    """A recipe value against the type and choices of train.py's argument `key`."""
    act = TRAIN_ARGS[key]
    if isinstance(act, argparse._StoreTrueAction):
        ok = isinstance(value, bool)
    elif isinstance(act, argparse._AppendAction):
        ok = isinstance(value, list) and all(isinstance(v, str) for v in value)
    elif act.type is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif act.type is float:
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
    else:
        ok = isinstance(value, str)
    if not ok:
        kind = ("true/false" if isinstance(act, argparse._StoreTrueAction) else "a list of strings"
                if isinstance(act, argparse._AppendAction) else getattr(act.type, "__name__", "str"))
        raise BuildError(f"{where}: '{key}' takes {kind}, not {value!r}")
    if act.choices and value not in act.choices:
        raise BuildError(f"{where}: '{key}' is one of {', '.join(map(str, act.choices))}, not {value!r}")


def flag(key):
    return TRAIN_ARGS[key].option_strings[0]


def recipe_path(name_or_path):
    """A recipe named by path, or by name in models/recipes/."""
    if os.path.exists(name_or_path):
        return os.path.abspath(name_or_path)
    p = os.path.join(RECIPES_DIR, f"{name_or_path}.toml")
    if os.path.exists(p):
        return p
    known = sorted(f[:-5] for f in os.listdir(RECIPES_DIR) if f.endswith(".toml")) if os.path.isdir(RECIPES_DIR) else []
    raise BuildError(f"no recipe {name_or_path} (a path, or one of {', '.join(known) or 'none'} in {RECIPES_DIR})")


def file_ref(ref):
    """A weights file named relative to the repository (or absolute), or None where there is none."""
    p = ref if os.path.isabs(ref) else os.path.join(REPO, ref)
    return p if os.path.isfile(p) else None


def file_flags(path):
    import torch
    return saved_flags(torch.load(path, map_location="cpu", weights_only=False))


class Recipe:
    """A parsed and checked recipe: its arch, its stages in order (dicts: kind, name, and per kind the rest), the
    export and the evaluation."""

    def __init__(self, path):
        self.path = path
        self.name = os.path.splitext(os.path.basename(path))[0]
        try:
            with open(path, "rb") as fh:
                r = tomllib.load(fh)
        except tomllib.TOMLDecodeError as e:
            raise BuildError(f"{path}: {e}") from None
        check_keys(path, r, TOP_KEYS)
        if r["arch"] not in ("ga", "dgcnn"):
            raise BuildError(f"{path}: 'arch' is ga or dgcnn, not {r['arch']!r}")
        self.arch = r["arch"]
        self.data = self.table(f"{path} [data]", r.get("data", {}), DATA_KEYS)
        self.net = self.table(f"{path} [net]", r.get("net", {}), NET_KEYS)
        if not isinstance(r["stage"], list) or not r["stage"]:
            raise BuildError(f"{path}: 'stage' must be a non-empty array of tables ([[stage]])")
        self.stages = []
        for i, s in enumerate(r["stage"]):
            self.stages.append(self.parse_stage(f"{path} stage[{i}]", s))
        self.by_name = {s["name"]: s for s in self.stages}
        self.export = self.parse_export(f"{path} [export]", r["export"])
        ev = r.get("evaluate", {})
        check_keys(f"{path} [evaluate]", ev, EVALUATE_KEYS)
        self.suites = ev.get("suites", list(eval_suites.SUITES))
        unknown = [s for s in self.suites if s not in eval_suites.SUITES] if isinstance(self.suites, list) else [
            self.suites]
        if unknown:
            raise BuildError(f"{path} [evaluate]: unknown suite(s) {unknown} (known: {', '.join(eval_suites.SUITES)})")

    @staticmethod
    def table(where, t, keys):
        check_keys(where, t, {k: False for k in keys})
        for k, v in t.items():
            check_value(where, k, v)
            if k in SHARES and not 0 <= v <= 1 or k in ("noise_max", "band_weight") and v < 0:
                raise BuildError(f"{where}: '{k}' {v} out of range ({'0..1' if k in SHARES else '>= 0'})")
        return dict(t)

    def ref(self, where, ref):
        """('stage', name) for an earlier stage, ('file', path) for a weights file."""
        if not isinstance(ref, str):
            raise BuildError(f"{where}: a stage name or a weights file expected, not {ref!r}")
        if any(s["name"] == ref for s in self.stages):
            return ("stage", ref)
        path = file_ref(ref)
        if path is None:
            raise BuildError(f"{where}: '{ref}' is no earlier stage of the recipe and no file")
        return ("file", path)

    def flags_of(self, ref):
        kind, x = ref
        return self.by_name_so_far[x]["flags"] if kind == "stage" else file_flags(x)

    def parse_stage(self, where, s):
        if not isinstance(s, dict):
            raise BuildError(f"{where}: a table expected")
        name = s.get("name")
        where = f"{where} '{name}'" if name else where
        if "average" in s:
            check_keys(where, s, AVERAGE_STAGE_KEYS)
        else:
            check_keys(where, s, TRAIN_STAGE_KEYS)
        if not isinstance(name, str) or not name or any(c not in "abcdefghijklmnopqrstuvwxyz"
                                                         "ABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789._-" for c in name):
            raise BuildError(f"{where}: 'name' must be a file name of letters, digits, '.', '_', '-'")
        if any(x["name"] == name for x in self.stages) or name == "export":
            raise BuildError(f"{where}: a second stage named '{name}'" if name != "export"
                             else f"{where}: 'export' names the export job, not a stage")
        self.by_name_so_far = {x["name"]: x for x in self.stages}
        if "average" in s:
            if not isinstance(s["average"], list) or len(s["average"]) < 2:
                raise BuildError(f"{where}: 'average' takes a list of at least two stages or weight files")
            if not isinstance(s.get("widen", False), bool):
                raise BuildError(f"{where}: 'widen' takes true/false")
            inputs = [self.ref(where, x) for x in s["average"]]
            shapes = [self.flags_of(r) for r in inputs]
            if not s.get("widen", False) and any(f != shapes[-1] for f in shapes):
                raise BuildError(f"{where}: the averaged nets differ in shape ({shapes}); 'widen = true' pads the "
                                 "narrower ones to the last one's inputs (average_weights.py --widen)")
            return {"kind": "average", "name": name, "inputs": inputs, "widen": s.get("widen", False),
                    "flags": self.flags_of(inputs[-1])}
        data_ = {**self.data, **self.table(f"{where} data", s.get("data", {}), DATA_KEYS)}
        if sum(data_.get(k, 0.0) for k in GROUPS) > 1:
            raise BuildError(f"{where}: the shares of {', '.join(GROUPS)} add up to more than 1")
        net = {**self.net, **self.table(f"{where} net", s.get("net", {}), NET_KEYS)}
        flags = {f: bool(net.get(f, False)) for f in NET_KEYS}
        args = {k: s[k] for k in STAGE_KEYS if k in s}
        for k, v in args.items():
            check_value(where, k, v)
        if args.get("stop_at") is not None and not 0 < args["stop_at"] <= args["steps"]:
            raise BuildError(f"{where}: 'stop_at' must lie in 1..steps")
        if args["steps"] < 1:
            raise BuildError(f"{where}: 'steps' must be at least 1")
        if "init" in s and "continue" in s:
            raise BuildError(f"{where}: 'init' starts a new run from weights, 'continue' resumes an earlier stage's "
                             "run: one of them")
        init = self.ref(f"{where} init", s["init"]) if "init" in s else None
        if init:
            narrower = [f for f, on in self.flags_of(init).items() if on and not flags[f]]
            if narrower:  # train.py's own refusal, found before any stage runs
                raise BuildError(f"{where}: init '{s['init']}' is a net with {', '.join(narrower)}, this stage's "
                                 "net is not (a net cannot be narrowed)")
        cont = s.get("continue")
        if cont is not None:
            prev = self.by_name_so_far.get(cont)
            if prev is None or prev["kind"] != "train":
                raise BuildError(f"{where}: 'continue' names an earlier train stage, not {cont!r}")
            if prev["flags"] != flags:
                raise BuildError(f"{where}: continues '{cont}', whose net has other shape flags ({prev['flags']})")
        teachers = []
        for t in args.pop("teacher", []):
            arch, _, ref = t.partition("=")
            if arch not in ("ga", "dgcnn") or not ref:
                raise BuildError(f"{where}: 'teacher' entries take ARCH=STAGE-OR-FILE, ARCH ga or dgcnn, not {t!r}")
            r = self.ref(f"{where} teacher", ref)
            if r[0] == "stage" and arch != self.arch:
                raise BuildError(f"{where}: teacher {t!r}: the recipe's stages are {self.arch} nets")
            teachers.append((arch, r))
        if (args.get("attention_weight") or args.get("attention_lr_scale", 1.0) != 1.0) and (
                self.arch != "ga" or args.get("train_only", "all") != "all"):
            raise BuildError(f"{where}: attention_weight / attention_lr_scale train GA's layer-1 attention: "
                             "arch ga, the whole net")
        return {"kind": "train", "name": name, "args": args, "data": data_, "flags": flags, "init": init,
                "continue": cont, "teachers": teachers}

    def parse_export(self, where, e):
        check_keys(where, e, EXPORT_KEYS)
        stage = e.get("stage", self.stages[-1]["name"])
        if stage not in self.by_name:
            raise BuildError(f"{where}: 'stage' names no stage of the recipe: {stage!r}")
        out = e["output"]
        if (not isinstance(out, str) or os.path.isabs(out) or ".." in out.split("/")
                or os.path.basename(out) != f"{self.arch}.onnx"):
            raise BuildError(f"{where}: 'output' is a path inside the build directory ending in {self.arch}.onnx "
                             f"(the server serves a model by its file name), not {out!r}")
        patch_points = e.get("patch_points", export.SERVED_PATCH_POINTS)
        if not isinstance(patch_points, int) or isinstance(patch_points, bool) or patch_points < 64:
            raise BuildError(f"{where}: 'patch_points' takes an integer of at least 64")
        contract = e.get("contract", "features")
        if contract not in export.CONTRACTS:
            raise BuildError(f"{where}: 'contract' is one of {', '.join(export.CONTRACTS)}")
        version = e.get("version")
        flags = self.by_name[stage]["flags"]
        shape = export.version(types.SimpleNamespace(run=stage, **flags), 0).split("+")[0]
        if version is not None and version != shape:
            raise BuildError(f"{where}: 'version' {version!r}, but export.py versions a net of stage '{stage}' "
                             f"({', '.join(f for f, on in flags.items() if on) or 'single-scale'}) {shape}")
        return {"stage": stage, "output": out, "patch_points": patch_points, "contract": contract, "version": shape}


# ----------------------------------------------------------------------------------------- running jobs
def _die_with_parent():
    """Linux: this process gets SIGTERM when its parent dies, so a killed build leaves no training behind."""
    try:
        import ctypes
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def in_child(fn, argv):
    """fn(argv) in a forked child (a script's main), waited for; its exit status. SIGTERM and SIGINT to this process
    reach the child too, and this process waits for it before it goes."""
    sys.stdout.flush(); sys.stderr.flush()
    pid = os.fork()
    if pid == 0:
        code = 1
        try:
            signal.signal(signal.SIGTERM, signal.SIG_DFL)
            _die_with_parent()
            fn(argv)
            code = 0
        except SystemExit as e:
            if isinstance(e.code, int) or e.code is None:
                code = e.code or 0
            else:
                print(e.code, file=sys.stderr)
        except KeyboardInterrupt:
            code = 130
        except BaseException:
            traceback.print_exc()
        finally:
            sys.stdout.flush(); sys.stderr.flush()
            os._exit(code)

    def forward(signum, _frame):
        try:
            os.kill(pid, signum)
        except ProcessLookupError:
            pass
    old = signal.signal(signal.SIGTERM, forward)
    try:
        while True:
            try:
                _, status = os.waitpid(pid, 0)
                break
            except KeyboardInterrupt:  # the child got the same SIGINT: let it end, then stop
                forward(signal.SIGINT, None)
                os.waitpid(pid, 0)
                raise
    finally:
        signal.signal(signal.SIGTERM, old)
    return os.waitstatus_to_exitcode(status)


MAINS = {"train": train.main, "average": average_weights.main, "export": export.main, "evaluate": evaluate.main}
SCRIPTS = {"train": "train.py", "average": "average_weights.py", "export": "export.py", "evaluate": "evaluate.py"}


def run_script(kind, argv):
    """models/training/<SCRIPTS[kind]> ARGV, in a forked child; its exit status."""
    return in_child(MAINS[kind], argv)


def checkpoint_step(path):
    import torch
    return int(torch.load(path, map_location="cpu", weights_only=False)["step"])


def stamp(path):
    """What identifies a file's version: its size and modification time."""
    st = os.stat(path)
    return [st.st_size, st.st_mtime_ns]


def command(kind, argv):
    return shlex.join(["python3", f"models/training/{SCRIPTS[kind]}", *argv])


class Build:
    """The jobs of one recipe in one build directory, run in order, each skipped where the state file says it is
    done with the same arguments and inputs. `runner(kind, argv) -> exit status` runs a script (tests stub it)."""

    def __init__(self, recipe, out, smoke=False, device="cpu", threads=1, runner=None, binary=BINARY, pack=None,
                 trial_steps=None, max_minutes=None):
        self.recipe, self.out, self.smoke = recipe, os.path.abspath(out), smoke
        # --smoke and --trial-steps: each train stage that many steps from where it starts, then the smoke's check
        self.trial_steps = SMOKE_STEPS if smoke else trial_steps
        self.deadline = time.time() + 60 * max_minutes if max_minutes else None
        self.device, self.threads, self.runner, self.binary = device, threads, runner or run_script, binary
        refuse = {os.path.realpath(p) for p in (REPO, MODELS_DIR, train.CKPT_DIR, HERE)}
        if os.path.realpath(self.out) in refuse or os.path.realpath(self.out).startswith(
                os.path.realpath(train.CKPT_DIR) + os.sep):
            raise BuildError(f"--out {out}: a build directory of its own, not {self.out} (it would overwrite the "
                             "shipped files or checkpoints)")
        self.pack = os.path.join(self.out, "smoke-pack.npz") if smoke else pack and os.path.abspath(pack)
        self.server = os.access(binary, os.X_OK)
        self.state_path = os.path.join(self.out, STATE_FILE)
        self.state = {}
        self.smoke_end = {}

    # paths
    def ckpt(self, name):
        return os.path.join(self.out, "checkpoints", f"{name}.pt")

    def history(self, name):
        return os.path.join(self.out, "runs", f"{name}-history.csv")

    def resolve(self, ref):
        kind, x = ref
        return self.ckpt(x) if kind == "stage" else x

    @property
    def onnx(self):
        return os.path.join(self.out, self.recipe.export["output"])

    @property
    def eval_dir(self):
        return os.path.join(self.out, "eval")

    def portable(self, argv):
        """argv with the build directory written as $BUILD: what the state file compares."""
        return [a.replace(self.out, "$BUILD") for a in argv]

    # the plan
    def train_argv(self, s):
        """train.py's arguments for train stage `s`, but --threads and --device (how, not what, it trains)."""
        args, data_ = dict(s["args"]), dict(s["data"])
        if self.trial_steps:
            n = self.trial_steps
            start = self.smoke_end[s["continue"]] if s["continue"] else 0
            self.smoke_end[s["name"]] = start + n
            # the smoke's batch and patch size: a trial checks the command's path, not the training's cost
            args.update(steps=start + n, val_every=n, ckpt_every=2, snap_every=n,
                        batch=min(args.get("batch", 8), SMOKE_BATCH), P=SMOKE_P)
            args.pop("stop_at", None)
        if self.smoke:
            for k in smoke_dropped(self):
                data_.pop(k, None)
        if self.pack and data_.get("server_patches") and not self.server:
            data_.pop("server_patches")
        argv = ["--arch", self.recipe.arch, "--name", s["name"], "--run-dir", self.out]
        argv += [flag(f) for f in NET_KEYS if s["flags"][f]]
        for k in DATA_KEYS:
            if k in data_:
                argv += [flag(k), repr(float(data_[k]))]
        for k in STAGE_KEYS:
            if k in args:
                argv += [flag(k), str(args[k])]
        if s["init"]:
            argv += ["--init-from", self.resolve(s["init"])]
        for arch, ref in s["teachers"]:
            argv += ["--teacher", f"{arch}={self.resolve(ref)}"]
        if self.pack:
            argv += ["--pack", self.pack]
        return argv

    def target_step(self, s):
        if self.trial_steps:
            return self.smoke_end[s["name"]]
        return s["args"].get("stop_at") or s["args"]["steps"]

    def jobs(self):
        """[(name, kind, argv, inputs, outputs, stage)] in order; `inputs` are files whose versions a finished job
        records."""
        self.smoke_end = {}
        out = []
        for s in self.recipe.stages:
            if s["kind"] == "train":
                argv = self.train_argv(s)
                inputs = ([self.resolve(s["init"])] if s["init"] else []) + [self.resolve(r) for _, r in s["teachers"]]
                if s["continue"]:
                    inputs.append(self.ckpt(s["continue"]))
                out.append((s["name"], "train", argv, inputs, [self.ckpt(s["name"])], s))
            else:
                files = [self.resolve(r) for r in s["inputs"]]
                argv = files + ["--out", self.ckpt(s["name"])] + (["--widen"] if s["widen"] else [])
                out.append((s["name"], "average", argv, files, [self.ckpt(s["name"])], s))
        e = self.recipe.export
        src = self.resolve(("stage", e["stage"]))
        argv = ["--arch", self.recipe.arch, "--out-dir", os.path.dirname(self.onnx), "--metrics", "",
                "--checkpoint", f"{self.recipe.arch}={src}", "--patch-points", str(e["patch_points"]),
                "--contract", e["contract"]]
        out.append(("export", "export", argv, [src], [self.onnx], None))
        return out

    def describe(self):
        lines = []
        for name, kind, argv, _, _, s in self.jobs():
            extra = ["--threads", str(self.threads)] + (["--device", self.device] if kind == "train" else [])
            if kind in ("train", "export"):
                argv = argv + extra
            if kind == "train" and s["continue"]:  # train.py resumes the copy with this stage's arguments
                lines.append(shlex.join(["cp", self.ckpt(s["continue"]), self.ckpt(name)]) + "; "
                             + shlex.join(["cp", self.history(s["continue"]), self.history(name)]))
            lines.append(command(kind, argv))
        return lines

    # state
    def load_state(self):
        if os.path.exists(self.state_path):
            with open(self.state_path) as fh:
                self.state = json.load(fh)

    def save_state(self):
        tmp = self.state_path + ".tmp"
        with open(tmp, "w") as fh:
            json.dump(self.state, fh, indent=1, sort_keys=True)
        os.replace(tmp, self.state_path)

    def finished(self, name, argv, inputs, outputs):
        """Whether job `name` is done with these arguments and inputs; an error where it was done otherwise."""
        rec = self.state.get(name)
        if not rec or not rec.get("done") or not all(os.path.exists(p) for p in outputs):
            return False
        if rec["argv"] != self.portable(argv):
            raise BuildError(f"{name}: finished with other arguments than the recipe's now:\n  then: "
                             f"{' '.join(rec['argv'])}\n  now:  {' '.join(self.portable(argv))}\nrestore the "
                             f"recipe, or remove {outputs[0]} (and the outputs of the jobs after it) to rebuild it")
        changed = [p for p in inputs if rec["inputs"].get(self.portable([p])[0]) != (stamp(p) if os.path.exists(p)
                                                                                     else None)]
        if changed:
            raise BuildError(f"{name}: finished from other versions of {', '.join(changed)}, which were rebuilt "
                             f"since; remove {outputs[0]} (and the outputs of the jobs after it) to rebuild it")
        return True

    def mark_done(self, name, argv, inputs, **extra):
        self.state[name] = {"done": True, "argv": self.portable(argv),
                            "inputs": {self.portable([p])[0]: stamp(p) for p in inputs}, **extra}
        self.save_state()

    def run_job(self, name, kind, argv, inputs, outputs, s):
        if self.finished(name, argv, inputs, outputs):
            print(f"build: {name}: done, skipped", flush=True)
            return False
        extra = ["--threads", str(self.threads)]
        if kind == "train" and self.deadline:
            left = (self.deadline - time.time()) / 60
            if left <= 0:
                raise BuildError(f"{name}: --max-minutes reached before it started; the same build command resumes")
            extra += ["--max-minutes", f"{left:.2f}"]
        for p in outputs:
            os.makedirs(os.path.dirname(p), exist_ok=True)
        if kind == "train":
            ckpt = outputs[0]
            if s["continue"] and not os.path.exists(ckpt):
                shutil.copyfile(self.ckpt(s["continue"]), ckpt + ".tmp")
                if os.path.exists(self.history(s["continue"])):
                    shutil.copyfile(self.history(s["continue"]), self.history(s["name"]))
                os.replace(ckpt + ".tmp", ckpt)
            target = self.target_step(s)
            if os.path.exists(ckpt):
                print(f"build: {name}: resuming at step {checkpoint_step(ckpt)} of {target}", flush=True)
            else:
                print(f"build: {name}: training {target} steps", flush=True)
            code = self.runner("train", argv + extra + ["--device", self.device])
            if code != 0:
                raise BuildError(f"{name}: train.py exited with status {code}; the same build command resumes it "
                                 "from its last checkpoint")
            step = checkpoint_step(ckpt)
            if step < target:
                raise BuildError(f"{name}: stopped at step {step} of {target}; the same build command resumes it")
            self.mark_done(name, argv, inputs, step=step)
            return True
        print(f"build: {name}: {command(kind, argv)}", flush=True)
        code = self.runner(kind, argv + (extra if kind == "export" else []))
        if code != 0 or not all(os.path.exists(p) for p in outputs):
            raise BuildError(f"{name}: {SCRIPTS[kind]} exited with status {code}")
        if kind == "export":
            shutil.rmtree(self.eval_dir, ignore_errors=True)  # the results of an earlier export's file
        self.mark_done(name, argv, inputs)
        return True

    # the whole build
    def check_data(self):
        """What the recipe's train stages and (where it runs) its evaluation read that is not cached: one message
        per missing cache, naming the command that builds it (train.missing_data's)."""
        problems = []
        for s in self.recipe.stages:
            if s["kind"] == "train":
                ns = _data_parser.parse_args([])
                for k, v in s["data"].items():
                    setattr(ns, k, v)
                ns.pack = None if self.smoke else self.pack  # a real build's pack: its groups, not the caches
                problems += [p for p in train.missing_data(ns) if p not in problems]
        if self.server:
            for suite in self.recipe.suites:
                problems += [p for p in missing_eval_data(suite) if p not in problems]
        return problems

    def run_jobs(self):
        """Every job of the plan in order, the finished ones skipped; True for each that ran."""
        return [self.run_job(*job) for job in self.jobs()]

    def run(self):
        os.makedirs(self.out, exist_ok=True)
        with open(os.path.join(self.out, ".build.lock"), "w") as lock:
            try:
                fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                raise BuildError(f"another build is running in {self.out}") from None
            self.load_state()
            if self.smoke:
                if not os.path.exists(self.pack):
                    make_smoke_pack(self.pack)
                for line in smoke_notes(self):
                    print(f"build: smoke: {line}", flush=True)
            else:
                problems = self.check_data()
                if problems:
                    raise BuildError("the recipe's data are not all cached; build them first:\n  "
                                     + "\n  ".join(problems))
                if self.pack and not self.server and any(
                        s["kind"] == "train" and s["data"].get("server_patches") for s in self.recipe.stages):
                    print(f"build: server_patches left out: no release binary {self.binary} (the stages draw "
                          "every patch from the pack)", flush=True)
            shutil.copyfile(self.recipe.path, os.path.join(self.out, "recipe.toml"))
            self.run_jobs()
            check_version(self.onnx, self.recipe.export["version"])
            print(f"build: exported {self.onnx}", flush=True)
            if self.trial_steps:
                smoke_check(self)
            else:
                self.evaluate()

    def evaluate(self):
        if not self.server:
            print(f"build: evaluation skipped: no release binary {self.binary} (cargo build --release); "
                  f"the model is {self.onnx}", flush=True)
            return
        models_dir = os.path.dirname(self.onnx)
        for suite in self.recipe.suites:
            set_name, condition = eval_suites.SUITES[suite]
            stem = eval_suites.stem(set_name, condition)
            if os.path.exists(os.path.join(self.eval_dir, f"{stem}.json")):
                print(f"build: evaluation {suite}: done, skipped", flush=True)
                continue
            argv = ["--binary", self.binary, "--models-dir", models_dir, "--models", self.recipe.arch, "pca",
                    "--threads", str(self.threads),
                    "--set", set_name, "--condition", condition, "--out", self.eval_dir]
            argv += ["--embed"] if suite == "clean" else []
            print(f"build: evaluation {suite}: {command('evaluate', argv)}", flush=True)
            code = self.runner("evaluate", argv)
            if code != 0:
                raise BuildError(f"evaluation {suite}: evaluate.py exited with status {code}; the same build "
                                 "command runs the suites not yet done")
        write_card_tables(self)


def missing_eval_data(suite):
    """The evaluation sets evaluate.py refuses as empty (the others it builds on demand), with the command that
    builds each."""
    set_name, _ = eval_suites.SUITES[suite]
    hint = evaluate.BUILD_HINT[set_name]
    if set_name == "synth-test":
        import synth
        return [] if synth.available("test") else [f"evaluation {suite}: no synthetic test shapes ({hint})"]
    if set_name in ("sheets-val", "step-test"):
        try:
            import brep_parts
        except ImportError as e:  # evaluate.py reads these sets through the CAD kernel's modules
            return [f"evaluation {suite}: {e} (pip install -r models/training/requirements.txt)"]
    if set_name == "sheets-val":
        return ([] if brep_parts.cached_seeds("val", family="sheets")
                else [f"evaluation {suite}: no thin-walled validation parts ({hint})"])
    if set_name == "fandisk":
        d = os.path.join(data.SHARED_DATA, "pcpnet")
        return ([] if os.path.exists(os.path.join(d, "fandisk100k.xyz"))
                else [f"evaluation {suite}: no {hint} in {d}"])
    return []


def check_version(path, version):
    import onnx
    meta = {e.key: e.value for e in onnx.load(path, load_external_data=False).metadata_props}
    got = meta.get("geoattn.version", "")
    if not got.startswith(version + "+"):
        raise BuildError(f"{path}: geoattn.version {got!r}, the recipe's export says {version}")


def write_card_tables(b):
    """The card's tables (card_tables.py) of this build's results, and its figures against the shipped files'."""
    import candidate
    import card_tables
    lines = [f"# {b.recipe.name}: {b.onnx}", "", "## Validation parts (card_tables.py conditions)", ""]
    lines += card_tables.conditions(b.eval_dir)
    lines += ["", "## Held-out STEP parts (card_tables.py step)", ""]
    lines += card_tables.triples(b.eval_dir, card_tables.STEP_CONDITIONS, True)
    lines += ["", f"## Against the shipped {b.recipe.arch} (models/eval; + is better)", "",
              "| suite | arch | figure | shipped | candidate | better by |", "|---|---|---|---|---|---|"]
    for suite in b.recipe.suites:
        stem = eval_suites.stem(*eval_suites.SUITES[suite])
        shipped, built = os.path.join(SHIPPED_EVAL, f"{stem}.json"), os.path.join(b.eval_dir, f"{stem}.json")
        if os.path.exists(shipped) and os.path.exists(built):
            lines += candidate.compare_rows(suite, [b.recipe.arch], candidate.means(shipped), candidate.means(built))
    path = os.path.join(b.out, "card_tables.md")
    with open(path, "w") as fh:
        fh.write("\n".join(lines) + "\n")
    print(f"build: card tables {path}", flush=True)


# ----------------------------------------------------------------------------------------- smoke
def thinned(c, n, seed):
    rng = np.random.default_rng(seed)
    keep = np.sort(rng.choice(len(c["points"]), min(n, len(c["points"])), replace=False))
    return {k: c[k][keep] for k in ("points", "normals", "sharp")}


def smoke_extras():
    """The smoke pack's optional groups (gpu_pack.GROUPS name -> one cloud), from whichever caches are here."""
    out = {}
    import synth
    if synth.available("train"):
        out["synth"] = synth.load_split("train")[0]
    try:
        import brep_pool
        sheets = brep_pool.load_split("train", real=False, family="sheets", max_parts=1)
        if sheets:
            out["sheets"] = sheets[0]
    except ImportError:  # no CAD kernel here
        pass
    dense = os.path.join(data.CACHE_DIR, f"cloud_{data.TRAIN_IDS[0]}_{train.DENSE_POINTS}_{data.SEED}.npz")
    if os.path.exists(dense):
        out["dense"] = data.load_cloud(data.TRAIN_IDS[0], n=train.DENSE_POINTS)
    return out


def make_smoke_pack(path):
    """The smoke's data: a gpu_pack.py file (train.py --pack) of a few ABC clouds, one B-rep part and, where their
    caches are here, one synthetic shape, one thin-walled part and one dense cloud, thinned."""
    import gpu_pack
    abc = [thinned(data.load_cloud(m), SMOKE_POINTS, i) for i, m in enumerate(data.TRAIN_IDS[:SMOKE_ABC])]
    val = [thinned(data.load_cloud(data.VAL_IDS[0]), SMOKE_POINTS, 99)]
    part = None
    try:
        import brep
        import brep_pool
        cached = [m for m in brep_pool.real_ids("train") if os.path.exists(brep.step_cache_path(m))]
        part = brep.load_npz(brep.step_cache_path(cached[0])) if cached else None
    except ImportError:  # no CAD kernel here
        pass
    if part is None:
        print("build: smoke: no labelled STEP part cached: the B-rep group is an ABC cloud", flush=True)
        part = data.load_cloud(data.TRAIN_IDS[SMOKE_ABC])
    groups = {"abc": abc, "val": val, "brep": [thinned(part, SMOKE_POINTS, 7)]}
    groups.update({g: [thinned(c, SMOKE_POINTS, 11)] for g, c in smoke_extras().items()})
    os.makedirs(os.path.dirname(path), exist_ok=True)
    gpu_pack.write(path, groups, 1 << 30)


def smoke_dropped(b):
    """The recipe's data keys whose group the smoke pack has no cloud of (their share goes to the ABC clouds)."""
    import gpu_pack
    if b.pack and os.path.exists(b.pack):
        held = {g for g, n in gpu_pack.counts(b.pack).items() if n}
    else:
        held = {"brep"} | set(smoke_extras())
    keys = {k for s in b.recipe.stages if s["kind"] == "train" for k in train.PACK_GROUPS.values() if s["data"].get(k)}
    return sorted(k for k in keys if next(g for g, f in train.PACK_GROUPS.items() if f == k) not in held)


def smoke_notes(b):
    """What the smoke leaves out of the recipe, said once."""
    import gpu_pack
    held = gpu_pack.counts(b.pack)
    extra = "".join(f", 1 {what}" for g, what in (("synth", "synthetic shape"), ("sheets", "thin-walled part"),
                                                  ("dense", "dense cloud")) if held[g])
    notes = [f"{SMOKE_STEPS} steps a stage, batch {SMOKE_BATCH}, {SMOKE_P}-point patches, on {b.pack} "
             f"({SMOKE_ABC} ABC clouds, 1 validation cloud, 1 B-rep part{extra}, {SMOKE_POINTS} points each)"]
    dropped = smoke_dropped(b)
    if dropped:
        notes.append(f"{', '.join(dropped)}: no such clouds cached here for the smoke pack; their share goes to the "
                     "ABC clouds")
    if not b.server and any(s["kind"] == "train" and s["data"].get("server_patches") for s in b.recipe.stages):
        notes.append(f"server_patches left out: no release binary {b.binary} (cargo build --release)")
    notes.append(f"evaluation suites left out (whole clouds through every suite take minutes each); the exported "
                 f"file is checked {'with geoattn predict' if b.server else 'with onnxruntime (no release binary)'}")
    missing = b.check_data()
    if missing:
        notes.append("a full build of this recipe would stop here first, for: " + "; ".join(missing))
    return notes


def smoke_check(b):
    """The exported file loads and answers: `geoattn predict` on the smoke's validation cloud, or, without the
    binary, onnxruntime on one patch of it; unit normals and probabilities, all finite."""
    import gpu_pack
    val = gpu_pack.load(b.pack)["val"][0] if b.pack else data.load_cloud(data.VAL_IDS[0])
    cloud = val["points"].astype(np.float32)
    if b.server:
        import subprocess
        src, dst = os.path.join(b.out, "smoke-cloud.npy"), os.path.join(b.out, "smoke-predicted.npy")
        np.save(src, cloud)
        cmd = [b.binary, "predict", src, "-o", dst, "--model", b.recipe.arch, "--models-dir",
               os.path.dirname(b.onnx), "--threads", str(b.threads)]
        run = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
        if run.returncode != 0:
            raise BuildError(f"{' '.join(cmd)} failed: {run.stderr.strip()[-2000:]}")
        out = np.load(dst)
        normals, prob, how = out[:, 3:6], out[:, 6], f"geoattn predict ({len(cloud)} points)"
    else:
        import onnxruntime as ort
        so = ort.SessionOptions()
        so.intra_op_num_threads = b.threads
        sess = ort.InferenceSession(b.onnx, so, providers=["CPUExecutionProvider"])
        patch = cloud[np.argsort(((cloud - cloud[0]) ** 2).sum(1))[:1024]][None]
        normals, logit = sess.run(export.OUTPUTS, export.feeds(sess, patch))
        normals, prob, how = normals[0], 1 / (1 + np.exp(-logit[0])), "onnxruntime (one 1024-point patch)"
    norm = np.linalg.norm(normals, axis=1)
    if not (np.isfinite(normals).all() and np.isfinite(prob).all() and np.allclose(norm, 1, atol=1e-3)
            and ((prob >= 0) & (prob <= 1)).all()):
        raise BuildError(f"smoke: {how} answered non-unit or non-finite normals or probabilities")
    print(f"build: smoke: {b.onnx} answers through {how}: unit normals, sharp probabilities in [0, 1]", flush=True)


# ----------------------------------------------------------------------------------------- a GPU lease
LEASE_PACK = "gpu/pack.npz"
LEASE_MINUTES = 7.0  # of training: a device command runs 10 minutes at most, the export and the copy-back follow
LEASE_THREADS = 4


def lease_command(recipe, pack=LEASE_PACK, minutes=LEASE_MINUTES):
    """The one device command of a GPU build of `recipe` on `pack` (run in the repository root, `pack` carried):
    the build directory and its log come back under $OUT; run again on a fresh machine with that directory
    carried back as models/build/<recipe>, `--out` there resumes it."""
    cmd = shlex.join(["python3", "models/training/build.py", recipe, "--device", "cuda", "--pack", pack,
                      "--threads", str(LEASE_THREADS), "--max-minutes", f"{minutes:g}"])
    return f"set -o pipefail; PYTHONUNBUFFERED=1 {cmd} --out $OUT/build 2>&1 | tee $OUT/build.log"


def lease_notes(recipe, pack):
    import gpu_pack
    notes = [f"carry: [\"{pack}\"]; timeout_s: 600 (the whole command; --max-minutes bounds the training)",
             f"dry run here: the same command with --device cpu --trial-steps 2 and $OUT set"]
    p = pack if os.path.isabs(pack) else os.path.join(REPO, pack)
    if not os.path.exists(p):
        notes.append(f"{pack}: not built here yet (python3 models/training/gpu_pack.py --recipe {recipe})")
    else:
        notes += [f"{pack}: {os.path.getsize(p) / 2**20:.1f} MiB"] + gpu_pack.summary(p)
    return notes


# ----------------------------------------------------------------------------------------- command line
def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("recipe", help="a recipe's name in models/recipes/ or its path")
    ap.add_argument("--smoke", action="store_true",
                    help=f"every stage {SMOKE_STEPS} steps on a tiny data set, to an ONNX file that is checked to "
                         "answer; in a temporary directory unless --out")
    ap.add_argument("--device", choices=["cpu", "cuda"], default="cpu")
    ap.add_argument("--threads", type=int, default=1, help="torch threads of each job (train.py --threads)")
    ap.add_argument("--out", default=None, help="the build directory (default models/build/<recipe>)")
    ap.add_argument("--dry-run", action="store_true", help="check the recipe and its data, print the plan, run nothing")
    ap.add_argument("--pack", default=None,
                    help="every train stage on this gpu_pack.py file (train.py --pack) instead of the local caches")
    ap.add_argument("--max-minutes", type=float, default=None,
                    help="stop training this many minutes after the build starts (resumable, exit status 1)")
    ap.add_argument("--trial-steps", type=int, default=None,
                    help="each train stage this many steps of smoke-sized batches, then the smoke's check of the "
                         "exported file (a trial of the command, not a build)")
    ap.add_argument("--print-lease", action="store_true",
                    help="print the device command of a GPU build of the recipe on --pack (default gpu/pack.npz)")
    a = ap.parse_args(argv)
    if a.print_lease:
        print(lease_command(a.recipe, a.pack or LEASE_PACK, a.max_minutes or LEASE_MINUTES))
        for line in lease_notes(a.recipe, a.pack or LEASE_PACK):
            print(f"# {line}")
        return 0
    t0 = time.time()
    temporary = a.smoke and a.out is None
    try:
        recipe = Recipe(recipe_path(a.recipe))
        out = a.out or (tempfile.mkdtemp(prefix=f"geoattn-smoke-{recipe.name}-") if a.smoke
                        else os.path.join(BUILD_DIR, recipe.name))
        if a.smoke and a.pack:
            raise BuildError("--smoke makes its own pack; --pack is for a real build")
        b = Build(recipe, out, smoke=a.smoke, device=a.device, threads=a.threads, pack=a.pack,
                  trial_steps=a.trial_steps, max_minutes=a.max_minutes)
        if a.dry_run:
            print("\n".join(b.describe()))
            problems = [] if a.smoke else b.check_data()
            for p in problems:
                print(f"build: missing: {p}")
            if temporary:
                shutil.rmtree(out, ignore_errors=True)
            return 1 if problems else 0
        print(f"build: {recipe.path} -> {b.out}{' (smoke)' if a.smoke else ''}", flush=True)
        b.run()
    except BuildError as e:
        print(f"build: error: {e}", file=sys.stderr, flush=True)
        return 1
    except KeyboardInterrupt:
        print("build: interrupted; the same command resumes it", file=sys.stderr, flush=True)
        return 130
    if temporary:
        shutil.rmtree(out, ignore_errors=True)
    print(f"build: {recipe.name} done in {time.time() - t0:.0f} s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
