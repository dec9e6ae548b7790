"""Supervision of the soft assignment C~: ground-truth node correspondences and the focal / CE loss.

Ground-truth rule (the paper gives none for superpoints): apply T_gt to the src nodes; a src node i
and a tgt node j match when each is the other's nearest neighbour and their distance is below
``gt_match_radius``; then the same rule once more among the nodes left unmatched (the paper's rule
for objects). The loss covers the real n x m entries (the paper); the slack row and column, where
an unmatched src node i has its positive at [i, m] and an unmatched tgt node j at [n, j], are
supervised only with ``loss.supervise_slack``. Unmatched pairs closer than ``loss.ignore_radius``
are left out of the loss.
"""
from __future__ import annotations

from typing import Optional, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from rgm_scene.spatial import kdtree

from rgm_scene.config import LossConfig
from rgm_scene.geometry import check_cloud

def _moved_nodes(src_nodes, tgt_nodes, T):
    """(src under T, tgt), both (n, 3) / (m, 3) float64 metres, after checking the inputs."""
    src = check_cloud(src_nodes, "src_nodes")
    tgt = check_cloud(tgt_nodes, "tgt_nodes")
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise ValueError(f"T must be a finite (4, 4) transform, got shape {T.shape}")
    return src.astype(np.float64) @ T[:3, :3].T + T[:3, 3], tgt.astype(np.float64)


def _mutual_nearest(moved, tgt, src_idx, tgt_idx, radius):
    """Mutual nearest neighbours closer than radius among moved[src_idx] and tgt[tgt_idx];
    returns (src indices, tgt indices) into the full arrays."""
    d, nn = kdtree(tgt[tgt_idx]).query(moved[src_idx], k=1)
    _, back = kdtree(moved[src_idx]).query(tgt[tgt_idx], k=1)
    keep = (back[nn] == np.arange(len(src_idx))) & (d < radius)
    return src_idx[keep], tgt_idx[nn[keep]]


def gt_node_correspondences(src_nodes, tgt_nodes, T, radius: float) -> np.ndarray:
    """Mutual nearest neighbours under T closer than radius, then a second round of the same rule
    among the nodes the first round left unmatched.

    src_nodes (n, 3), tgt_nodes (m, 3) metres; T (4, 4) maps src into tgt; radius metres.
    Returns (K, 2) int64 [src index, tgt index], sorted by src index; one-to-one by construction.
    """
    moved, tgt = _moved_nodes(src_nodes, tgt_nodes, T)
    if not radius > 0:
        raise ValueError(f"radius must be > 0 metres, got {radius}")
    si, ti = _mutual_nearest(moved, tgt, np.arange(len(moved)), np.arange(len(tgt)), radius)
    rest_s, rest_t = np.setdiff1d(np.arange(len(moved)), si), np.setdiff1d(np.arange(len(tgt)), ti)
    if len(rest_s) and len(rest_t):
        si2, ti2 = _mutual_nearest(moved, tgt, rest_s, rest_t, radius)
        si, ti = np.concatenate([si, si2]), np.concatenate([ti, ti2])
    order = np.argsort(si, kind="stable")
    return np.stack([si[order], ti[order]], 1).astype(np.int64)


def gt_ignored_pairs(src_nodes, tgt_nodes, T, radius: float, corr) -> np.ndarray:
    """Node pairs the loss ignores: closer than radius under T and not a ground-truth match.

    src_nodes (n, 3), tgt_nodes (m, 3) metres; T (4, 4) maps src into tgt; radius metres (0 = none
    ignored); corr (K, 2) int [src index, tgt index], the matches. Returns (L, 2) int64 [src, tgt],
    sorted by src then tgt index.
    """
    moved, tgt = _moved_nodes(src_nodes, tgt_nodes, T)
    if not radius >= 0:
        raise ValueError(f"radius must be >= 0 metres, got {radius}")
    if radius == 0:
        return np.zeros((0, 2), np.int64)
    near = kdtree(moved).sparse_distance_matrix(kdtree(tgt), radius, output_type="ndarray")
    pairs = np.stack([near["i"], near["j"]], 1).astype(np.int64)[near["v"] < radius]
    corr = np.asarray(corr, dtype=np.int64).reshape(-1, 2)
    # Pair keys i * m + j: membership of a pair in corr in one vectorised test.
    m = len(tgt)
    pairs = pairs[~np.isin(pairs[:, 0] * m + pairs[:, 1], corr[:, 0] * m + corr[:, 1])]
    return pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]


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


def pad_assignments(gts: Sequence[torch.Tensor], n_max: Optional[int] = None, m_max: Optional[int] = None,
                    ignored: Optional[Sequence] = None):
    """Batch per-pair targets (n_i+1, m_i+1) to match a padded C~ (B, n_max+1, m_max+1).

    The slack stays last, as in the padded C~: row n_i of a target goes to row n_max, column m_i to
    column m_max. ignored: optional per-pair (L_i, 2) int [src, tgt] pairs (gt_ignored_pairs) to
    leave out of the loss. Returns (gt (B, n_max+1, m_max+1), valid (B, n_max+1, m_max+1) bool:
    real rows including the slack row times real columns including the slack column, minus the
    ignored pairs; the slack column stays valid on every real row, which is how the loss counts
    the real source nodes).
    """
    if len(gts) == 0:
        raise ValueError("pad_assignments needs at least one target")
    if ignored is not None and len(ignored) != len(gts):
        raise ValueError(f"ignored needs one (L, 2) array per target: {len(ignored)} for {len(gts)}")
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
        if ignored is not None and len(ignored[b]):
            ign = torch.as_tensor(np.asarray(ignored[b]), dtype=torch.long, device=out.device).reshape(-1, 2)
            if ign.min() < 0 or ign[:, 0].max() >= n or ign[:, 1].max() >= m:
                raise ValueError(f"ignored pairs of target {b} out of range for n={n}, m={m}")
            if bool(g[ign[:, 0], ign[:, 1]].any()):
                raise ValueError(f"ignored pairs of target {b} include a ground-truth match")
            valid[b, ign[:, 0], ign[:, 1]] = False
    return out, valid


def focal_terms(log_p: torch.Tensor, target: torch.Tensor, alpha: float = 0.25, gamma: float = 2.0) -> torch.Tensor:
    """Per-entry focal loss from log-probabilities (same shape as log_p, no reduction).

    log_p: any shape, log C~ values (<= 0 where C~ is a probability); target: same shape, 0/1.
    Positives -alpha (1 - p)^gamma log p, negatives -(1 - alpha) p^gamma log(1 - p), with
    log(1 - p) = log(-expm1(log p)). log p itself is never clamped, so a positive has a gradient
    however small p is. Where 1 - p is not representable (log p > -eps of the dtype, p within
    1.2e-7 of 1 in float32) the negative term uses log p = -eps instead of giving inf; 1 - p is
    floored at 0 in the focal factor, since 'ot' slack entries can exceed 1 by the Sinkhorn residual.
    """
    if not 0.0 < alpha < 1.0 or gamma < 0:
        raise ValueError(f"need 0 < alpha < 1 and gamma >= 0, got alpha={alpha}, gamma={gamma}")
    eps = torch.finfo(log_p.dtype).eps
    target = target.to(log_p.dtype)
    p = log_p.exp()
    one_minus_p = (-torch.expm1(log_p)).clamp(min=0.0)
    log_1mp = torch.log(-torch.expm1(log_p.clamp(max=-eps)))
    if gamma == 0:   # x^0 has a NaN gradient at x = 0 in torch
        pos, neg = -alpha * log_p, -(1.0 - alpha) * log_1mp
    else:
        pos = -alpha * one_minus_p.pow(gamma) * log_p
        neg = -(1.0 - alpha) * p.pow(gamma) * log_1mp
    return torch.where(target > 0, pos, neg)


def matching_loss(log_C: torch.Tensor, gt: torch.Tensor, cfg: LossConfig,
                  valid_mask: Optional[torch.Tensor] = None) -> torch.Tensor:
    """Focal (cfg.alpha, cfg.gamma) or CE (alpha 0.5, gamma 0: half the binary cross-entropy) loss
    on the head's log C~ (scalar).

    log_C: (B, n+1, m+1) (or (n+1, m+1)) log C~, slack last, as out["log_C"][-1] of the head;
    gt: same shape 0/1 (gt_assignment / pad_assignments); valid_mask: same shape bool from
    pad_assignments (default all valid), whose slack column marks the real source rows.
    Entries: the valid real n x m ones, plus the valid slack row and column if
    cfg.supervise_slack; never the slack-slack corner (Sinkhorn leaves it free).
    Reduction (as the reference code): the sum over the batch's supervised entries divided by the
    number of real source nodes in the batch.
    """
    if log_C.dim() == 2:
        log_C, gt = log_C[None], gt[None]
        valid_mask = None if valid_mask is None else valid_mask[None]
    if log_C.dim() != 3 or gt.shape != log_C.shape:
        raise ValueError(f"log_C and gt must both be (B, n+1, m+1), got {tuple(log_C.shape)} and {tuple(gt.shape)}")
    if valid_mask is None:
        valid_mask = torch.ones(log_C.shape, dtype=torch.bool, device=log_C.device)
    elif valid_mask.shape != log_C.shape or valid_mask.dtype != torch.bool:
        raise ValueError("valid_mask must be a bool tensor shaped like log_C")
    if cfg.type == "focal":
        alpha, gamma = cfg.alpha, cfg.gamma
    elif cfg.type == "ce":
        alpha, gamma = 0.5, 0.0
    else:
        raise ValueError(f"unknown loss type {cfg.type!r} (expected 'focal' or 'ce')")
    real = valid_mask[:, :-1, :-1]
    # Sinkhorn's last step normalises the real columns, so real entries of log C~ are <= 0; a
    # positive one means probabilities were passed instead.
    if bool((log_C[:, :-1, :-1][real] > 1e-6).any()):
        raise ValueError("matching_loss takes log C~ (the head's out['log_C'][-1]), not C~")
    supervised = valid_mask.clone()
    supervised[:, -1, -1] = False
    if not cfg.supervise_slack:
        supervised[:, -1, :] = False
        supervised[:, :, -1] = False
    per = focal_terms(log_C, gt, alpha, gamma)
    total = torch.where(supervised, per, torch.zeros((), dtype=per.dtype, device=per.device)).sum()
    num_src = valid_mask[:, :-1, -1].sum().clamp(min=1)
    return total / num_src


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


def batch_targets(out: dict, transforms, radius: float, ignore_radius: float = 0.0):
    """Ground-truth matrices for a padded batch: (B, n+1, m+1) gt, its valid-entry mask (without
    the unmatched pairs closer than ignore_radius metres), and the per-pair node matches
    ((K_b, 2) int64 each). Slack sits last, as in the head's padded C~."""
    gts, corrs, ignored = [], [], []
    for b in range(len(out["src_nodes"])):
        src = out["src_nodes"][b].detach().cpu().numpy()
        tgt = out["tgt_nodes"][b].detach().cpu().numpy()
        corr = gt_node_correspondences(src, tgt, transforms[b], radius)
        gts.append(gt_assignment(corr, len(src), len(tgt)))
        corrs.append(corr)
        ignored.append(gt_ignored_pairs(src, tgt, transforms[b], ignore_radius, corr))
    gt, valid = pad_assignments(gts, out["mask_src"].shape[1], out["mask_tgt"].shape[1], ignored)
    device = out["C"].device
    return gt.to(device), valid.to(device), corrs
