"""The B-rep training pool: cached random parts (brep_parts) and the labelled real STEP parts (brep), as clouds
in the structure train.py consumes (dicts with points [N,3] float32, normals [N,3] float32 unit, sharp [N] bool,
h float; extras: face, n_faces, sharp_edges, free_edges and, for generated parts, seed / attempt / ops).

Splits: generated parts by seed % 6 (4:1:1 train/val/test, brep_parts.split_of); real STEP parts train or test
(brep.step_split: every 7th id, and its copies, held out). The 16 ABC meshes of data.py (its TRAIN_IDS / VAL_IDS) share no id
with abc_step/, so no real validation part can leak in through this pool.

    import brep_pool
    pool = brep_pool.load_split("train")                 # every cached generated train part + real STEP train parts
    pool = brep_pool.load_split("train", seeds=range(0, 600), real=False)   # builds missing seeds on demand
"""
from __future__ import annotations

import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import brep  # noqa: E402
import brep_parts  # noqa: E402

SPLITS = ("train", "val", "test")


def real_ids(split):
    """Ids of the real STEP parts in a split ('val' has none: validation stays on data.VAL_IDS)."""
    return [m for m in brep.step_paths() if brep.step_split(m) == split]


def load_split(split, seeds=None, real=True, generated=True, n=brep.N_POINTS, max_parts=None, out=None,
               family="parts"):
    """Clouds of one split. seeds=None takes the generated parts already cached; given seeds (those of other
    splits are ignored) are built on demand, in this process: build them with the CLI first, which runs each in a
    child, since a seed that crashes the kernel (seed 145 does) would take the caller with it. Real STEP parts are
    labelled on demand too (seconds each; all 81 are labelled by `python3 models/training/brep.py`)."""
    if split not in SPLITS:
        raise ValueError(split)
    clouds = []
    if generated:
        todo = brep_parts.cached_seeds(split, n, out, family) if seeds is None else [
            s for s in seeds if brep_parts.split_of(s) == split]
        clouds += [brep_parts.load_cloud(s, n, out, family) for s in todo[:max_parts]]
    if real:
        clouds += [brep.load_step_cloud(m, n) for m in real_ids(split)]
    return clouds
