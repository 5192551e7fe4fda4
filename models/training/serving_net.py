"""The inference graph of a trained GeoNet: the same function, rewritten exactly for speed, both heads at once.

`ServingNet(net)` takes a trained `nets.GeoNet` (its weights are copied, not shared) and computes the same outputs
as `net.eval()(points)`, up to float rounding, with these rewrites (each one an identity of real arithmetic):

- BatchNorm folded into the Linear before it (eval mode: BN is a per-channel affine map). EdgeConv's first layer is
  already per-point factored (W_j x_j + W_i x_i, gathered afterwards), so the fold scales both factors.
- Geometric-attention selection: the top-k of log_softmax(SA) + log_softmax(PM) along a row is the top-k of
  SA + PM, because each log_softmax only subtracts a per-row constant. SA + PM is one MatMul of augmented features
  [q/sqrt(t), 2 x, 1] . [k, x, -|x|^2]^T (PM's own row constant -|x_i|^2 cancels too), followed by TopK.
- A single-layer EdgeConv without attention weights: max_j act(a_j + b_i) = act(max_j a_j + b_i), because the
  LeakyReLU is increasing and b_i does not depend on j: the max is taken over C channels, not k x C edge features.
- The global feature's term of the shared layer: W [g; x_i] = W_g g + W_x x_i, with W_g g computed once per patch
  and broadcast instead of concatenating a copy of g to every point.
- The two heads' first layers, which read the same input, are one MatMul.
- Feature-space kNN and attention top-k are unsorted (the max over neighbours and the softmax over them do not
  depend on order); the xyz kNN stays sorted because its leading columns are the smaller scales' neighbours.
- The xyz kNN may come from outside (`neighbours`, [B,N,k] int64, nearest first, each point itself first): the
  server's tiler answers it with a k-d tree in a fraction of what a sorted TopK over the N x N scores costs.
  Given the same neighbours, the function is the same.
"""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from nets import WIDE_K, EdgeConv, GeoNet, input_features, normalize_patch, predicted_normal
from pca_features import gather_neighbors, knn_scores


def _bn_affine(bn: nn.BatchNorm1d):
    s = bn.weight / torch.sqrt(bn.running_var + bn.eps)
    return s, bn.bias - bn.running_mean * s


def _fold(linear: nn.Linear, bnact) -> nn.Linear:
    """Linear followed by BNAct's BatchNorm -> one Linear (the activation stays outside)."""
    s, t = _bn_affine(bnact.bn)
    out = nn.Linear(linear.in_features, linear.out_features, bias=True)
    b = linear.bias if linear.bias is not None else torch.zeros(linear.out_features)
    out.weight.data = linear.weight.data * s[:, None]
    out.bias.data = b.data * s + t
    return out


def _lrelu(x):
    return F.leaky_relu(x, 0.2)


def _per_row(lin, x):
    """`lin` on the last axis of x, as one 2-D [rows, C] product: ONNX Runtime fuses a 2-D MatMul, its bias and a
    following LeakyReLU into one Gemm, where a batched MatMul stays three passes over the tensor."""
    return lin(x.reshape(-1, x.shape[-1])).reshape(*x.shape[:-1], lin.out_features)


class _Selection(nn.Module):
    """Geometric-attention neighbour selection and edge weights (see GeometricAttention in nets.py)."""

    def __init__(self, ga):
        super().__init__()
        self.sem = ga.sem
        self.q, self.k = ga.q, ga.k
        self.scale = ga.scale

    def forward(self, feat, pos, k):
        f = F.normalize(_per_row(self.sem[2], _lrelu(_per_row(self.sem[0], feat))), dim=-1)
        q, kk = _per_row(self.q, f) * self.scale, _per_row(self.k, f)
        sq = (pos * pos).sum(-1, keepdim=True)
        left = torch.cat([q, 2.0 * pos, torch.ones_like(sq)], dim=-1)
        right = torch.cat([kk, pos, -sq], dim=-1)
        scores = torch.matmul(left, right.transpose(1, 2))
        idx = scores.topk(k, dim=-1, sorted=False)[1]
        # Edge weights from the chosen pairs, computed as training does (a difference, not the expanded form
        # whose cancellation would lose the float32 digits the softmax needs).
        sa_k = (q.unsqueeze(2) * gather_neighbors(kk, idx)).sum(-1)
        d = gather_neighbors(pos, idx) - pos.unsqueeze(2)
        pm_k = -(d * d).sum(-1)
        return idx, F.softmax(sa_k + pm_k, dim=-1) * k


class _EdgeConv(nn.Module):
    def __init__(self, ec: EdgeConv):
        super().__init__()
        s, t = _bn_affine(ec.act1.bn)
        self.lin_j = nn.Linear(ec.lin_j.in_features, ec.lin_j.out_features, bias=False)
        self.lin_j.weight.data = ec.lin_j.weight.data * s[:, None]
        self.lin_i = nn.Linear(ec.lin_i.in_features, ec.lin_i.out_features)
        self.lin_i.weight.data = ec.lin_i.weight.data * s[:, None]
        self.lin_i.bias.data = ec.lin_i.bias.data * s + t
        self.rest = nn.ModuleList(_fold(ec.rest[i][0], ec.rest[i + 1]) for i in range(0, len(ec.rest), 2))
        self.select = _Selection(ec.ga) if ec.ga is not None else None

    def forward(self, x, pos, idx, k):
        w = None
        if self.select is not None:
            idx, w = self.select(x, pos, k)
        elif idx is None:
            idx = knn_scores(pos).topk(k, dim=-1, sorted=False)[1]
        xj = _per_row(self.lin_j, x)
        xi = _per_row(self.lin_i, x)
        if w is None and not self.rest:
            return _lrelu(gather_neighbors(xj, idx).max(dim=2)[0] + xi)
        e = _lrelu(gather_neighbors(xj, idx) + xi.unsqueeze(2))
        for lin in self.rest:
            e = _lrelu(_per_row(lin, e))
        if w is not None:
            e = e * w.unsqueeze(-1)
        return e.max(dim=2)[0]


class ServingNet(nn.Module):
    """points [B,N,3] (, neighbours [B,N,k] int64) -> (normals [B,N,3] unit, sharp_logit [B,N])."""

    def __init__(self, net: GeoNet):
        super().__init__()
        net = net.eval()
        self.arch, self.k, self.multiscale = net.arch, net.k, net.multiscale
        self.ec1, self.ec2, self.ec3 = _EdgeConv(net.ec1), _EdgeConv(net.ec2), _EdgeConv(net.ec3)
        self.emb = _fold(net.emb[0], net.emb[1])
        shared = _fold(net.shared[0], net.shared[1])
        emb = net.emb[0].out_features
        self.shared_global = nn.Linear(emb, shared.out_features, bias=False)
        self.shared_global.weight.data = shared.weight.data[:, :emb].clone()
        self.shared_local = nn.Linear(shared.in_features - emb, shared.out_features)
        self.shared_local.weight.data = shared.weight.data[:, emb:].clone()
        self.shared_local.bias.data = shared.bias.data.clone()
        hn, hs = net.head_normals, net.head_sharp
        first_n, first_s = _fold(hn[0], hn[1]), _fold(hs[0], hs[1])
        self.split = first_n.out_features
        self.heads_first = nn.Linear(first_n.in_features, first_n.out_features + first_s.out_features)
        self.heads_first.weight.data = torch.cat([first_n.weight.data, first_s.weight.data])
        self.heads_first.bias.data = torch.cat([first_n.bias.data, first_s.bias.data])
        self.normals_rest = nn.ModuleList([_fold(hn[2], hn[3]), hn[4]])
        self.sharp_rest = nn.ModuleList([_fold(hs[2], hs[3]), hs[4]])
        for p in self.parameters():
            p.requires_grad_(False)

    @property
    def neighbours_k(self):
        """Columns of the xyz kNN the net reads (the `neighbours` input's last dimension)."""
        return WIDE_K if self.multiscale else self.k

    def forward(self, points, neighbours=None):
        xyz = normalize_patch(points)
        idx = neighbours if neighbours is not None else knn_scores(xyz).topk(self.neighbours_k, dim=-1)[1]
        feat, n16, n64 = input_features(xyz, idx, self.multiscale)
        x1 = self.ec1(feat, xyz, None if self.arch == "ga" else idx[..., :self.k], self.k)
        x2 = self.ec2(x1, x1, None, self.k)
        x3 = self.ec3(x2, x2, None, self.k)
        cat = torch.cat([x1, x2, x3], dim=-1)
        # max over points of act(W c + b) = act(max over points of W c + b). Computed as W c^T, so that the
        # max runs along the contiguous axis (ONNX Runtime reduces a strided axis several times slower).
        g = torch.matmul(self.emb.weight, cat.transpose(1, 2)).max(dim=-1)[0].unsqueeze(1)
        g = _lrelu(g + self.emb.bias)
        h = _lrelu(_per_row(self.shared_local, cat) + self.shared_global(g))
        both = _lrelu(_per_row(self.heads_first, h))
        a = both[..., : self.split]
        s = both[..., self.split:]
        a = _per_row(self.normals_rest[1], _lrelu(_per_row(self.normals_rest[0], a)))
        s = _per_row(self.sharp_rest[1], _lrelu(_per_row(self.sharp_rest[0], s))).squeeze(-1)
        return predicted_normal(a, n16, n64), s


def max_abs_difference(net: GeoNet, points: torch.Tensor) -> tuple[float, float]:
    """Largest |difference| of (normals up to sign, logits) between `net` and its ServingNet on `points`."""
    with torch.no_grad():
        n0, s0 = net.eval()(points)
        n1, s1 = ServingNet(net)(points)
    sign = torch.sign((n0 * n1).sum(-1, keepdim=True))
    return float((n0 - sign * n1).abs().max()), float((s0 - s1).abs().max())

