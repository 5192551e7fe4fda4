"""Train one shared-trunk two-head net (normals + sharp) per architecture; resumable.

    OMP_NUM_THREADS=1 nohup nice -n 19 python3 models/training/train.py --arch ga --steps 2000 --threads 1 \
        --max-minutes 100 >> models/training/runs/ga.log 2>&1 &

Scanner-robust multi-scale fine-tune of a shipped net (a run of its own name; the widened net starts with exactly
the shipped outputs):

    OMP_NUM_THREADS=1 nohup nice -n 19 python3 models/training/train.py --arch ga --name ga-ms --multiscale \
        --init-from models/checkpoints/ga.pt --lr 5e-4 --steps 3000 --brep-weight 0.5 --noise 0.6 --sparse 0.3 \
        >> models/training/runs/ga-ms.log 2>&1 &

Resumes automatically from models/checkpoints/<name>.pt (weights + Adam + step + RNG states). Appends a row per
10 steps (and a validation row per --val-every steps, on fixed clean and noisy validation patches) to
models/training/runs/<name>-history.csv. Weights-only snapshots every --snap-every steps go to
models/training/cache/snapshots/ (for equal-step comparisons). `--run-dir DIR` keeps all three under DIR instead
(models/training/build.py's builds).
"""
from __future__ import annotations

import argparse
import csv
import math
import os
import sys
import time

import numpy as np
import torch
import torch.nn.functional as F

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import data  # noqa: E402
from nets import GeoNet, from_state, saved_flags, weights_file, widen  # noqa: E402
from pca_features import gather_neighbors  # noqa: E402

CKPT_DIR = os.path.join(os.path.dirname(HERE), "checkpoints")
RUNS_DIR = os.path.join(HERE, "runs")
SNAP_DIR = os.path.join(data.CACHE_DIR, "snapshots")
VAL_KEYS = ["val_ang", "val_ang_pca", "val_ang_sharp", "val_bce", "val_balacc"]
FIELDS = (["step", "wall_s", "lr", "loss", "loss_normals", "loss_sharp"] + VAL_KEYS
          + [k.replace("val_", "noisy_") for k in VAL_KEYS] + ["data"])
VAL_NOISE_H = 0.5  # the noisy evaluation condition of evaluate.py
DENSE_POINTS = 100_000  # evaluate.py's dense condition
# The command that builds each cache a data group reads: the message of a run that finds it missing.
DATA_COMMANDS = {
    "abc": "python3 models/training/data.py",
    "dense": ("python3 -c \"import sys; sys.path.insert(0, 'models/training'); import data; "
              f"[data.load_cloud(m, n={DENSE_POINTS}) for m in data.TRAIN_IDS]\""),
    "synth": "python3 models/training/synth.py --n 60",
    "parts": "OMP_NUM_THREADS=1 nice -n 15 python3 models/training/brep_parts.py --seeds 0:1000",
    "step": "python3 models/training/brep.py",
    "sheets": "python3 models/training/brep_parts.py --family sheets --seeds 0:300",
    "server": "cargo build --release",
    "pack": "python3 models/training/gpu_pack.py --recipe ga",
}
# The gpu_pack.py group of each data flag (the ABC clouds and the validation clouds are in every pack).
PACK_GROUPS = {"synth": "synth_weight", "brep": "brep_weight", "sheets": "sheets_weight", "dense": "dense"}


def losses(n, s, n_gt, s_gt, pos_weight, w=None):
    """(normals loss, sharp BCE, angular loss), each a mean over the points weighted by `w` [B,P] (None: all 1)."""
    w = torch.ones_like(s_gt) if w is None else w
    mean = lambda t: (t * w).sum() / w.sum().clamp_min(1e-12)  # noqa: E731
    dot = (n * n_gt).sum(-1)
    ang = mean(1 - dot * dot)
    aligned = n_gt * torch.sign(dot).detach().unsqueeze(-1)
    mse = mean(((n - aligned) ** 2).sum(-1))
    bce = mean(F.binary_cross_entropy_with_logits(s, s_gt, reduction="none",
                                                  pos_weight=torch.tensor(pos_weight, device=s.device)))
    return ang + 0.1 * mse, bce, ang


def attention_loss(net, X, N, W=None, inputs=None, candidates=32, same_side=0.5):
    """Cross-entropy of GA layer 1's selection logits over each point's `candidates` nearest points against the
    uniform choice of those on its own face and side (ground truth n_i . n_j > same_side), at the points that have
    others among them (edges and thin walls; elsewhere every candidate is right and the term is left out). The
    selection itself has no gradient and the chosen edges' weights are near uniform, so the training loss barely
    moves which neighbours layer 1 picks; this says directly which ones it should. Points of weight W = 0 (moved off
    the surface: their normal is not theirs) are left out too. `inputs`: net.inputs(X), where the step has them."""
    scores, near = net.layer1_attention(net.inputs(X) if inputs is None else inputs, candidates)
    agree = (gather_neighbors(N, near) * N.unsqueeze(2)).sum(-1) > same_side
    mixed = ~agree.all(-1) & (torch.ones_like(agree[..., 0]) if W is None else W > 0)
    if not mixed.any():
        return scores.sum() * 0.0
    target = agree.float() / agree.sum(-1, keepdim=True).clamp_min(1)
    ce = -(target * F.log_softmax(scores, dim=-1)).sum(-1)
    return ce[mixed].mean()


def opposite_share(idx, normals, mask=None):
    """The share of the chosen neighbours `idx` (B, P, k) whose normal faces the other way (n_i . n_j < -0.5), over
    the points of `mask` (B, P) or all: how often a selection reaches across a thin wall."""
    across = (gather_neighbors(normals, idx) * normals.unsqueeze(2)).sum(-1) < -0.5
    return float((across if mask is None else across[mask]).float().mean())


def lr_at(step, total, base, warmup=50):
    if step < warmup:
        return base * (step + 1) / warmup
    return 0.5 * base * (1 + math.cos(math.pi * min(1.0, step / max(1, total))))


def clouds_for(ids):
    return [data.load_cloud(m) for m in ids]


def synth_clouds(split):
    """The split's cached synthetic shapes; a missing cache is an error naming the command that builds it."""
    import synth

    if not synth.available(split):
        sys.exit(f"--synth-weight: no synthetic {split} shapes cached in {synth.SYNTH_DIR} ({DATA_COMMANDS['synth']})")
    return synth.load_split(split)


def val_patches(n_patches=16, seed=123, P=1024, noise_h=0.0, clouds=None):
    corruption = data.Corruption(noise=1.0, noise_max=noise_h) if noise_h else None
    clouds = clouds if clouds is not None else clouds_for(data.VAL_IDS)
    vs = data.PatchSampler(clouds, P=P, seed=seed, rotate=True, corruption=corruption)
    if noise_h:  # exactly noise_h x h, not uniform below it
        vs.corruption.sigma_h = lambda rng: noise_h
    return vs.sample(n_patches)


def brep_clouds(split, family="parts"):
    """The B-rep pool of a split: the family's cached generated parts, with the real STEP parts in the main one. A
    pool with nothing in it is an error naming the commands that build it, never a group silently dropped."""
    import brep_pool

    clouds = brep_pool.load_split(split, real=family == "parts", family=family)
    if not clouds:
        build = (f"{DATA_COMMANDS['parts']} and {DATA_COMMANDS['step']}" if family == "parts"
                 else DATA_COMMANDS["sheets"])
        sys.exit(f"--{'brep' if family == 'parts' else 'sheets'}-weight: no {family} cached for {split} ({build})")
    return clouds


def drop_history_after(path, step):
    """Rows logged past the checkpoint a run resumes from belong to steps it will run again."""
    if not os.path.exists(path):
        return
    with open(path, newline="") as f:  # as the csv writer wrote it, line endings included
        lines = f.readlines()
    kept = lines[:1] + [ln for ln in lines[1:] if int(ln.split(",", 1)[0]) <= step]
    if len(kept) < len(lines):
        with open(path, "w", newline="") as f:
            f.writelines(kept)


def native_bf16() -> bool:
    """Whether this CPU computes bfloat16 natively (AVX-512 BF16 or AMX): there bf16 autocast halves a step; without
    it PyTorch emulates bf16 and a step is several times slower than in float32."""
    try:
        with open("/proc/cpuinfo") as f:
            flags = next((line.split(":", 1)[1].split() for line in f if line.startswith("flags")), [])
    except OSError:
        return False
    return "avx512_bf16" in flags or "amx_bf16" in flags


def autocast(device, bf16: bool):
    return torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16)


@torch.no_grad()
def validate(net, V, pos_weight, bs=8, bf16=True, device=torch.device("cpu")):
    X, N, S = (torch.from_numpy(a).to(device) for a in V)
    net.eval()
    ang, ang_pca, angs, bce, tp, tn, npos, nneg = [], [], [], [], 0, 0, 0, 0
    for i in range(0, len(X), bs):
        with autocast(device, bf16):
            n, s = net(X[i:i + bs])
        from nets import input_features, normalize_patch
        from pca_features import knn
        xyz = normalize_patch(X[i:i + bs])
        _, n16, _ = input_features(xyz, knn(xyz, 16))
        ng, sg = N[i:i + bs], S[i:i + bs]
        a = 1 - (n * ng).sum(-1) ** 2
        ang.append(a.reshape(-1))
        angs.append(a[sg > 0.5])
        ang_pca.append((1 - (n16 * ng).sum(-1) ** 2).reshape(-1))
        bce.append(F.binary_cross_entropy_with_logits(s, sg, pos_weight=torch.tensor(pos_weight, device=device))
                   .reshape(1))
        p = s > 0
        tp += int((p & (sg > 0.5)).sum()); npos += int((sg > 0.5).sum())
        tn += int((~p & (sg < 0.5)).sum()); nneg += int((sg < 0.5).sum())
    net.train()
    return dict(val_ang=torch.cat(ang).mean().item(), val_ang_pca=torch.cat(ang_pca).mean().item(),
                val_ang_sharp=torch.cat(angs).mean().item(), val_bce=torch.cat(bce).mean().item(),
                val_balacc=0.5 * (tp / max(npos, 1) + tn / max(nneg, 1)))


def add_data_arguments(ap):
    """The training mix and its corruptions (train.py, ../experiments/recalibrate_bn.py)."""
    ap.add_argument("--P", type=int, default=1024, help="points per patch")
    ap.add_argument("--synth-weight", type=float, default=0.0, help="fraction of patches from synthetic shapes")
    ap.add_argument("--brep-weight", type=float, default=0.0, help="fraction of patches from the B-rep pool")
    ap.add_argument("--sheets-weight", type=float, default=0.0,
                    help="fraction of patches from the thin-walled B-rep parts (brep_sheets.py)")
    ap.add_argument("--dense", type=float, default=0.0,
                    help=f"fraction of patches from the training ABC parts sampled at {DENSE_POINTS} points")
    ap.add_argument("--noise", type=float, default=0.0, help="fraction of patches with Gaussian noise")
    ap.add_argument("--noise-max", type=float, default=1.0, help="largest noise sigma, in units of h")
    ap.add_argument("--sparse", type=float, default=0.0, help="fraction of patches from a thinned cloud")
    ap.add_argument("--scan", type=float, default=0.0,
                    help="fraction of patches from one scanner view of the cloud (data.Corruption.scan_view)")
    ap.add_argument("--uneven", type=float, default=0.0,
                    help="fraction of the thinned patches whose density varies across the patch")
    ap.add_argument("--outliers", type=float, default=0.0,
                    help="fraction of patches with up to 5%% of their points moved 1-8 h off the surface (no loss)")
    ap.add_argument("--band-weight", type=float, default=1.0,
                    help="loss weight of a patch's outer 22%% (the band the server rarely serves a point from)")
    ap.add_argument("--server-patches", type=float, default=0.0,
                    help="share of each batch cut by the server's cover (geoattn tile) from whole corrupted clouds")
    ap.add_argument("--pack", default=None,
                    help="train and validate on the clouds of this gpu_pack.py file instead of the local caches")


def missing_brep(a):
    """missing_data's B-rep groups."""
    try:
        import brep
        import brep_parts
        import brep_pool
    except ImportError as e:  # the pool's modules need the CAD kernel even to read its cache
        return [f"--brep-weight / --sheets-weight: {e} (pip install -r models/training/requirements.txt)"]
    out = []
    if a.brep_weight > 0 and not brep_parts.cached_seeds("train", family="parts"):
        out.append(f"--brep-weight: no generated B-rep train parts cached in {brep_parts.family_dir('parts')} "
                   f"({DATA_COMMANDS['parts']})")
    if a.brep_weight > 0 and not all(os.path.exists(brep.step_cache_path(m)) for m in brep_pool.real_ids("train")):
        out.append(f"--brep-weight: the real STEP train parts are not all labelled in {brep.BREP_DIR} "
                   f"({DATA_COMMANDS['step']})")
    if a.sheets_weight > 0 and not brep_parts.cached_seeds("train", family="sheets"):
        out.append(f"--sheets-weight: no thin-walled train parts cached in {brep_parts.family_dir('sheets')} "
                   f"({DATA_COMMANDS['sheets']})")
    return out


def missing_data(a):
    """What the data arguments `a` ask for that is not cached, without loading it: one message per missing cache,
    each naming its flag and the command that builds it (empty when everything is there). Stricter than a run, which
    builds the ABC and dense clouds and the STEP parts' labels on demand and takes a B-rep pool of real parts alone:
    a build (build.py) checked with it has every cache in place before its first step, hours before its last."""
    if a.pack:
        if not os.path.exists(a.pack):
            return [f"--pack: no file {a.pack} ({DATA_COMMANDS['pack']})"]
        import gpu_pack
        held = gpu_pack.counts(a.pack)
        return [f"{a.pack}: the pack holds no clouds of --{flag.replace('_', '-')} ({DATA_COMMANDS['pack']})"
                for g, flag in PACK_GROUPS.items() if getattr(a, flag) > 0 and not held[g]]
    out = []

    def cached(mid, n=data.N_CLOUD):  # data.load_cloud's cache file
        return os.path.exists(os.path.join(data.CACHE_DIR, f"cloud_{mid}_{n}_{data.SEED}.npz"))
    if not all(cached(m) for m in data.TRAIN_IDS + data.VAL_IDS):
        out.append(f"the ABC clouds: not all cached in {data.CACHE_DIR} ({DATA_COMMANDS['abc']})")
    if a.dense > 0 and not all(cached(m, DENSE_POINTS) for m in data.TRAIN_IDS):
        out.append(f"--dense: the training ABC clouds at {DENSE_POINTS} points are not all cached "
                   f"({DATA_COMMANDS['dense']})")
    if a.synth_weight > 0:
        import synth
        if not synth.available("train"):
            out.append(f"--synth-weight: no synthetic train shapes cached in {synth.SYNTH_DIR} "
                       f"({DATA_COMMANDS['synth']})")
    if a.brep_weight > 0 or a.sheets_weight > 0:
        out += missing_brep(a)
    if a.server_patches > 0:
        import server_patches
        if not server_patches.available():
            out.append(f"--server-patches: no release binary {server_patches.BINARY} ({DATA_COMMANDS['server']})")
    return out


def training_data(a):
    """(training ABC clouds, validation clouds or None for the default ones, every training cloud, their sampling
    weights, the data tag, the corruption, the kNN-patch sampler, the BCE pos_weight) of parsed data arguments."""
    if a.pack:  # everything from the packed file: no caches, meshes or CAD kernel where it runs
        import gpu_pack
        packed = gpu_pack.load(a.pack)
        for line in gpu_pack.summary(a.pack):
            print(f"pack: {line}", flush=True)
        empty = [f"--{flag.replace('_', '-')}" for g, flag in PACK_GROUPS.items() if getattr(a, flag) > 0
                 and not packed[g]]
        if empty:
            sys.exit(f"{a.pack}: the pack holds no clouds of a group asked for: {', '.join(empty)} "
                     f"({DATA_COMMANDS['pack']})")
        abc, val_clouds = packed["abc"], packed["val"]
    else:
        abc, val_clouds = clouds_for(data.TRAIN_IDS), None
    groups = [(abc, 1.0)]
    if a.synth_weight > 0:
        groups.append((packed["synth"] if a.pack else synth_clouds("train"), a.synth_weight))
    if a.brep_weight > 0:
        groups.append((packed["brep"] if a.pack else brep_clouds("train"), a.brep_weight))
    if a.sheets_weight > 0:
        groups.append((packed["sheets"] if a.pack else brep_clouds("train", family="sheets"), a.sheets_weight))
    if a.dense > 0:
        groups.append((packed["dense"] if a.pack else [data.load_cloud(m, n=DENSE_POINTS) for m in data.TRAIN_IDS],
                       a.dense))
    groups[0] = (abc, 1.0 - sum(wt for _, wt in groups[1:]))
    clouds = [c for g, _ in groups for c in g]
    w = [wt / len(g) for g, wt in groups for _ in g]
    data_tag = "+".join(f"{len(g)}@{wt:.2f}" for g, wt in groups)
    data_tag += f" noise{a.noise}x{a.noise_max}h sparse{a.sparse}" + (f" scan{a.scan}" if a.scan else "")
    data_tag += (f" uneven{a.uneven}" if a.uneven else "") + (f" outliers{a.outliers}" if a.outliers else "")
    data_tag += (f" band{a.band_weight}" if a.band_weight != 1.0 else "") + (" ms" if a.multiscale else "")
    data_tag += f" server{a.server_patches}" if a.server_patches else ""
    corruption = data.Corruption(noise=a.noise, noise_max=a.noise_max, sparse=a.sparse, scan=a.scan,
                                 uneven=a.uneven, outliers=a.outliers)
    sampler = data.PatchSampler(clouds, P=a.P, seed=1000 + a.seed, rotate=True, weights=w, corruption=corruption,
                                band_weight=a.band_weight)
    lab = np.concatenate([c["sharp"] for c in abc])
    pos_weight = float(min(20.0, (1 - lab.mean()) / max(lab.mean(), 1e-6)))
    return abc, val_clouds, clouds, w, data_tag, corruption, sampler, pos_weight


def server_sampler(a, clouds, w, corruption, seed):
    """Patches cut by the server's own cover (`geoattn tile`) from whole clouds corrupted like the rest."""
    import server_patches
    if not server_patches.available():
        sys.exit(f"--server-patches needs the release binary {server_patches.BINARY} ({DATA_COMMANDS['server']})")
    return server_patches.ServerPatchSampler(clouds, P=a.P, seed=seed, weights=w, corruption=corruption,
                                             band_weight=a.band_weight)


def served_count(a):
    """How many patches of each batch the server's cover cuts (`--server-patches` of `--batch`)."""
    return int(round(a.batch * a.server_patches))


def training_batch(sampler, server, size, served):
    """(points, normals, sharp, weights) of `size` patches, the last `served` of them cut by the server's cover."""
    batch = sampler.sample_weighted(size - served)
    if served:
        batch = [np.concatenate(pair) for pair in zip(batch, server.sample_weighted(served))]
    return batch


HEADS = {"sharp-head": "head_sharp", "normals-head": "head_normals"}


def trained_parameters(net, head=None):
    """The parameters a run optimises: all, or one head's alone (`head`: a key of HEADS; the rest frozen, so no
    autograd graph is built through the trunk and the other head's outputs stay bit-identical)."""
    if head is None:
        return list(net.parameters())
    net.requires_grad_(False)
    module = getattr(net, HEADS[head])
    module.requires_grad_(True)
    return list(module.parameters())


def parameter_groups(net, trained, attention_lr_scale=1.0):
    """Adam's parameter groups, each with the multiple of the schedule's lr it runs at: everything at 1, or layer
    1's attention at `attention_lr_scale` (its selection must move much further than the rest, on its own loss)."""
    if attention_lr_scale == 1.0:
        return [{"params": trained, "lr_scale": 1.0}]
    attention = {id(p) for p in net.ec1.ga.parameters()}
    return [{"params": [p for p in trained if id(p) not in attention], "lr_scale": 1.0},
            {"params": [p for p in trained if id(p) in attention], "lr_scale": attention_lr_scale}]


def load_teachers(specs, device):
    """Frozen nets in inference mode, from `ARCH=CHECKPOINT` specs (--teacher), whose mean sharp probability the sharp
    targets are drawn towards."""
    teachers = []
    for spec in specs:
        arch, _, path = spec.partition("=")
        st = torch.load(path, map_location="cpu", weights_only=False)
        t = from_state(st, arch)
        t.load_state_dict(st["model"])
        teachers.append(t.to(device).eval().requires_grad_(False))
    return teachers


def distilled_targets(sharp, teachers, weight, pos_weight, points, net, inputs, device, bf16):
    """The sharp targets (1 - weight) x labels + weight x the teachers' mean sharp probability on the same patches:
    where noise leaves a point's label a toss-up, the labels alone pull every such point to 0 or 1 and the teachers'
    agreement says how likely each is. The teachers were trained with the same `pos_weight` BCE, whose optimum is
    the odds of sharp times pos_weight: their probabilities are taken back to the plain odds first, so that the
    student's BCE shifts them once, as it does the labels. A teacher with the student's inputs reuses them."""
    if not teachers or weight == 0:
        return sharp
    with torch.no_grad(), autocast(device, bf16):
        same = lambda t: (t.multiscale, t.offsets) == (net.multiscale, net.offsets)  # noqa: E731 (the same inputs)
        logits = [t(points, inputs if same(t) else t.inputs(points))[1].float() for t in teachers]
    p = torch.stack([torch.sigmoid(z - math.log(pos_weight)) for z in logits]).mean(0)
    return (1 - weight) * sharp + weight * p


def train_mode(net, head=None):
    """Everything in training mode, or (one head alone) the frozen trunk and other head in inference mode, so
    their BatchNorms use the running statistics the exported graph uses and are left unchanged."""
    net.train(head is None)
    if head is not None:
        getattr(net, HEADS[head]).train()


def run_dirs(run_dir=None):
    """(checkpoints, history, snapshots) directories of a run: train.py --run-dir's, or the default ones."""
    if run_dir is None:
        return CKPT_DIR, RUNS_DIR, SNAP_DIR
    return tuple(os.path.join(run_dir, d) for d in ("checkpoints", "runs", "snapshots"))


def save_ckpt(path, net, opt, step, sampler, wall, data_tag, init):
    """`init`: the weights the run started from, with what they were trained on (None for a run from scratch)."""
    tmp = path + ".tmp"
    torch.save({"model": net.state_dict(), "opt": opt.state_dict(), "step": step, "wall_s": wall,
                "np_rng": sampler.rng.bit_generator.state, "torch_rng": torch.get_rng_state(), "arch": net.arch,
                **net.shape_flags(), "data": data_tag, "init": init}, tmp)
    os.replace(tmp, path)


def argument_parser():
    """train.py's arguments (build.py checks recipes against them)."""
    ap = argparse.ArgumentParser()
    ap.add_argument("--arch", required=True, choices=["dgcnn", "ga"])
    ap.add_argument("--steps", type=int, default=2000, help="total steps (cosine schedule length)")
    ap.add_argument("--stop-at", type=int, default=None, help="exit after this step (resume later)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--max-minutes", type=float, default=1e9)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--val-every", type=int, default=100)
    ap.add_argument("--ckpt-every", type=int, default=50)
    ap.add_argument("--snap-every", type=int, default=250)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--name", default=None, help="run name: checkpoint and history file (default: the arch)")
    ap.add_argument("--run-dir", default=None,
                    help="keep the run's checkpoint, history and snapshots in DIR/checkpoints, DIR/runs and "
                         "DIR/snapshots instead of models/checkpoints, models/training/runs and the snapshot cache")
    ap.add_argument("--multiscale", action="store_true", help="k=32/64 input features and wide-normal head")
    ap.add_argument("--offsets", action="store_true",
                    help="with --multiscale: the centroid-offset inputs too (nets.centroid_offset)")
    ap.add_argument("--sharp-context", action="store_true",
                    help="the sharp head reads the max and mean of its 16 nearest points' shared features too")
    ap.add_argument("--attention-weight", type=float, default=0.0,
                    help="GA: weight of attention_loss (layer 1's selection told which neighbours share a face)")
    ap.add_argument("--attention-lr-scale", type=float, default=1.0,
                    help="GA: layer 1's attention at this multiple of the lr (with --attention-weight)")
    ap.add_argument("--init-from", default=None, help="start a new run from these (single-scale) weights")
    add_data_arguments(ap)
    ap.add_argument("--precision", choices=["auto", "bf16", "fp32"], default="auto",
                    help="bf16 autocast around the convolutions and MLPs, or float32; auto: bf16 where the device has it")
    ap.add_argument("--train-only", choices=["all", *HEADS], default="all",
                    help="sharp-head / normals-head: train that head alone on the frozen trunk in inference mode (the "
                         "features the server computes); the other head's outputs stay exactly those of the initial weights")
    ap.add_argument("--teacher", action="append", default=[], metavar="ARCH=CHECKPOINT",
                    help="a frozen net whose sharp probability, averaged over every --teacher, the sharp targets are "
                         "drawn towards (distillation; repeat for several)")
    ap.add_argument("--teacher-weight", type=float, default=0.5,
                    help="with --teacher: the teachers' share of the sharp targets (the labels' is the rest)")
    ap.add_argument("--device", choices=["cpu", "cuda"], default="cpu")
    return ap


def main(argv=None):
    ap = argument_parser()
    a = ap.parse_args(argv)
    if any(t.partition("=")[0] not in ("ga", "dgcnn") or not t.partition("=")[2] for t in a.teacher):
        ap.error("--teacher takes ARCH=CHECKPOINT, ARCH ga or dgcnn")
    device = torch.device(a.device)
    native = torch.cuda.is_bf16_supported() if device.type == "cuda" else native_bf16()
    bf16 = a.precision == "bf16" or (a.precision == "auto" and native)
    torch.set_num_threads(a.threads)
    torch.set_num_interop_threads(1)
    t_start = time.time()
    ckpt_dir, runs_dir, snap_dir = run_dirs(a.run_dir)
    os.makedirs(ckpt_dir, exist_ok=True); os.makedirs(runs_dir, exist_ok=True); os.makedirs(snap_dir, exist_ok=True)
    name = a.name or a.arch
    ckpt_path = os.path.join(ckpt_dir, f"{name}.pt")
    hist_path = os.path.join(runs_dir, f"{name}-history.csv")

    torch.manual_seed(a.seed)
    net = GeoNet(a.arch, multiscale=a.multiscale, offsets=a.offsets, sharp_context=a.sharp_context)
    init = None
    if a.init_from and not os.path.exists(ckpt_path):
        st = torch.load(a.init_from, map_location="cpu", weights_only=False)
        missing = [f for f, on in saved_flags(st).items() if on and not getattr(net, f)]
        if missing:  # a net cannot be narrowed: its weights would not fit
            sys.exit(f"{a.init_from} is a net with {', '.join(missing)}: pass "
                     + " ".join("--" + f.replace("_", "-") for f in missing))
        widen(st["model"], net)
        origin = data.trained_on(st)
        init = os.path.splitext(os.path.basename(a.init_from))[0] + (f" ({origin})" if origin else "")
        print(f"initialised from {a.init_from} (step {st.get('step')})", flush=True)
    net.to(device)
    head = None if a.train_only == "all" else a.train_only
    trained = trained_parameters(net, head)
    opt = torch.optim.Adam(parameter_groups(net, trained, a.attention_lr_scale), lr=a.lr)
    abc, val_clouds, clouds, w, data_tag, corruption, sampler, pos_weight = training_data(a)
    data_tag += f" {head}" if head else ""
    data_tag += " sharpctx" if a.sharp_context else ""
    if (a.attention_weight or a.attention_lr_scale != 1.0) and (a.arch != "ga" or head):
        ap.error("--attention-weight and --attention-lr-scale train GA's layer-1 attention: --arch ga, the whole net")
    data_tag += f" att{a.attention_weight:g}" if a.attention_weight else ""
    data_tag += f" attlr{a.attention_lr_scale:g}" if a.attention_lr_scale != 1.0 else ""
    teachers = load_teachers(a.teacher, device)
    if teachers:
        names = "+".join(os.path.splitext(os.path.basename(t.partition("=")[2]))[0] for t in a.teacher)
        data_tag += f" teach{a.teacher_weight:g}:{names}"
    step, wall = 0, 0.0
    if os.path.exists(ckpt_path):
        st = torch.load(ckpt_path, map_location="cpu", weights_only=False)
        if "opt" not in st:  # a finished run's weights, committed without the optimizer state
            sys.exit(f"{ckpt_path} holds weights only (step {st['step']}): nothing to resume; pick another --name")
        net.load_state_dict(st["model"]); opt.load_state_dict(st["opt"])
        step, wall, init = int(st["step"]), float(st["wall_s"]), st.get("init")
        sampler.rng.bit_generator.state = st["np_rng"]
        torch.set_rng_state(st["torch_rng"])
        if st.get("data") != data_tag:  # data mix changed at this resume: reseed deterministically from the step
            sampler.rng = np.random.default_rng(1000 + a.seed + step)
        print(f"resumed {name} at step {step} (wall {wall:.0f}s)", flush=True)
        drop_history_after(hist_path, step)
    served = served_count(a)
    # its open clouds are not checkpointed: a resumed run opens fresh ones, seeded by the step
    server = server_sampler(a, clouds, w, corruption, 2000 + a.seed + step) if served else None
    V, V_noisy = val_patches(P=a.P, clouds=val_clouds), val_patches(P=a.P, noise_h=VAL_NOISE_H, clouds=val_clouds)

    def validation():
        v = validate(net, V, pos_weight, bf16=bf16, device=device)
        v.update({k.replace("val_", "noisy_"): x
                  for k, x in validate(net, V_noisy, pos_weight, bf16=bf16, device=device).items()})
        return v
    new_hist = not os.path.exists(hist_path)
    hf = open(hist_path, "a", newline="")
    hw = csv.DictWriter(hf, FIELDS)
    if new_hist:
        hw.writeheader()
    print(f"{a.arch}: data {data_tag}, pos_weight {pos_weight:.2f}, target {a.steps} steps, {'bf16' if bf16 else 'float32'}", flush=True)
    if step == 0:
        hw.writerow({"step": 0, "wall_s": 0, "data": data_tag, **validation()}); hf.flush()
    train_mode(net, head)
    acc = np.zeros(3); nacc = 0; acc_att = 0.0
    stop = min(a.steps, a.stop_at or a.steps)
    while step < stop:
        if (time.time() - t_start) / 60 > a.max_minutes:
            print("max-minutes reached", flush=True)
            break
        t0 = time.time()
        lr = lr_at(step, a.steps, a.lr)
        for g in opt.param_groups:
            g["lr"] = lr * g.get("lr_scale", 1.0)
        X, N, S, W = (torch.from_numpy(x).to(device) for x in training_batch(sampler, server, a.batch, served))
        inputs = net.inputs(X)  # float32 whatever the autocast (kNN, local PCAs); the attention loss reads them too
        with autocast(device, bf16):
            n, s = net(X, inputs)
        S = distilled_targets(S, teachers, a.teacher_weight, pos_weight, X, net, inputs, device, bf16)
        ln, ls, ang = losses(n.float(), s.float(), N, S, pos_weight, W)
        loss = {None: ln + ls, "sharp-head": ls, "normals-head": ln}[head]
        if a.attention_weight:
            la = attention_loss(net, X, N, W, inputs)
            loss = loss + a.attention_weight * la
            acc_att += la.item()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(trained, 10.0)
        opt.step()
        step += 1
        wall += time.time() - t0
        acc += [loss.item(), ang.item(), ls.item()]; nacc += 1
        row = None
        if step % 10 == 0:
            row = {"step": step, "wall_s": round(wall, 1), "lr": f"{lr:.3g}", "loss": f"{acc[0]/nacc:.5f}",
                   "loss_normals": f"{acc[1]/nacc:.5f}", "loss_sharp": f"{acc[2]/nacc:.5f}", "data": data_tag}
            if a.attention_weight:
                print(f"step={step} loss_attention={acc_att / nacc:.4f}", flush=True)
            acc[:] = 0; nacc = 0; acc_att = 0.0
        if step % a.val_every == 0 or step == stop:
            v = validation()
            train_mode(net, head)
            row = {**(row or {"step": step, "wall_s": round(wall, 1), "data": data_tag}),
                   **{k: f"{x:.5f}" for k, x in v.items()}}
        if row:
            hw.writerow(row); hf.flush()
            print(" ".join(f"{k}={x}" for k, x in row.items()), f"step_s={time.time()-t0:.2f}", flush=True)
        if step % a.ckpt_every == 0 or step == stop:
            save_ckpt(ckpt_path, net, opt, step, sampler, wall, data_tag, init)
        if step % a.snap_every == 0:
            torch.save(weights_file(net, step), os.path.join(snap_dir, f"{name}_{step}.pt"))
    save_ckpt(ckpt_path, net, opt, step, sampler, wall, data_tag, init)
    print(f"done {name} at step {step}, wall {wall:.0f}s", flush=True)


if __name__ == "__main__":
    main()
