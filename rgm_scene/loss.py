"""Supervision of the soft assignment C~: ground-truth node correspondences and the focal / CE loss.

Ground-truth rule: apply T_gt to the src nodes; a src node i and a tgt node j match when each is
the other's nearest neighbour and their distance is below ``gt_match_radius``. Everything else goes
to the slack: an unmatched src node i to [i, m], an unmatched tgt node j to [n, j].
"""
from __future__ import annotations

from typing import Optional, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from scipy.spatial import cKDTree

from rgm_scene.config import LossConfig
from rgm_scene.data.transforms import check_cloud

_EPS = 1e-7  # probabilities are clamped to [eps, 1 - eps] before the logs


def gt_node_correspondences(src_nodes, tgt_nodes, T, radius: float) -> np.ndarray:
    """Mutual nearest neighbours under T closer than radius.

    src_nodes (n, 3), tgt_nodes (m, 3) metres; T (4, 4) maps src into tgt; radius metres.
    Returns (K, 2) int64 [src index, tgt index], sorted by src index; one-to-one by construction.
    """
    src = check_cloud(src_nodes, "src_nodes")
    tgt = check_cloud(tgt_nodes, "tgt_nodes")
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise ValueError(f"T must be a finite (4, 4) transform, got shape {T.shape}")
    if not radius > 0:
        raise ValueError(f"radius must be > 0 metres, got {radius}")
    moved = src @ T[:3, :3].T + T[:3, 3]
    d_st, nn_st = cKDTree(tgt).query(moved, k=1)
    _, nn_ts = cKDTree(moved).query(tgt, k=1)
    i = np.arange(len(src))
    keep = (nn_ts[nn_st] == i) & (d_st < radius)
    return np.stack([i[keep], nn_st[keep]], 1).astype(np.int64)


def gt_assignment(corr, n: int, m: int, device=None) -> torch.Tensor:
    """Target matrix (n+1, m+1) float32 torch tensor (on ``device``) for (K, 2) correspondences.

    [i, j] = 1 for each match; an unmatched src row i has [i, m] = 1; an unmatched tgt column j has
    [n, j] = 1; the slack-slack corner [n, m] is 0.
    """
    corr = torch.as_tensor(np.asarray(corr.cpu() if isinstance(corr, torch.Tensor) else corr))
    if corr.numel() == 0:
        corr = corr.reshape(0, 2)
    if corr.dim() != 2 or corr.shape[1] != 2:
        raise ValueError(f"corr must be (K, 2), got shape {tuple(corr.shape)}")
    if corr.is_floating_point():
        raise ValueError("corr must hold integer indices")
    if n < 1 or m < 1:
        raise ValueError(f"n and m must be >= 1, got n={n}, m={m}")
    corr = corr.long()
    if len(corr) and (corr.min() < 0 or corr[:, 0].max() >= n or corr[:, 1].max() >= m):
        raise ValueError(f"corr indices out of range for n={n}, m={m}")
    if len(torch.unique(corr[:, 0])) != len(corr) or len(torch.unique(corr[:, 1])) != len(corr):
        raise ValueError("corr must be one-to-one (a src or tgt index appears twice)")
    gt = torch.zeros((n + 1, m + 1), dtype=torch.float32)
    gt[corr[:, 0], corr[:, 1]] = 1.0
    gt[:n, m] = 1.0 - gt[:n, :m].sum(1)
    gt[n, :m] = 1.0 - gt[:n, :m].sum(0)
    return gt.to(device) if device is not None else gt


def pad_assignments(gts: Sequence[torch.Tensor], n_max: Optional[int] = None, m_max: Optional[int] = None):
    """Batch per-pair targets (n_i+1, m_i+1) to match a padded C~ (B, n_max+1, m_max+1).

    The slack stays last, as in the padded C~: row n_i of a target goes to row n_max, column m_i to
    column m_max. Returns (gt (B, n_max+1, m_max+1), valid (B, n_max+1, m_max+1) bool: real rows
    including the slack row times real columns including the slack column).
    """
    if len(gts) == 0:
        raise ValueError("pad_assignments needs at least one target")
    ns = [g.shape[0] - 1 for g in gts]
    ms = [g.shape[1] - 1 for g in gts]
    n_max = max(ns) if n_max is None else n_max
    m_max = max(ms) if m_max is None else m_max
    if n_max < max(ns) or m_max < max(ms):
        raise ValueError("n_max / m_max smaller than a target")
    out = gts[0].new_zeros((len(gts), n_max + 1, m_max + 1))
    valid = torch.zeros(out.shape, dtype=torch.bool, device=out.device)
    for b, (g, n, m) in enumerate(zip(gts, ns, ms)):
        rows = list(range(n)) + [n_max]
        cols = list(range(m)) + [m_max]
        r = torch.tensor(rows, device=out.device)[:, None]
        c = torch.tensor(cols, device=out.device)[None, :]
        out[b, r, c] = g
        valid[b, r, c] = True
    return out, valid


def focal_loss(C: torch.Tensor, gt: torch.Tensor, valid_mask: Optional[torch.Tensor] = None,
               alpha: float = 0.25, gamma: float = 2.0) -> torch.Tensor:
    """Focal loss on soft assignments (scalar).

    C: (B, n+1, m+1) probabilities (clamped to [1e-7, 1 - 1e-7]); gt: same shape, 0/1;
    valid_mask: same shape bool (default all), e.g. from :func:`pad_assignments`.
    Per entry: matches -alpha (1 - p)^gamma log p, non-matches -(1 - alpha) p^gamma log(1 - p).
    The slack-slack corner [n, m] is always excluded (Sinkhorn leaves it unconstrained).
    Reduction: per batch element, the sum over valid entries divided by the number of valid
    positive entries (at least 1), then the mean over the batch.
    """
    if C.dim() == 2:
        C, gt = C[None], gt[None]
        valid_mask = None if valid_mask is None else valid_mask[None]
    if C.dim() != 3 or gt.shape != C.shape:
        raise ValueError(f"C and gt must both be (B, n+1, m+1), got {tuple(C.shape)} and {tuple(gt.shape)}")
    if valid_mask is None:
        valid_mask = torch.ones(C.shape, dtype=torch.bool, device=C.device)
    elif valid_mask.shape != C.shape or valid_mask.dtype != torch.bool:
        raise ValueError("valid_mask must be a bool tensor shaped like C")
    if not 0.0 < alpha < 1.0 or gamma < 0:
        raise ValueError(f"need 0 < alpha < 1 and gamma >= 0, got alpha={alpha}, gamma={gamma}")
    valid_mask = valid_mask.clone()
    valid_mask[:, -1, -1] = False
    p = C.clamp(_EPS, 1.0 - _EPS)
    gt = gt.to(C.dtype)
    pos = -alpha * (1.0 - p).pow(gamma) * torch.log(p)
    neg = -(1.0 - alpha) * p.pow(gamma) * torch.log1p(-p)
    per = gt * pos + (1.0 - gt) * neg
    w = valid_mask.to(C.dtype)
    total = (per * w).sum((1, 2))
    num_pos = (gt * w).sum((1, 2)).clamp(min=1.0)
    return (total / num_pos).mean()


def matching_loss(C: torch.Tensor, gt: torch.Tensor, cfg: LossConfig,
                  valid_mask: Optional[torch.Tensor] = None) -> torch.Tensor:
    """Loss chosen by cfg.type: 'focal' (cfg.alpha, cfg.gamma) or 'ce' (alpha 0.5, gamma 0, i.e.
    half the binary cross-entropy). Same shapes and reduction as :func:`focal_loss`."""
    if cfg.type == "focal":
        return focal_loss(C, gt, valid_mask, alpha=cfg.alpha, gamma=cfg.gamma)
    if cfg.type == "ce":
        return focal_loss(C, gt, valid_mask, alpha=0.5, gamma=0.0)
    raise ValueError(f"unknown loss type {cfg.type!r} (expected 'focal' or 'ce')")


def feature_loss(src_feats: torch.Tensor, tgt_feats: torch.Tensor, corr, temperature: float = 0.1) -> torch.Tensor:
    """Symmetric InfoNCE on superpoint features of the ground-truth matches (scalar).

    src_feats (n, D), tgt_feats (m, D) float; corr (K, 2) int [src index, tgt index]; temperature > 0.
    Cosine similarities / temperature; each matched src node classifies its tgt partner among all m
    tgt nodes, and vice versa; the mean of the two cross-entropies. No match: 0 (still in the graph).
    """
    if src_feats.dim() != 2 or tgt_feats.dim() != 2 or src_feats.shape[1] != tgt_feats.shape[1]:
        raise ValueError(f"feature_loss needs (n, D) and (m, D) features, got {tuple(src_feats.shape)} "
                         f"and {tuple(tgt_feats.shape)}")
    if not temperature > 0:
        raise ValueError(f"temperature must be > 0, got {temperature}")
    corr = torch.as_tensor(np.asarray(corr), dtype=torch.long, device=src_feats.device).reshape(-1, 2)
    if len(corr) == 0:
        return 0.0 * (src_feats.sum() + tgt_feats.sum())
    x = F.normalize(src_feats, dim=1)
    y = F.normalize(tgt_feats, dim=1)
    to_tgt = x[corr[:, 0]] @ y.T / temperature
    to_src = y[corr[:, 1]] @ x.T / temperature
    return 0.5 * (F.cross_entropy(to_tgt, corr[:, 1]) + F.cross_entropy(to_src, corr[:, 0]))
