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
  Likewise a deeper EdgeConv without attention weights takes its last activation after the max over neighbours.
- The global feature's term of the shared layer: W [g; x_i] = W_g g + W_x x_i, with W_g g computed once per patch
  and broadcast instead of concatenating a copy of g to every point.
- The two heads' first layers, which read the same input, are one MatMul. With the sharp context, the sharp head's
  first layer W [h_i; max_j h_j; mean_j h_j] is that MatMul's W_h h_i plus W_max max_j h_j + sum_j (W_mean / k) h_j,
  added before the activation: the mean's product taken per point before the gather (it is linear), so the max and
  the sum reduce gathers of two different tensors, which the server fuses into one pass over the neighbour rows
  each (graph_rewrite.rs), never holding the k x C gathered features.
- The normal head's 3x3 corrections of the PCA normals are products and sums over the last axis, not a batched
  MatMul of 3x3 blocks.
- Feature-space kNN and attention top-k are unsorted (the max over neighbours and the softmax over them do not
  depend on order); the xyz kNN stays sorted because its leading columns are the smaller scales' neighbours.
- The local PCAs of all scales (k = 8, 16, 32, 64) run their power iteration as one batch, on the 6 unique entries
  of the symmetric 3 x 3 matrices, the products' factors picked by one MatMul with a 0/1 matrix: the features are
  bit-identical to pca_features.local_pca in PyTorch, and ONNX Runtime no longer runs a 3 x 3 GEMM per point,
  per scale and per iteration.
- Layer 1's attention edge weights are the softmax of the chosen scores themselves (TopK's values): they are
  SA + PM + |x_i|^2, and the row constant cancels. Only there: the unit-ball coordinates keep the expanded PM's
  float32 digits, the deeper layers' feature positions do not.
- Per-point and per-edge Linears run as 2-D [rows, C] products, activated before the result is reshaped back,
  which ONNX Runtime fuses with their bias and LeakyReLU into one Gemm.
- The xyz kNN may come from outside (`neighbours`, [B,N,k] int64, nearest first, each point itself first): the
  server's tiler answers it with a k-d tree in a fraction of what a sorted TopK over the N x N scores costs.
  Given the same neighbours, the function is the same.
"""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from nets import OFFSET_KS, WIDE_K, EdgeConv, GeoNet, centroid_offset, normalize_patch, predicted_normal
from pca_features import gather_neighbors, knn_scores, outer6, spectrum, unit_or_z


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


def _per_row(lin, x, act=False):
    """`lin` on the last axis of x (then the LeakyReLU if `act`), as one 2-D [rows, C] product: ONNX Runtime fuses
    a 2-D MatMul, its bias and a LeakyReLU that reads it directly into one Gemm, where a batched MatMul stays
    three passes over the tensor (a Reshape between the product and the activation keeps them apart)."""
    y = lin(x.reshape(-1, x.shape[-1]))
    return (_lrelu(y) if act else y).reshape(*x.shape[:-1], lin.out_features)


# M = [[a d e] [d b f] [e f c]] stored as its 6 unique entries (a, b, c, d, e, f): entry r of M M is
# sum_j M[ROW[r], j] M[j, COL[r]], i.e. sum_j m[_LEFT[r, j]] * m[_RIGHT[r, j]].
_SYM = [[0, 3, 4], [3, 1, 5], [4, 5, 2]]
_PAIRS = [(0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2)]
# Both factors of every term at once, as a product with a 0/1 matrix [6, 2 * 18] (exact: each output is one
# entry plus zeros), where a Gather along the last axis copies element by element.
_PICK = torch.zeros(6, 36)
for _r, (_i, _k) in enumerate(_PAIRS):
    for _j in range(3):
        _PICK[_SYM[_i][_j], 3 * _r + _j] = 1.0
        _PICK[_SYM[_j][_k], 18 + 3 * _r + _j] = 1.0


def _local_pca_scales(x, idx, ks, n_iter=8, eps=1e-12):
    """pca_features.local_pca at every k of `ks` (the first k columns of idx), the power iteration of all scales
    as one batch on the 6 unique entries of the symmetric 3 x 3 matrices: ONNX Runtime runs a batched MatMul of
    3 x 3 matrices as one GEMM call per matrix, thousands per patch. The same arithmetic up to float rounding;
    returns [(normal, sv, eig)] in the order of `ks`."""
    covs, trs = [], []
    for k in ks:
        nb = gather_neighbors(x, idx[..., :k])
        d = nb - nb.mean(dim=2, keepdim=True)
        C = torch.matmul(d.transpose(2, 3), d) / k
        covs.append(C)
        trs.append(C[..., 0, 0] + C[..., 1, 1] + C[..., 2, 2])
    C = torch.stack(covs, dim=2)                                       # B,N,S,3,3
    tr = torch.stack(trs, dim=2)                                       # B,N,S
    c6 = torch.stack([C[..., i, k] for i, k in _PAIRS], dim=-1)        # B,N,S,6
    m = torch.cat([tr.unsqueeze(-1) - c6[..., :3], -c6[..., 3:]], dim=-1)  # tr I - C
    for _ in range(n_iter):
        picked = torch.matmul(m, _PICK)
        m = (picked[..., :18] * picked[..., 18:]).reshape(*m.shape[:-1], 6, 3).sum(-1)
        t = m[..., 0] + m[..., 1] + m[..., 2]
        m = m / (t.unsqueeze(-1) + eps)
    M = m[..., torch.tensor(_SYM).reshape(-1)].reshape(*m.shape[:-1], 3, 3)
    # M is exactly symmetric: its rows are its columns, and a row is contiguous.
    cn = (M * M).sum(dim=-1)                                           # B,N,S,3 squared column norms
    j = cn.argmax(dim=-1, keepdim=True)
    col = torch.gather(M, 3, j.unsqueeze(-1).expand(*j.shape, 3)).squeeze(3)
    n = unit_or_z(col)
    Cn = (C * n.unsqueeze(-2)).sum(-1)
    sv, eig = spectrum(C, tr, (n * Cn).sum(-1), eps)
    return [(n[:, :, i], sv[:, :, i], eig[:, :, i]) for i in range(len(ks))]


def _input_features(xyz, idx, multiscale, offsets=False):
    """nets.input_features, its local PCAs as one batch (`_local_pca_scales`)."""
    if not multiscale:
        (n16, sv16, eig16), (n8, sv8, _) = _local_pca_scales(xyz, idx, (16, 8))
        return torch.cat([xyz, outer6(n16), outer6(n8), sv16, sv8, eig16], dim=-1), n16, None
    scales = _local_pca_scales(xyz, idx, (16, 8, 32, WIDE_K))
    (n16, sv16, eig16), (n8, sv8, _), (n32, sv32, _), (n64, sv64, eig64) = scales
    parts = [xyz, outer6(n16), outer6(n8), sv16, sv8, eig16, outer6(n32), outer6(n64), sv32, sv64, eig64]
    if offsets:
        parts += [centroid_offset(xyz, idx[..., :k]) for k in OFFSET_KS]
    return torch.cat(parts, dim=-1), n16, n64


class _Selection(nn.Module):
    """Geometric-attention neighbour selection and edge weights (see GeometricAttention in nets.py)."""

    def __init__(self, ga):
        super().__init__()
        self.sem = ga.sem
        self.q, self.k = ga.q, ga.k
        self.scale = ga.scale
        # Whether the positions are a patch's coordinates in the unit ball (layer 1), not learned features.
        self.unit_positions = False

    def forward(self, feat, pos, k):
        f = F.normalize(_per_row(self.sem[2], _per_row(self.sem[0], feat, act=True)), dim=-1)
        q, kk = _per_row(self.q, f) * self.scale, _per_row(self.k, f)
        sq = (pos * pos).sum(-1, keepdim=True)
        left = torch.cat([q, 2.0 * pos, torch.ones_like(sq)], dim=-1)
        right = torch.cat([kk, pos, -sq], dim=-1)
        scores = torch.matmul(left, right.transpose(1, 2))
        chosen, idx = scores.topk(k, dim=-1, sorted=False)
        if self.unit_positions:
            # The chosen scores are SA + PM + |x_i|^2, and the row constant cancels in the softmax. Positions in
            # the unit ball leave the expanded PM float32 digits to spare (|x|^2 <= 1 against score spreads of
            # 1e-2); deeper layers' feature positions (|x|^2 up to 1e4) do not.
            return idx, F.softmax(chosen, dim=-1) * k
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
            # knn_scores as one MatMul of augmented features [2 x, 1] . [x, -|x|^2]^T, without a pass over the
            # N x N scores to subtract |x_j|^2.
            sq = (pos * pos).sum(-1, keepdim=True)
            left = torch.cat([2.0 * pos, torch.ones_like(sq)], dim=-1)
            right = torch.cat([pos, -sq], dim=-1)
            idx = torch.matmul(left, right.transpose(1, 2)).topk(k, dim=-1, sorted=False)[1]
        xj = _per_row(self.lin_j, x)
        xi = _per_row(self.lin_i, x)
        if w is None and not self.rest:
            return _lrelu(gather_neighbors(xj, idx).max(dim=2)[0] + xi)
        e = _lrelu(gather_neighbors(xj, idx) + xi.unsqueeze(2))
        if w is None:
            # max_j act(z_j) = act(max_j z_j) (the LeakyReLU is increasing): the last activation runs on the
            # C channels of the max, not on k x C edge features.
            for lin in self.rest[:-1]:
                e = _per_row(lin, e, act=True)
            return _lrelu(_per_row(self.rest[-1], e).max(dim=2)[0])
        for lin in self.rest:
            e = _per_row(lin, e, act=True)
        return (e * w.unsqueeze(-1)).max(dim=2)[0]


class ServingNet(nn.Module):
    """points [B,N,3] (, neighbours [B,N,k] int64) -> (normals [B,N,3] unit, sharp_logit [B,N])."""

    def __init__(self, net: GeoNet):
        super().__init__()
        net = net.eval()
        self.arch, self.k, self.multiscale, self.offsets = net.arch, net.k, net.multiscale, net.offsets
        self.sharp_context = net.sharp_context
        self.ec1, self.ec2, self.ec3 = _EdgeConv(net.ec1), _EdgeConv(net.ec2), _EdgeConv(net.ec3)
        if self.ec1.select is not None:
            self.ec1.select.unit_positions = True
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
        own = first_n.in_features
        self.heads_first = nn.Linear(own, first_n.out_features + first_s.out_features)
        self.heads_first.weight.data = torch.cat([first_n.weight.data, first_s.weight.data[:, :own]])
        self.heads_first.bias.data = torch.cat([first_n.bias.data, first_s.bias.data])
        self.context_max = self.context_mean = None
        if self.sharp_context:
            w = first_s.weight.data
            self.context_max = nn.Linear(own, first_s.out_features, bias=False)
            self.context_max.weight.data = w[:, own:2 * own].clone()
            self.context_mean = nn.Linear(own, first_s.out_features, bias=False)
            self.context_mean.weight.data = w[:, 2 * own:] / net.k  # summed over the k neighbours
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
        feat, n16, n64 = _input_features(xyz, idx, self.multiscale, self.offsets)
        return self.from_features(feat, n16, n64, idx[..., :self.k] if self.reads_neighbours else None)

    @property
    def reads_neighbours(self):
        """Whether the net past its input features reads the xyz kNN: DGCNN's layer 1, and the sharp context."""
        return self.arch != "ga" or self.sharp_context

    def from_features(self, feat, n16, n64, idx):
        """The net past its input features: `feat` [B,N,F] (xyz first), the PCA normals n16 (and n64) the normals
        head corrects, and where `reads_neighbours` the xyz kNN idx [B,N,k]."""
        xyz = feat[..., :3]
        x1 = self.ec1(feat, xyz, None if self.arch == "ga" else idx, self.k)
        x2 = self.ec2(x1, x1, None, self.k)
        x3 = self.ec3(x2, x2, None, self.k)
        cat = torch.cat([x1, x2, x3], dim=-1)
        # max over points of act(W c + b) = act(max over points of W c + b). Computed as W c^T, so that the
        # max runs along the contiguous axis (ONNX Runtime reduces a strided axis several times slower).
        g = torch.matmul(self.emb.weight, cat.transpose(1, 2)).max(dim=-1)[0].unsqueeze(1)
        g = _lrelu(g + self.emb.bias)
        h = _lrelu(_per_row(self.shared_local, cat) + self.shared_global(g))
        if self.context_max is None:
            both = _per_row(self.heads_first, h, act=True)
            a, s = both[..., : self.split], both[..., self.split:]
        else:
            both = _per_row(self.heads_first, h)
            near_max = _per_row(self.context_max, gather_neighbors(h, idx).max(dim=2)[0])
            near_mean = gather_neighbors(_per_row(self.context_mean, h), idx).sum(dim=2)
            a = _lrelu(both[..., : self.split])
            s = _lrelu(both[..., self.split:] + near_max + near_mean)
        a = _per_row(self.normals_rest[1], _per_row(self.normals_rest[0], a, act=True))
        s = _per_row(self.sharp_rest[1], _per_row(self.sharp_rest[0], s, act=True)).squeeze(-1)
        return predicted_normal(a, n16, n64), s


def serving_inputs(points, neighbours, multiscale, offsets=False):
    """What a `FeaturesInput` graph takes for raw patches `points` [B,N,3] and their xyz kNN `neighbours`
    [B,N,>=k] (nearest first): (`features` [B,N,F], `pca_normals` [B,N,3|6]). The reference of the server's
    own computation (src/geometry/patch_features.rs)."""
    xyz = normalize_patch(points)
    feat, n16, n64 = _input_features(xyz, neighbours, multiscale, offsets)
    return feat, (n16 if n64 is None else torch.cat([n16, n64], dim=-1))


class FeaturesInput(nn.Module):
    """A ServingNet whose input features come from outside: (features [B,N,F], pca_normals [B,N,3|6]
    (, neighbours [B,N,k] int64 where the net reads them: DGCNN's layer 1, the sharp context)) -> (normals,
    sharp_logit), the function of `serving(points, neighbours)` for the inputs `serving_inputs(points, neighbours)`
    gives. The local PCAs are
    thousands of 3 x 3 problems, elementwise work that a graph runtime runs op by op; the server computes them per
    point in one pass."""

    def __init__(self, serving: ServingNet):
        super().__init__()
        self.serving = serving

    @property
    def takes_neighbours(self):
        return self.serving.reads_neighbours

    def forward(self, features, pca_normals, neighbours=None):
        n16 = pca_normals[..., :3]
        n64 = pca_normals[..., 3:6] if self.serving.multiscale else None
        return self.serving.from_features(features, n16, n64, neighbours)


def max_abs_difference(net: GeoNet, points: torch.Tensor) -> tuple[float, float]:
    """Largest |difference| of (normals up to sign, logits) between `net` and its ServingNet on `points`."""
    with torch.no_grad():
        n0, s0 = net.eval()(points)
        n1, s1 = ServingNet(net)(points)
    sign = torch.sign((n0 * n1).sum(-1, keepdim=True))
    return float((n0 - sign * n1).abs().max()), float((s0 - s1).abs().max())

