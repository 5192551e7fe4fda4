"""Whole-cloud evaluation through the product: the release binary predicts, this script scores.

    python3 models/training/evaluate.py [--condition clean|noisy|dense|scan|strays|uneven]
                                        [--set abc-val|step-test|synth-test|fandisk]
                                        [--binary target/release/geoattn] [--threads 0] [--out models/eval]

The evaluation clouds: the validation ABC models sampled to ~32k points with the data.py recipe, or the `step-test`
set (the 13 real ABC STEP parts held out of training, sampled and labelled from their B-reps by brep.py). The
conditions: `clean`; `dense`, ~100k points; `noisy`, Gaussian noise of sigma = 0.5 x the sampling distance h on every
coordinate; `scan`, what one scanner view sees, with depth noise (`single_view_scan`); `strays`, 2% of the points
moved 1-8 h off the surface, sent but not scored; `uneven`, thinned with a density falling e^3 : 1 across the part
(`unevenly_thinned`). Ground truth is always the clean point's. Each cloud is written to .npy and sent through
`geoattn predict --model M` for every served model, `pca` included: tiling, batching, merging and thresholds are the
served pipeline's, not a re-implementation. Scores: angular loss 1 - (n.n_gt)^2, angle, RMSE, the same on sharp
points, the angular loss on smooth points (farther than SMOOTH_H x h from every sharp point, on the clean positions:
there a normal estimator only has to average noise); sharp balanced accuracy, IoU, TPR, TNR of the served `sharp`
labels, the false-positive rate by distance to the nearest sharp point (FP_BANDS_H) and on the smooth points of walls
thinner than THIN_H x h (`thin_wall_mask`: both sides of the wall in one neighbourhood). Also the surface-variation
threshold that maximises balanced accuracy on the 12 training models, for reference.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time

import numpy as np
from scipy.spatial import cKDTree

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import data  # noqa: E402

MODELS_DIR = os.path.dirname(HERE)
REPO = os.path.dirname(MODELS_DIR)
PROTOCOLS = {"clean": "abc-val4-32k-served-v2", "noisy": "abc-val4-32k-noise0.5h-served-v2",
             "dense": "abc-val4-100k-served-v2", "scan": "abc-val4-32k-scan1view-depthnoise0.5h-served-v2",
             "strays": "abc-val4-32k-strays2pct-1to8h-served-v1", "uneven": "abc-val4-32k-uneven-e3-served-v1"}
NOISE_SIGMA_H = 0.5
STRAY_FRACTION = 0.02  # of the cloud's points, moved 1-8 h off the surface
UNEVEN_FALLOFF = 3.0  # the density falls e^3 : 1 across the part
# "Smooth" points lie farther than this many sampling distances from every sharp-labelled point: where a normal
# estimator only has to average noise, apart from the faces' meeting.
SMOOTH_H = 4.0
DENSE_POINTS = 100_000


# ------------------------------------------------------------------------------------ baseline
def pca_cloud(points, k=16):
    _, idx = cKDTree(points).query(points, k=k)
    nb = points[idx].astype(np.float64)
    d = nb - nb.mean(1, keepdims=True)
    C = np.einsum("nki,nkj->nij", d, d) / k
    w, V = np.linalg.eigh(C)
    return V[:, :, 0], w[:, 0] / np.maximum(w.sum(1), 1e-30)


def best_threshold(scores, labels):
    qs = np.unique(np.quantile(scores, np.linspace(0.5, 0.999, 400)))
    best = (-1, None)
    for t in qs:
        ba = balanced_accuracy(scores > t, labels)
        if ba > best[0]:
            best = (ba, float(t))
    return best[1], best[0]


# ------------------------------------------------------------------------------------ metrics
def balanced_accuracy(pred, gt):
    gt = gt.astype(bool)
    tpr = (pred & gt).sum() / max(gt.sum(), 1)
    tnr = (~pred & ~gt).sum() / max((~gt).sum(), 1)
    return float(0.5 * (tpr + tnr))


def sharp_distance_h(points, sharp, h):
    """Each point's distance to the nearest sharp-labelled point, in units of h; None without labels or a spacing."""
    if not sharp.any() or not h > 0:
        return None
    d, _ = cKDTree(points[sharp]).query(points, k=1)
    return d / h


def normal_metrics(n, gt, sharp, smooth=None):
    n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
    dot = np.abs((n * gt).sum(1)).clip(0, 1)
    ang = 1 - dot ** 2
    deg = np.degrees(np.arccos(dot))
    aligned = gt * np.sign((n * gt).sum(1))[:, None]
    out = {"ang_loss": float(ang.mean()), "mean_angle_deg": float(deg.mean()), "pct_lt10": float((deg < 10).mean() * 100),
           "rmse": float(np.sqrt(((n - aligned) ** 2).sum(1).mean())), "sharp_fraction": float(sharp.mean())}
    if sharp.any():
        out.update({"ang_loss_sharp": float(ang[sharp].mean()), "mean_angle_deg_sharp": float(deg[sharp].mean()),
                    "pct_lt10_sharp": float((deg[sharp] < 10).mean() * 100)})
    if smooth is not None and smooth.any():
        out.update({"ang_loss_smooth": float(ang[smooth].mean()), "smooth_fraction": float(smooth.mean())})
    return out


# Where false positives lie: bands of distance to the nearest sharp-labelled point, in h.
FP_BANDS_H = {"fpr_edge": (0.0, 2.0), "fpr_near": (2.0, SMOOTH_H), "fpr_smooth": (SMOOTH_H, np.inf)}


def fp_band_headers():
    """The table headers of FP_BANDS_H, in its order."""
    return [f"false pos. {lo:g}-{hi:g} h from sharp" if np.isfinite(hi) else f"false pos. > {lo:g} h"
            for lo, hi in FP_BANDS_H.values()]


# A wall thinner than this (in h) puts both its sides in one kNN neighbourhood: a plate that looks like an edge.
THIN_H = 3.0
THIN_MIN_POINTS = 100  # fewer smooth thin-wall points than this in a part: no thin-wall rate for it


def thin_wall_mask(points, normals, h, k=32):
    """Points whose wall is thinner than THIN_H x h: a point facing the other way (n.n' < -0.5) among the k nearest
    lies within THIN_H x h. None without a spacing."""
    if not h > 0:
        return None
    d, idx = cKDTree(points).query(points, k=min(k, len(points)))
    opposite = np.einsum("nkj,nj->nk", normals[idx], normals) < -0.5
    return (np.where(opposite, d, np.inf).min(1) / h) < THIN_H


def sharp_metrics(pred, gt, dist_h=None, thin=None):
    """Balanced accuracy, IoU, TPR, TNR; with `dist_h` (sharp_distance_h), the false-positive rate of the
    non-sharp points in each of FP_BANDS_H: a widened band at the edges, or isolated spurious detections; with
    `thin` (thin_wall_mask) too, the false-positive rate of the smooth points on thin walls."""
    gt = gt.astype(bool)
    inter, union = (pred & gt).sum(), (pred | gt).sum()
    out = {"balanced_accuracy": balanced_accuracy(pred, gt), "iou": float(inter / max(union, 1)),
           "tpr": float((pred & gt).sum() / max(gt.sum(), 1)), "tnr": float((~pred & ~gt).sum() / max((~gt).sum(), 1))}
    if dist_h is not None:
        for key, (lo, hi) in FP_BANDS_H.items():
            band = ~gt & (dist_h > lo) & (dist_h <= hi)
            if band.any():
                out[key] = float(pred[band].mean())
        if thin is not None:
            on_thin = ~gt & (dist_h > SMOOTH_H) & thin
            if on_thin.sum() >= THIN_MIN_POINTS:
                out["fpr_thin"] = float(pred[on_thin].mean())
    return out


def mean_dict(ds):
    keys = sorted(set().union(*ds))
    return {k: float(np.mean([d[k] for d in ds if k in d])) for k in keys}


# ------------------------------------------------------------------------------------ the product
def predict_with_binary(binary, models_dir, model, points, threads, workdir, rotations=1, refine_passes=None):
    """(normals [M,3], sharp probability [M], summary) from `geoattn predict --rotations` on `points`;
    `refine_passes`: the binary's --refine-passes (None: its default)."""
    src, dst = os.path.join(workdir, "in.npy"), os.path.join(workdir, "out.npy")
    np.save(src, points.astype(np.float32))
    cmd = [binary, "predict", src, "-o", dst, "--model", model, "--models-dir", models_dir, "--threads", str(threads)]
    if rotations != 1:  # a binary without the flag still answers the plain prediction
        cmd += ["--rotations", str(rotations)]
    if refine_passes is not None:
        cmd += ["--refine-passes", str(refine_passes)]
    t = time.time()
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=3600)
    if run.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed: {run.stderr.strip()[-2000:]}")
    seconds = time.time() - t
    out = np.load(dst)
    patches = re.search(r"(\d+) patches", run.stdout + run.stderr)
    return out[:, 3:6], out[:, 6], {"seconds": seconds, "patches": int(patches.group(1)) if patches else None}


def condition_rng(mid):
    """The random stream of a condition on model `mid` (seeded by the digits of its id): the same corrupted cloud on
    every run, and a different one per part."""
    digits = re.sub(r"\D", "", mid)
    return np.random.default_rng(int(digits) if digits else 0)


def point_subset(c, keep):
    """The per-point arrays of cloud `c` at the `keep` mask, its spacing h unchanged."""
    n = len(c["points"])
    out = {k: v[keep] for k, v in c.items() if np.ndim(v) and len(v) == n}
    out["h"] = c["h"]
    return out


def with_noise(c, mid, sigma_h):
    rng = condition_rng(mid)
    noisy = dict(c, clean_points=c["points"])
    noisy["points"] = (c["points"] + rng.normal(scale=sigma_h * float(c["h"]), size=c["points"].shape)).astype(np.float32)
    return noisy


def with_strays(c, mid, fraction=STRAY_FRACTION):
    """`c` with `fraction` of its points moved 1-8 h off the surface in random directions (a scanner's mixed pixels
    and specks). The moved points are marked `stray`: sent to the server, but not scored (they have no truth)."""
    rng = condition_rng(mid)
    p, h = c["points"].astype(np.float64), float(c["h"])
    at = rng.choice(len(p), int(round(fraction * len(p))), replace=False)
    data.push_off_surface(rng, p, at, h)
    stray = np.zeros(len(p), bool)
    stray[at] = True
    return dict(c, points=p.astype(np.float32), clean_points=c["points"], stray=stray)


def unevenly_thinned(c, mid, falloff=UNEVEN_FALLOFF):
    """`c` thinned unevenly, as a scan from one side or a merge of scans is: along a direction across the part (t from
    0 to 1), each point is kept with probability exp(falloff x (t - 1)): the full density at one end, e^-3 (5%) at the
    other, about a third of the points in all."""
    rng = condition_rng(mid)
    p = c["points"].astype(np.float64)
    d = rng.normal(size=3)
    t = (p - p.mean(0)) @ (d / np.linalg.norm(d))
    t = (t - t.min()) / max(float(np.ptp(t)), 1e-30)
    kept = rng.random(len(p)) < np.exp(falloff * (t - 1.0))
    return point_subset(c, kept)


def single_view_scan(c, mid, sigma_h=NOISE_SIGMA_H):
    """The points of `c` one scanner view sees, with noise along the line of sight.

    The sensor sits at 3 bounding radii from the centre in a direction drawn from the model id (30-60 degrees above
    the horizon). A point is seen when its outward CAD normal faces the sensor and nothing lies in front of it: a
    z-buffer over the perspective image, cells of ~1.5 h at the cloud's distance, keeps points within 3 h of their
    cell's nearest depth. Each seen point moves along its ray by Gaussian noise of sigma_h x h (a scanner's error
    is mostly in depth). Ground truth stays that of the clean point; the far side and self-occluded parts are
    missing, as in a real single view."""
    rng = condition_rng(mid)
    p, h = c["points"].astype(np.float64), float(c["h"])
    radius = 0.5 * np.linalg.norm(p.max(0) - p.min(0))
    az, el = rng.uniform(0, 2 * np.pi), np.radians(rng.uniform(30, 60))
    d = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    seen, u, _ = data.seen_from(c["points"], c["normals"], h, d, 3 * radius)
    out = point_subset(c, seen)
    out["clean_points"] = c["points"][seen]
    jitter = rng.normal(scale=sigma_h * h, size=int(seen.sum()))
    out["points"] = (p[seen] + u[seen] * jitter[:, None]).astype(np.float32)
    return out


# where each set's clouds come from, for the message when a set is empty (fandisk is read as it is from shared/data)
BUILD_HINT = {"abc-val": "python3 models/training/data.py", "step-test": "python3 models/training/brep.py",
              "synth-test": "python3 models/training/synth.py --n 60",
              "sheets-val": "python3 models/training/brep_parts.py --family sheets --seeds 0:300",
              "fandisk": "shared/data/pcpnet/fandisk100k.{xyz,normals}"}


# What each condition does to a clean cloud (c, mid) -> cloud; the dense condition is a denser sampling, not this.
CORRUPTIONS = {"clean": lambda c, mid: dict(c),
               "noisy": lambda c, mid: with_noise(c, mid, NOISE_SIGMA_H),
               "scan": single_view_scan,
               "strays": with_strays,
               "uneven": unevenly_thinned}


def evaluation_set(name, condition, n_points):
    """([(id, cloud)], results file stem, protocol id) of one evaluation set at n_points per cloud, before the
    condition's corruption (the abc-val protocol id names the condition). An empty set is an error, not an empty
    results file: a missing cache must not pass for an evaluation."""
    if name == "abc-val":
        eval_clouds = [(mid, data.load_cloud(mid, n=n_points)) for mid in data.VAL_IDS]
        stem, protocol = "results", PROTOCOLS[condition]
    elif name == "fandisk":  # PCPNet fandisk100k: ground-truth normals only (no sharp labels)
        d = os.path.join(data.SHARED_DATA, "pcpnet")
        pts = np.loadtxt(f"{d}/fandisk100k.xyz", dtype=np.float32)
        nrm = np.loadtxt(f"{d}/fandisk100k.normals", dtype=np.float32)
        eval_clouds = [("fandisk100k", {"points": pts, "normals": nrm, "sharp": np.zeros(len(pts), bool),
                                        "h": np.float64(0)})]
        stem, protocol = "results_fandisk", "pcpnet-fandisk100k-served-v2"
    elif name == "step-test":  # the real ABC STEP parts held out of the B-rep pool, labelled from their B-reps
        import brep, brep_pool
        eval_clouds = [(mid, brep.load_step_cloud(mid, n=n_points)) for mid in brep_pool.real_ids("test")]
        stem, protocol = "results_step-test", f"abc-step-test13-{n_points // 1000}k-brep-served-v1"
    elif name == "sheets-val":  # thin-walled generated parts held out of training (seed % 6 == 4)
        import brep_parts
        seeds = brep_parts.cached_seeds("val", n_points, family="sheets")
        eval_clouds = [(f"sheet{s:06d}", brep_parts.load_cloud(s, n_points, family="sheets")) for s in seeds]
        stem, protocol = "results_sheets-val", f"brep-sheets-val{len(seeds)}-{n_points // 1000}k-served-v1"
    else:
        import synth
        eval_clouds = [(f"synth{i}", c) for i, c in enumerate(synth.load_split("test"))]
        stem, protocol = "results_synth-test", "synth-test10-16k-served-v2"
    if not eval_clouds:
        sys.exit(f"--set {name}: no clouds to evaluate; build them first: {BUILD_HINT[name]}")
    return eval_clouds, stem, protocol


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--binary", default=os.path.join(REPO, "target", "release", "geoattn"))
    ap.add_argument("--models-dir", default=MODELS_DIR)
    ap.add_argument("--models", nargs="+", default=["dgcnn", "ga", "pca"], help="served model names to evaluate")
    ap.add_argument("--out", default=os.path.join(MODELS_DIR, "eval"))
    ap.add_argument("--threads", type=int, default=0, help="the binary's --threads (0: its default, a session per core)")
    ap.add_argument("--condition", default="clean", choices=sorted(PROTOCOLS))
    ap.add_argument("--rotations", type=int, default=1,
                    help="the binary's --rotations (a test-time rotation ensemble); files get the suffix _rot<N>")
    ap.add_argument("--refine-passes", type=int, default=None,
                    help="the binary's --refine-passes, the normal filter's passes (default: the binary's own)")
    ap.add_argument("--embed", action="store_true", help="write geoattn.metrics (clean abc-val) into the ONNX files")
    ap.add_argument("--set", default="abc-val", choices=["abc-val", "step-test", "synth-test", "fandisk", "sheets-val"],
                    help="abc-val: the 4 validation ABC models; step-test: the 13 real STEP parts held out of the "
                         "B-rep pool (brep.step_split); synth-test: the synthetic test shapes; sheets-val: the "
                         "cached validation parts of the thin-walled B-rep family (brep_sheets.py)")
    a = ap.parse_args(argv)

    t0 = time.time()
    n_points = DENSE_POINTS if a.condition == "dense" else data.N_CLOUD
    eval_clouds, stem, protocol = evaluation_set(a.set, a.condition, n_points)
    # surface-variation threshold from the training models only (reference for the pca row's fixed threshold)
    sv_tr, lab_tr = [], []
    for mid in data.TRAIN_IDS:
        c = data.load_cloud(mid)
        sv_tr.append(pca_cloud(c["points"])[1]); lab_tr.append(c["sharp"])
    thr, ba_tr = best_threshold(np.concatenate(sv_tr), np.concatenate(lab_tr))
    print(f"surface-variation threshold on the training models {thr:.5g} (balanced acc {ba_tr:.4f})", flush=True)

    if a.condition in CORRUPTIONS:
        eval_clouds = [(mid, CORRUPTIONS[a.condition](c, mid)) for mid, c in eval_clouds]
    if a.condition != "clean":
        stem = f"{stem}_{a.condition}"
    if a.rotations != 1:
        stem, protocol = f"{stem}_rot{a.rotations}", f"{protocol}-rot{a.rotations}"
    if a.refine_passes is not None:  # a file of its own: the shipped ones are the binary's default
        stem, protocol = f"{stem}_refine{a.refine_passes}", f"{protocol}-refine{a.refine_passes}"
    res = {"protocol": protocol, "condition": a.condition, "val_ids": [m for m, _ in eval_clouds],
           "data": data.DATA_RECIPE, "binary": os.path.relpath(a.binary, REPO), "threads": a.threads,
           "rotations": a.rotations, "refine_passes": a.refine_passes,
           "sv_threshold_train": thr, "sv_threshold_train_balacc": ba_tr, "models": {}}
    per = {}
    with tempfile.TemporaryDirectory() as work:
        for mid, c in eval_clouds:
            pts, gt_n, gt_s = c["points"], c["normals"], c["sharp"].astype(bool)
            scored = ~c.get("stray", np.zeros(len(pts), bool))
            gt_n, gt_s = gt_n[scored], gt_s[scored]
            # on the clean positions: a noisy point's region is the one its clean point lies in
            dist_h = sharp_distance_h(c.get("clean_points", pts)[scored], gt_s, float(c["h"]))
            smooth = None if dist_h is None else dist_h > SMOOTH_H
            thin = thin_wall_mask(c.get("clean_points", pts)[scored], gt_n, float(c["h"]))
            for name in a.models:
                normals, prob, summary = predict_with_binary(a.binary, a.models_dir, name, pts, a.threads, work,
                                                             a.rotations, a.refine_passes)
                normals, prob = normals[scored], prob[scored]
                m = normal_metrics(normals, gt_n, gt_s, smooth)
                m.update(summary)
                per.setdefault(f"{name}-normals", {})[mid] = m
                if gt_s.any():
                    per.setdefault(f"{name}-sharp", {})[mid] = sharp_metrics(prob >= 0.5, gt_s, dist_h, thin)
            print(f"{mid}: {len(pts)} pts, sharp {gt_s.mean()*100:.1f}%  " + "  ".join(
                f"{k}: {v[mid].get('ang_loss', v[mid].get('balanced_accuracy')):.4f}" for k, v in per.items()),
                flush=True)
    for name, d in per.items():
        res["models"][name] = {"per_model": d, "mean": mean_dict(list(d.values()))}
    res["wall_s"] = time.time() - t0
    os.makedirs(a.out, exist_ok=True)
    with open(os.path.join(a.out, f"{stem}.json"), "w") as fh:
        json.dump(res, fh, indent=1, sort_keys=True)
    with open(os.path.join(a.out, f"{stem}.md"), "w") as fh:
        fh.write(markdown(res))
    print(markdown(res))
    if a.embed and a.set == "abc-val" and a.condition == "clean" and a.rotations == 1:
        from export import metrics_for, set_metadata
        import onnx
        for name in a.models:
            p = os.path.join(a.models_dir, f"{name}.onnx")
            if not os.path.exists(p):
                continue
            meta = {e.key: e.value for e in onnx.load(p).metadata_props}
            meta["geoattn.metrics"] = metrics_for(name, os.path.join(a.out, "results.json"))
            set_metadata(p, meta)
            print(f"embedded metrics into {p}")


def markdown(res):
    L = [f"Protocol `{res['protocol']}` (condition {res['condition']}), clouds {', '.join(res['val_ids'])}, "
         f"predicted by `{res['binary']} predict --threads {res['threads']}"
         f"{'' if res.get('rotations', 1) == 1 else ' --rotations %d' % res['rotations']}`. For reference, the surface-variation "
         f"threshold that maximises balanced accuracy on the training models is {res['sv_threshold_train']:.4g}.", "",
         "### Normals (mean over the evaluated clouds)", "",
         "| method | ang. loss | mean angle ° | % < 10° | ang. loss sharp | mean angle sharp ° | % < 10° sharp "
         f"| ang. loss smooth (> {SMOOTH_H:g} h from sharp) | RMSE | patches | seconds |",
         "|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, r in res["models"].items():
        if name.endswith("normals"):
            m = r["mean"]
            L.append(f"| {name} | {m['ang_loss']:.4f} | {m['mean_angle_deg']:.2f} | {m['pct_lt10']:.1f} | "
                     f"{m.get('ang_loss_sharp', float('nan')):.4f} | {m.get('mean_angle_deg_sharp', float('nan')):.2f} | "
                     f"{m.get('pct_lt10_sharp', float('nan')):.1f} | {m.get('ang_loss_smooth', float('nan')):.4f} | "
                     f"{m['rmse']:.4f} | {m.get('patches', 0):.1f} | "
                     f"{m.get('seconds', float('nan')):.2f} |")
    L += ["", "### Sharp features (mean over the evaluated clouds)", "",
          "| method | balanced acc. | IoU | TPR | TNR | "
          + " | ".join(fp_band_headers()) + f" | false pos. on walls < {THIN_H:g} h (smooth) |",
          "|---|---|---|---|---|" + "---|" * (len(FP_BANDS_H) + 1)]
    for name, r in res["models"].items():
        if name.endswith("sharp"):
            m = r["mean"]
            fp = " | ".join(f"{m.get(k, float('nan')):.4f}" for k in [*FP_BANDS_H, "fpr_thin"])
            L.append(f"| {name} | {m['balanced_accuracy']:.4f} | {m['iou']:.4f} | {m['tpr']:.4f} | {m['tnr']:.4f} | {fp} |")
    L += ["", "### Per model", "",
          "| method | model | points sharp % | ang. loss | ang. loss sharp | mean angle ° | bal. acc. | IoU |",
          "|---|---|---|---|---|---|---|---|"]
    for name, r in res["models"].items():
        for mid, m in r["per_model"].items():
            if "ang_loss" in m:
                L.append(f"| {name} | {mid} | {100 * m.get('sharp_fraction', float('nan')):.1f} | {m['ang_loss']:.4f} | "
                         f"{m.get('ang_loss_sharp', float('nan')):.4f} | "
                         f"{m['mean_angle_deg']:.2f} | | |")
            else:
                L.append(f"| {name} | {mid} | | | | | {m['balanced_accuracy']:.4f} | {m['iou']:.4f} |")
    return "\n".join(L) + "\n"


if __name__ == "__main__":
    main()
