"""SC2-PCR: a training-free consensus estimator from second-order spatial compatibility
(Chen, Sun, Yang, Tao, "SC2-PCR", CVPR 2022), written from the paper's description.

Two correspondences (x_i, y_i), (x_j, y_j) of a rigid motion keep their length:
| ||x_i - x_j|| - ||y_i - y_j|| | is small for two inliers, so

    first order   C_ij  = 1 if | ||x_i - x_j|| - ||y_i - y_j|| | < d_thr (i != j), else 0
    second order  SC2_ij = C_ij * sum_k C_ik C_kj     (how many correspondences fit both)

Inliers form a dense block of SC2; an outlier is compatible with few others, and the product
with C removes the chance agreements that the first order alone lets through. The estimator:

1. seeds: score_i = sum_j SC2_ij; a correspondence whose score is the largest within nms_radius
   (src space) is a local maximum; the seed_ratio * K best local maxima are the seeds;
2. each seed grows in two stages: the k1 correspondences with the largest SC2 with the seed, then
   among those the k2 with the largest second-order score inside the set (C restricted to the k1);
3. each consensus set's weights: the leading eigenvector of its own SC2 matrix (local spectral
   matching); a weighted SVD per set gives one hypothesis, all seeds in one batched call;
4. the hypothesis with the most inliers (residual < inlier_distance) over all K correspondences;
5. refine_iterations rounds of weighted SVD on its inliers, weights 1 / (1 + (r / inlier_distance)^2),
   kept while the truncated squared residual does not grow (see _refine).

There is no random step: the same input gives the same result on every call; C and SC2 are
integer-valued and exact in float32 (K < 2^24), so seeds and consensus sets are the same on every
device and thread count, and only the float rounding of the SVDs can differ.

Memory: C is held as a (K, K) bool matrix (K^2 bytes: 1 MB at 1,000, 100 MB at 10,000), made
symmetric block by block; SC2 is never stored whole but made in blocks of at most ``block`` rows
and columns (float32 (block, K) and (K, block) operands), so the peak is about
K^2 + 8 K block + 4 block^2 bytes plus the (seeds, k1, k1) local matrices: about 190 MB at
K = 10,000 with the default block of 1,024.
Time: about 1.65 K^3 flops at 4 row blocks (SC2's row sums over the upper block triangle,
then the seed_ratio * K seeds' rows), tending to 1.4 K^3 with many blocks.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np
import torch

from rgm_scene.estimators import (_as_pairs, _centred, _hypothesis_coeffs, _residual_features, _uncentred,
                                  weighted_svd_torch)

# Relative size of the second principal spread below which a point set is treated as collinear
# (or coincident): the rotation about its line is then not determined.
_DEGENERATE_RATIO = 1e-5


@dataclass(frozen=True)
class SC2Params:
    """SC2-PCR's settings; the defaults are the paper's 3DMatch / 3DLoMatch values (its released
    config_3DMatch.json and config_3DLoMatch.json: d_thre 0.1, inlier_threshold 0.1, ratio 0.2,
    k1 30, k2 20, nms_radius 0.1, num_iterations 10). Distances in metres."""
    d_thr: float = 0.1
    inlier_distance: float = 0.1
    seed_ratio: float = 0.2
    nms_radius: float = 0.1
    k1: int = 30
    k2: int = 20
    refine_iterations: int = 10

    def check(self, where: str = "sc2") -> "SC2Params":
        for name in ("d_thr", "inlier_distance"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"{where}: {name} must be a positive number of metres, got {v!r}")
        if not (np.isfinite(self.nms_radius) and self.nms_radius >= 0):
            raise ValueError(f"{where}: nms_radius must be >= 0 metres, got {self.nms_radius!r}")
        if not (0.0 < self.seed_ratio <= 1.0):
            raise ValueError(f"{where}: seed_ratio must be in (0, 1], got {self.seed_ratio!r}")
        if int(self.k2) != self.k2 or self.k2 < 3:
            raise ValueError(f"{where}: k2 must be an integer >= 3, got {self.k2!r}")
        if int(self.k1) != self.k1 or self.k1 < self.k2:
            raise ValueError(f"{where}: k1 must be an integer >= k2 ({self.k2}), got {self.k1!r}")
        if int(self.refine_iterations) != self.refine_iterations or self.refine_iterations < 0:
            raise ValueError(f"{where}: refine_iterations must be an integer >= 0, got {self.refine_iterations!r}")
        return self


@dataclass
class SC2Result:
    """transform (4, 4) float64 src -> tgt; inliers: how many correspondences it brings within
    inlier_distance; seeds: hypotheses scored; best_seed: the index (into the input) of the seed
    whose hypothesis won."""
    transform: np.ndarray
    inliers: int
    seeds: int
    best_seed: int


def _compatibility(X: torch.Tensor, Y: torch.Tensor, d_thr: float, block: int) -> torch.Tensor:
    """(K, K) bool first-order compatibility of centred (K, 3) float32 clouds, diagonal False,
    made in row blocks so that no float (K, K) matrix exists."""
    K = X.shape[0]
    C = torch.empty(K, K, dtype=torch.bool, device=X.device)
    for r in range(0, K, block):
        s = slice(r, min(r + block, K))
        d = torch.cdist(X[s], X)
        d.sub_(torch.cdist(Y[s], Y)).abs_()   # in place: the elementwise passes cost more than cdist
        C[s] = d < d_thr
    # Row blocks round differently, so a pair on the threshold could differ from its mirror;
    # the SC2 code below relies on C being exactly symmetric. Block by block: no second (K, K).
    for r in range(0, K, block):
        rs = slice(r, min(r + block, K))
        for c in range(r, K, block):
            cs = slice(c, min(c + block, K))
            both = C[rs, cs] & C[cs, rs].T
            C[rs, cs] = both
            C[cs, rs] = both.T
    idx = torch.arange(K, device=X.device)
    C[idx, idx] = False
    return C


def _sc2_rows(C: torch.Tensor, rows: torch.Tensor, block: int) -> torch.Tensor:
    """SC2[rows] (R, K) float32 of the bool compatibility C (K, K), from R x K and K x block float
    blocks."""
    K = C.shape[0]
    R = rows.shape[0]
    out = torch.empty(R, K, dtype=torch.float32, device=C.device)
    for r in range(0, R, block):
        Cr = C[rows[r:r + block]]
        left = Cr.float()
        for c in range(0, K, block):
            cs = slice(c, min(c + block, K))
            out[r:r + block, cs] = (left @ C[:, cs].float()) * Cr[:, cs]
    return out


def _sc2_row_sums(C: torch.Tensor, block: int) -> torch.Tensor:
    """(K,) float32 row sums of SC2 for the bool compatibility C (K, K). SC2 is symmetric, so
    only the blocks on and above the diagonal are made (about 5/8 of the products at 4 blocks);
    an off-diagonal block's column sums are the row sums of its mirror. ``block`` is capped at
    K / 4 (at least 64 rows) for that saving."""
    K = C.shape[0]
    b = max(64, min(block, -(-K // 4)))
    out = torch.zeros(K, dtype=torch.float32, device=C.device)
    starts = range(0, K, b)
    for r in starts:
        rs = slice(r, min(r + b, K))
        left = C[rs].float()
        for c in starts:
            if c < r:
                continue
            cs = slice(c, min(c + b, K))
            # C[:, cs] is C[cs].T (C symmetric): converting rows is a contiguous copy and the
            # transposed operand costs the product nothing, half the time of the column slice
            part = (left @ C[cs].float().T) * C[rs, cs]
            out[rs] += part.sum(1)
            if c > r:
                out[cs] += part.sum(0)
    return out


def _local_maxima(X: torch.Tensor, score: torch.Tensor, radius: float, block: int) -> torch.Tensor:
    """(K,) bool: score_i >= score_j for every j with ||x_i - x_j|| < radius (non-maximum
    suppression in src space; equal scores are all kept)."""
    K = X.shape[0]
    keep = torch.empty(K, dtype=torch.bool, device=X.device)
    for r in range(0, K, block):
        s = slice(r, min(r + block, K))
        near = torch.cdist(X[s], X) < radius
        nb_max = torch.where(near, score[None, :], torch.full_like(score, -1.0)[None, :]).amax(1)
        keep[s] = score[s] >= nb_max
    return keep


def _rank_desc(values: torch.Tensor, k: int) -> torch.Tensor:
    """Indices of the k largest entries of each row of integer-valued ``values`` (..., n), in
    [0, 2^53 / (n + 1)), ties to the lower index. topk's order among equal values is not
    specified, so the index is folded into a float64 key that has no ties."""
    n = values.shape[-1]
    key = values.double() * (n + 1) + (n - 1 - torch.arange(n, device=values.device, dtype=torch.float64))
    return torch.topk(key, k, dim=-1, sorted=True).indices


def _local_sc2(Cs: torch.Tensor) -> torch.Tensor:
    """(B, k, k) float first-order compatibility of B sets -> their (B, k, k) second order."""
    return Cs * (Cs @ Cs)


def _leading_eigenvector(M: torch.Tensor, iterations: int = 20) -> torch.Tensor:
    """(B, k, k) symmetric non-negative -> (B, k) non-negative leading eigenvectors, unit sum, by
    power iteration from the uniform vector (a zero matrix keeps the uniform vector)."""
    v = torch.full(M.shape[:2], 1.0 / M.shape[1], dtype=M.dtype, device=M.device)
    for _ in range(iterations):
        w = (M @ v[..., None])[..., 0]
        s = w.sum(1, keepdim=True)
        v = torch.where(s > 0, w / s.clamp_min(torch.finfo(M.dtype).tiny), v)
    return v


def _spread_ok(P: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """(B, k, 3) points with (B, k) weights -> (B,) bool: their weighted covariance has a second
    eigenvalue above _DEGENERATE_RATIO^2 of the first (not collinear, not coincident)."""
    wn = w / w.sum(1, keepdim=True).clamp_min(torch.finfo(w.dtype).tiny)
    c = (wn[..., None] * P).sum(1, keepdim=True)
    D = P - c
    cov = (D * wn[..., None]).transpose(1, 2) @ D
    ev = torch.linalg.eigvalsh(cov)                               # ascending
    return (ev[:, 1] > (_DEGENERATE_RATIO ** 2) * ev[:, 2]) & (ev[:, 2] > 0) & (w > 0).sum(1).ge(3)


@torch.no_grad()
def sc2_pcr(src_pts, tgt_pts, params: Optional[SC2Params] = None, device=None,
            block: int = 1024, seed_block: int = 256) -> SC2Result:
    """SC2-PCR on putative correspondences src_pts[k] <-> tgt_pts[k] (see the module docstring).

    src_pts, tgt_pts: (K, 3) numpy arrays or torch tensors, metres, K >= 3. params: SC2Params
    (default: the paper's 3DMatch values). device: where the work runs (default: the input
    tensor's device, else CPU). block: rows / columns of the SC2 blocks (memory, see the module
    docstring); seed_block: seeds whose consensus sets are grown and fitted together.
    Returns SC2Result; ValueError when the transform is not determined (fewer than 3
    correspondences, or every consensus set collinear or coincident).
    """
    p = (params or SC2Params()).check()
    _as_pairs(src_pts, tgt_pts, 3, "sc2")
    # Centred, so that float32 distances and residuals keep millimetres for indoor scenes.
    Xc64, Yc64, Xc, Yc, cx, cy, device = _centred(src_pts, tgt_pts, device)
    K = Xc64.shape[0]
    k1, k2 = min(int(p.k1), K), min(int(p.k2), K)
    k2 = min(k2, k1)

    C = _compatibility(Xc, Yc, p.d_thr, block)
    score = _sc2_row_sums(C, block)
    maxima = torch.nonzero(_local_maxima(Xc, score, p.nms_radius, block))[:, 0]
    n_seeds = max(1, min(len(maxima), int(p.seed_ratio * K)))
    seeds = maxima[_rank_desc(score[maxima], n_seeds)]

    phi, thr = _residual_features(Xc, Yc, p.inlier_distance)
    best = (-1, None, -1)                    # (inliers, (4, 4) centred transform, seed)
    any_ok = False
    for b in range(0, n_seeds, seed_block):
        sb = seeds[b:b + seed_block]
        B = sb.shape[0]
        rows = _sc2_rows(C, sb, block)                            # (B, K)
        rows[torch.arange(B, device=device), sb] = K              # above any SC2 value: the seed is in its own set
        set1 = _rank_desc(rows, k1)                               # (B, k1), the seed first
        C1 = C[set1[:, :, None], set1[:, None, :]].float()        # (B, k1, k1)
        local = _local_sc2(C1)[:, 0]                              # second order with the seed
        local[:, 0] = k1
        set2 = torch.gather(set1, 1, _rank_desc(local, k2))       # (B, k2)
        C2 = C[set2[:, :, None], set2[:, None, :]].double()
        w = _leading_eigenvector(_local_sc2(C2))                  # (B, k2)
        Xs, Ys = Xc64[set2], Yc64[set2]
        T = weighted_svd_torch(Xs, Ys, w)
        ok = _spread_ok(Xs, w) & _spread_ok(Ys, w) & torch.isfinite(T).flatten(1).all(1)
        if not bool(ok.any()):
            continue
        any_ok = True
        R, t = T[:, :3, :3].float(), T[:, :3, 3].float()
        counts = (_hypothesis_coeffs(R, t) @ phi < thr).sum(1)
        counts = torch.where(ok, counts, torch.full_like(counts, -1))
        j = int(torch.argmax(counts))                             # first maximum on ties
        if int(counts[j]) > best[0]:
            best = (int(counts[j]), T[j], int(sb[j]))
    if not any_ok:
        raise ValueError("sc2: every consensus set is collinear or coincident; the transform is "
                         "not determined")
    count, T, best_seed = best
    T, count = _refine(Xc64, Yc64, T, p)
    return SC2Result(_uncentred(T[:3, :3], T[:3, 3], cx, cy), count, n_seeds, best_seed)


def _refine(X: torch.Tensor, Y: torch.Tensor, T: torch.Tensor, p: SC2Params):
    """Reweighted least squares from T (4, 4) float64 on centred (K, 3) float64 X, Y: each round
    refits by weighted SVD on the residuals r < inlier_distance with weights
    1 / (1 + (r / inlier_distance)^2). A round is kept while the truncated squared residual
    sum min(r^2, inlier_distance^2) does not grow; not the inlier count, which a hypothesis bent
    towards one outlier just inside the threshold would win over the accurate fit of the others.
    Rounds stop when one is rejected, its inliers are degenerate, or it does not move.
    Returns (T, its inlier count)."""
    tau = p.inlier_distance

    def residuals(T):
        return (X @ T[:3, :3].T + T[:3, 3] - Y).norm(dim=1)

    r = residuals(T)
    cost = float(r.clamp_max(tau).square().sum())
    for _ in range(int(p.refine_iterations)):
        inl = r < tau
        if int(inl.sum()) < 3:
            break
        w = 1.0 / (1.0 + (r[inl] / tau) ** 2)
        if not bool(_spread_ok(X[inl][None], w[None])[0] and _spread_ok(Y[inl][None], w[None])[0]):
            break
        T2 = weighted_svd_torch(X[inl][None], Y[inl][None], w[None])[0]
        if not bool(torch.isfinite(T2).all()):
            break
        r2 = residuals(T2)
        cost2 = float(r2.clamp_max(tau).square().sum())
        if cost2 > cost:
            break
        done = torch.allclose(T2, T, rtol=0.0, atol=1e-12)   # converged
        T, r, cost = T2, r2, cost2
        if done:
            break
    return T, int((r < tau).sum())


def sc2(src_pts, tgt_pts, params: Optional[SC2Params] = None, device=None) -> np.ndarray:
    """:func:`sc2_pcr`'s transform: (4, 4) float64 mapping src (K, 3) into tgt (K, 3), metres."""
    return sc2_pcr(src_pts, tgt_pts, params, device).transform
