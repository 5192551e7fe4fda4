"""In-graph local PCA with ONNX-exportable ops only (no eigh): used identically in training and export.

For each point: covariance C of its k nearest neighbours, normal = eigenvector of the smallest eigenvalue obtained
by power iteration by repeated squaring of M = tr(C) I - C (whose largest eigenvector is C's smallest), surface
variation sv = n^T C n / tr C and the three normalised eigenvalues (from the invariants of C).
"""
from __future__ import annotations

import torch


def knn_scores(x):
    """[B,N,C] -> [B,N,N] scores 2 x_i.x_j - |x_j|^2 (= -|x_i-x_j|^2 + |x_i|^2), float32, one matmul."""
    x = x.float()
    sq = (x * x).sum(-1)
    return 2.0 * torch.matmul(x, x.transpose(1, 2)) - sq.unsqueeze(1)


def knn(x, k):
    """Indices [B,N,k] of the k nearest neighbours (self included), float32 TopK, sorted by distance."""
    with torch.autocast(x.device.type, enabled=False):
        return knn_scores(x).topk(k, dim=-1)[1]


def gather_neighbors(x, idx):
    """x [B,N,C], idx [B,N,k] -> [B,N,k,C]."""
    B, N, C = x.shape
    k = idx.shape[-1]
    base = (torch.arange(B, device=x.device) * N).view(B, 1, 1)
    flat = (idx + base).reshape(-1)
    return x.reshape(B * N, C)[flat].reshape(B, N, k, C)


def local_pca(x, idx, n_iter=8, eps=1e-12):
    """x [B,N,3] float32 (normalised coords), idx [B,N,k].

    Returns normal [B,N,3] (unit, arbitrary sign), sv [B,N,1], eig [B,N,3] (λ0<=λ1<=λ2, divided by tr C).
    """
    with torch.autocast(x.device.type, enabled=False):
        x = x.float()
        nb = gather_neighbors(x, idx)                      # B,N,k,3
        d = nb - nb.mean(dim=2, keepdim=True)
        C = torch.matmul(d.transpose(2, 3), d) / idx.shape[-1]   # B,N,3,3
        tr = C[..., 0, 0] + C[..., 1, 1] + C[..., 2, 2]     # B,N
        eye = torch.eye(3, dtype=x.dtype, device=x.device)
        M = tr[..., None, None] * eye - C
        for _ in range(n_iter):
            M = torch.matmul(M, M)
            t = M[..., 0, 0] + M[..., 1, 1] + M[..., 2, 2]
            M = M / (t[..., None, None] + eps)
        # column of largest norm (M is symmetric rank~1: every column is parallel to the eigenvector)
        cn = (M * M).sum(dim=-2)                           # B,N,3 squared column norms
        j = cn.argmax(dim=-1, keepdim=True)                # B,N,1
        col = torch.gather(M.transpose(-1, -2), 2, j.unsqueeze(-1).expand(-1, -1, 1, 3)).squeeze(2)
        n = unit_or_z(col)
        Cn = torch.matmul(C, n.unsqueeze(-1)).squeeze(-1)
        l0 = (n * Cn).sum(-1)                              # smallest eigenvalue
        sv, eig = spectrum(C, tr, l0, eps)
        return n, sv, eig


def unit_or_z(col):
    """The eigenvector column normalised, or +z where the power iteration left nothing (a degenerate patch)."""
    fallback = torch.zeros_like(col)
    fallback[..., 2] = 1.0
    nrm = col.norm(dim=-1, keepdim=True)
    return torch.where(nrm > 1e-20, col / nrm.clamp_min(1e-30), fallback)


def spectrum(C, tr, l0, eps=1e-12):
    """Covariances C [..., 3, 3] with traces tr and smallest eigenvalues l0 [...] -> (sv [..., 1], normalised
    eigenvalues [..., 3], ascending, in [0, 1])."""
    trc = tr.clamp_min(eps)
    sv = (l0 / trc).clamp(0, 1).unsqueeze(-1)
    # remaining eigenvalues: λ1+λ2 = tr-λ0, λ1λ2 = e2 - λ0(λ1+λ2), e2 = (tr^2 - tr(C^2))/2
    trC2 = (C * C).sum(dim=(-1, -2))
    e2 = 0.5 * (tr * tr - trC2)
    s = tr - l0
    p = e2 - l0 * s
    disc = (s * s - 4 * p).clamp_min(0).sqrt()
    l1 = 0.5 * (s - disc)
    l2 = 0.5 * (s + disc)
    eig = torch.stack([l0, l1, l2], dim=-1) / trc.unsqueeze(-1)
    return sv, eig.clamp(0, 1)


def outer6(n):
    """Sign-invariant encoding of a unit vector: the 6 unique entries of n n^T. [.., 3] -> [.., 6]."""
    x, y, z = n[..., 0], n[..., 1], n[..., 2]
    return torch.stack([x * x, y * y, z * z, x * y, x * z, y * z], dim=-1)
