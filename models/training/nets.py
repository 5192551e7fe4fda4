"""DGCNN segmentation net and its Geometric-Attention variant, one shared trunk with two heads.

Input: raw patch coordinates [B,N,3]. In-graph: centre + unit-ball scaling, xyz kNN (k=16), local PCA features.
Per-point input features (20): xyz (3), n16 n16^T (6), n8 n8^T (6), sv16, sv8, normalised eigenvalues (3) of the
k=16 covariance; n16/n8 are the PCA normals over the 16 / 8 nearest neighbours. The n n^T encoding is invariant to
the arbitrary PCA sign. Normals head: n = normalize(n16 + A n16) with A a predicted 3x3 matrix (last layer zero-init:
the untrained net is exactly PCA, and the output is sign-equivariant in n16). Sharp head: one logit per point.

Multi-scale variant (`multiscale=True`): the same 20 features followed by 17 more from the 32 and 64 nearest
neighbours (n32 n32^T, n64 n64^T, sv32, sv64, eigenvalues of the k=64 covariance), and the normals head adds
B m, m = n64 turned to n16's side: noise that scatters 16 neighbours barely moves 64, and the head may lean on
the wide normal where the surface is flat and on n16 near edges. The extra inputs come last and B is a second
3x3 block of the last layer, so `widen` turns a trained single-scale net into a multi-scale one with the same
outputs (new weights zero) to fine-tune from.

Offset variant (`offsets=True`, multi-scale only): 6 more inputs, each point's offset from the centroid of its 16 and
of its 64 nearest neighbours, divided by that neighbourhood's RMS radius. Every PCA input above is blind to the side a
point is on (n nᵀ, eigenvalues): the two sides of a plate a few h thick share one neighbourhood and get the same
features, so layer 1's attention, which scores pairs from those features, cannot tell them apart. The offset points
away from the plate's mid-surface, opposite on its two sides (and out of a convex edge, into a concave one); on a
flat face it is near zero. Appended last, so `widen` adds them to a trained multi-scale net with its outputs unchanged.
"""
from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from pca_features import gather_neighbors, knn, local_pca, outer6

K = 16
IN_FEATS = 20
WIDE_K = 64
IN_FEATS_MULTISCALE = 37
OFFSET_KS = (16, WIDE_K)
IN_FEATS_OFFSETS = IN_FEATS_MULTISCALE + 3 * len(OFFSET_KS)
SHARED = 256
# The flags that set a GeoNet's shape, saved with its weights (`GeoNet.shape_flags`, `saved_flags`).
SHAPE_FLAGS = ("multiscale", "offsets", "sharp_context")


def normalize_patch(points):
    x = points.float()
    c = x - x.mean(dim=1, keepdim=True)
    s = c.norm(dim=-1).max(dim=1, keepdim=True)[0]
    return c / (s.unsqueeze(-1) + 1e-12)


def centroid_offset(xyz, idx, eps=1e-12):
    """(x_i - mean of its neighbours idx [B,N,k]) / the neighbourhood's RMS distance from that mean: [B,N,3]."""
    with torch.autocast(xyz.device.type, enabled=False):
        x = xyz.float()
        nb = gather_neighbors(x, idx)
        mean = nb.mean(dim=2)
        rms = ((nb - mean.unsqueeze(2)) ** 2).sum(-1).mean(-1, keepdim=True).sqrt()
        return (x - mean) / (rms + eps)


def input_features(xyz, idx, multiscale=False, offsets=False):
    """idx [B,N,>=16] (>= WIDE_K when multiscale) sorted by distance -> (features, n16, n64 or None)."""
    n16, sv16, eig16 = local_pca(xyz, idx[..., :16])
    n8, sv8, _ = local_pca(xyz, idx[..., :8])
    parts = [xyz, outer6(n16), outer6(n8), sv16, sv8, eig16]
    if not multiscale:
        return torch.cat(parts, dim=-1), n16, None
    n32, sv32, _ = local_pca(xyz, idx[..., :32])
    n64, sv64, eig64 = local_pca(xyz, idx[..., :WIDE_K])
    parts += [outer6(n32), outer6(n64), sv32, sv64, eig64]
    if offsets:
        parts += [centroid_offset(xyz, idx[..., :k]) for k in OFFSET_KS]
    return torch.cat(parts, dim=-1), n16, n64


def predicted_normal(a, n16, n64):
    """n = normalize((I + A) n16 [+ B m]), A, B the 3x3 blocks of a [B,N,9|18], m = n64 on n16's side.

    Each block is applied as a product and a sum over its rows' last axis, not a batched MatMul: exported to ONNX, a
    MatMul of [B,N,3,3] by [B,N,3,1] runs in ONNX Runtime as a thousand 3x3 products, one GEMM call each."""
    with torch.autocast(a.device.type, enabled=False):
        a = a if a.dtype == torch.float32 else a.float()  # no Cast node in an exported float32 graph
        A = a[..., :9].reshape(a.shape[0], a.shape[1], 3, 3)
        n = n16 + (A * n16.unsqueeze(-2)).sum(-1)
        if n64 is not None:
            m = n64 * torch.sign((n64 * n16).sum(-1, keepdim=True))
            Bm = a[..., 9:18].reshape(a.shape[0], a.shape[1], 3, 3)
            n = n + (Bm * m.unsqueeze(-2)).sum(-1)
        return n / (n.norm(dim=-1, keepdim=True) + 1e-12)


class BNAct(nn.Module):
    """BatchNorm over the last (channel) dim of any-rank input + LeakyReLU(0.2)."""

    def __init__(self, c):
        super().__init__()
        self.bn = nn.BatchNorm1d(c)

    def forward(self, x):
        s = x.shape
        return F.leaky_relu(self.bn(x.reshape(-1, s[-1])).reshape(s), 0.2)


class GeometricAttention(nn.Module):
    """Neighbour selection by top-k of log_softmax(SA) + log_softmax(PM), float32; returns idx and edge weights."""

    def __init__(self, c_in, c_sem=64):
        super().__init__()
        self.sem = nn.Sequential(nn.Linear(c_in, c_sem), nn.LeakyReLU(0.2), nn.Linear(c_sem, c_sem))
        self.q = nn.Linear(c_sem, c_sem, bias=False)
        self.k = nn.Linear(c_sem, c_sem, bias=False)
        self.scale = 1.0 / math.sqrt(c_sem)

    def _queries_keys(self, feat):
        f = F.normalize(self.sem(feat.float()), dim=-1)
        return self.q(f), self.k(f)

    def _pair_logits(self, q, kk, pos, idx):
        """SA_ij + PM_ij of each point i with the points j of idx [B,N,C]."""
        sa = (q.unsqueeze(2) * gather_neighbors(kk, idx)).sum(-1) * self.scale
        pm = -((gather_neighbors(pos, idx) - pos.unsqueeze(2)) ** 2).sum(-1)
        return sa + pm

    def forward(self, feat, pos, k):
        with torch.autocast(feat.device.type, enabled=False):
            q, kk = self._queries_keys(feat)
            pos = pos.float()
            with torch.no_grad():  # selection: float32 top-k of the GA logits, as the serving graph takes it
                # The top-k of log_softmax(SA) + log_softmax(PM) along a row is the top-k of SA + PM (each
                # log_softmax subtracts a per-row constant), and SA + PM + |x_i|^2 is one product of augmented
                # features: [q/sqrt(t), 2x_i, 1] . [k_j, x_j, -|x_j|^2]. Unsorted: what follows is symmetric in the k.
                sq = (pos * pos).sum(-1, keepdim=True)
                left = torch.cat([q * self.scale, 2.0 * pos, torch.ones_like(sq)], dim=-1)
                right = torch.cat([kk, pos, -sq], dim=-1)
                idx = torch.matmul(left, right.transpose(1, 2)).topk(k, dim=-1, sorted=False)[1]
            # Edge weights = softmax over the k chosen neighbours of the same GA logits. The log_softmax
            # normalisers are constant along a row, so they cancel in this softmax: recomputing only the chosen
            # SA_ij + PM_ij (with autograd) gives the identical value and gradient without an N x N backward.
            # mean 1; carries the gradient to q, k and the semantic branch
            w = F.softmax(self._pair_logits(q, kk, pos, idx), dim=-1) * k
        return idx, w

    def pair_scores(self, feat, pos, idx):
        """SA + PM of each point with the points idx [B,N,C], float32 and with autograd: the logits the selection
        ranks (up to each row's constant)."""
        with torch.autocast(feat.device.type, enabled=False):
            return self._pair_logits(*self._queries_keys(feat), pos.float(), idx)


class EdgeConv(nn.Module):
    """EdgeConv with the first layer factored: W1 x_j + (W2-W1) x_i computed per point, then gathered."""

    def __init__(self, c_in, c_out=64, n_layers=2, ga=False):
        super().__init__()
        self.lin_j = nn.Linear(c_in, c_out, bias=False)
        self.lin_i = nn.Linear(c_in, c_out)
        self.act1 = BNAct(c_out)
        self.rest = nn.ModuleList()
        for _ in range(n_layers - 1):
            self.rest.append(nn.Sequential(nn.Linear(c_out, c_out, bias=False)))
            self.rest.append(BNAct(c_out))
        self.ga = GeometricAttention(c_in) if ga else None

    def forward(self, x, pos, idx=None, k=K):
        w = None
        if self.ga is not None:
            idx, w = self.ga(x, pos, k)
        elif idx is None:
            idx = knn(pos, k)
        e = gather_neighbors(self.lin_j(x), idx) + self.lin_i(x).unsqueeze(2)   # B,N,k,C
        e = self.act1(e)
        for m in self.rest:
            e = m(e)
        if w is not None:
            e = e * w.unsqueeze(-1).to(e.dtype)
        return e.max(dim=2)[0]


def mlp_head(dims):
    layers = []
    for a, b in zip(dims[:-2], dims[1:-1]):
        layers += [nn.Linear(a, b, bias=False), BNAct(b)]
    layers.append(nn.Linear(dims[-2], dims[-1]))
    return nn.Sequential(*layers)


class GeoNet(nn.Module):
    def __init__(self, arch="dgcnn", k=K, c=64, emb=1024, multiscale=False, offsets=False, sharp_context=False):
        super().__init__()
        assert arch in ("dgcnn", "ga")
        assert multiscale or not offsets, "the offset inputs extend the multi-scale ones"
        self.arch, self.k, self.multiscale, self.offsets = arch, k, multiscale, offsets
        self.sharp_context = sharp_context
        ga = arch == "ga"
        self.ec1 = EdgeConv(IN_FEATS_OFFSETS if offsets else IN_FEATS_MULTISCALE if multiscale else IN_FEATS, c, 2, ga)
        self.ec2 = EdgeConv(c, c, 2, ga)
        self.ec3 = EdgeConv(c, c, 1, ga)
        self.emb = nn.Sequential(nn.Linear(3 * c, emb, bias=False), BNAct(emb))
        self.shared = nn.Sequential(nn.Linear(emb + 3 * c, SHARED, bias=False), BNAct(SHARED))
        self.head_normals = mlp_head([SHARED, 256, 128, 18 if multiscale else 9])
        self.head_sharp = mlp_head([3 * SHARED if sharp_context else SHARED, 256, 128, 1])
        nn.init.zeros_(self.head_normals[-1].weight)
        nn.init.zeros_(self.head_normals[-1].bias)

    def inputs(self, points):
        """What the trunk reads of raw patches [B,N,3]: (unit-ball xyz, its sorted kNN, input features, n16, n64)."""
        xyz = normalize_patch(points)
        idx = knn(xyz, WIDE_K if self.multiscale else self.k)
        return (xyz, idx, *input_features(xyz, idx, self.multiscale, self.offsets))

    def trunk(self, points, inputs=None):
        xyz, idx, feat, n16, n64 = self.inputs(points) if inputs is None else inputs
        x1 = self.ec1(feat, xyz, None if self.arch == "ga" else idx[..., :self.k], self.k)
        x2 = self.ec2(x1, x1, None, self.k)
        x3 = self.ec3(x2, x2, None, self.k)
        cat = torch.cat([x1, x2, x3], dim=-1)
        g = self.emb(cat).max(dim=1, keepdim=True)[0]
        # The shared layer of [g; x_i]: W [g; x_i] = W_g g + W_x x_i, W_g g once per patch, not once per point.
        w = self.shared[0].weight
        h = F.linear(cat, w[:, g.shape[-1]:]) + F.linear(g, w[:, :g.shape[-1]])
        return self.shared[1](h), n16, n64

    def layer1_attention(self, inputs, candidates=32):
        """GA layer 1's selection logits over each point's `candidates` nearest points of the patch (with autograd),
        and those points' indices [B,N,candidates]; `inputs` = self.inputs(points)."""
        assert self.arch == "ga"
        xyz, idx, feat = inputs[:3]
        near = knn(xyz, candidates) if candidates > idx.shape[-1] else idx[..., :candidates]
        return self.ec1.ga.pair_scores(feat, xyz, near), near

    def sharp_inputs(self, h, idx):
        """What the sharp head reads: h [B,N,C], or with `sharp_context` [h_i, max_j h_j, mean_j h_j] over the k
        nearest points in xyz (idx: the sorted xyz kNN, its first column the point itself)."""
        if not self.sharp_context:
            return h
        near = gather_neighbors(h, idx[..., :self.k])
        return torch.cat([h, near.max(dim=2)[0], near.mean(dim=2)], dim=-1)

    def forward(self, points, inputs=None):
        """(normals, sharp logits); `inputs`: self.inputs(points), where the caller has them already."""
        inputs = self.inputs(points) if inputs is None else inputs
        h, n16, n64 = self.trunk(points, inputs)
        s = self.head_sharp(self.sharp_inputs(h, inputs[1])).float().squeeze(-1)
        return predicted_normal(self.head_normals(h), n16, n64), s

    def shape_flags(self):
        return {f: getattr(self, f) for f in SHAPE_FLAGS}


def saved_flags(st):
    """The SHAPE_FLAGS of the net a checkpoint or weights file `st` holds (a flag it does not name is off)."""
    return {f: bool(st.get(f, False)) for f in SHAPE_FLAGS}


def weights_file(net, step):
    """What a weights-only file holds: the weights, their step and the net's shape flags."""
    return {"model": net.state_dict(), "step": step, **net.shape_flags()}


def from_state(st, arch):
    """The untrained GeoNet of `arch` whose shape a checkpoint's weights have (its SHAPE_FLAGS)."""
    return GeoNet(arch, **saved_flags(st))


def widened(state, like):
    """`state`'s tensors each copied into the leading block of `like`'s (larger or equal) shape, the rest zero."""
    out = dict(like)
    for name, t in state.items():
        new = torch.zeros_like(like[name])
        new[tuple(slice(0, d) for d in t.shape)] = t
        out[name] = new
    return out


def widen(state, net):
    """Load a state into a net with more inputs (single-scale into multi-scale, multi-scale into one with the offsets,
    a sharp head into one with context), `widened` to its shapes, so the widened net computes exactly what `state`
    did."""
    net.load_state_dict(widened(state, net.state_dict()))
    return net


def param_count(m):
    return sum(p.numel() for p in m.parameters())
