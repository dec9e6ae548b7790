"""Rigid transform estimators from putative correspondences: RANSAC (Open3D or batched torch) and
weighted SVD (Kabsch without scale, numpy and differentiable torch).

All transforms are (4, 4) float64 mapping src into tgt: tgt ~ R @ src + t.
"""
import math
from typing import Optional

import numpy as np
import torch

_BACKENDS = ("torch", "open3d")


def _as_pairs(src_pts, tgt_pts, min_k: int, name: str):
    """Validate corresponding (K, 3) arrays (numpy or torch); returns them unchanged in type."""
    shapes = []
    for label, p in (("src_pts", src_pts), ("tgt_pts", tgt_pts)):
        shape = tuple(p.shape) if hasattr(p, "shape") else np.shape(p)
        if len(shape) != 2 or shape[1] != 3:
            raise ValueError(f"{name}: {label} must have shape (K, 3), got {shape}")
        shapes.append(shape)
    if shapes[0][0] != shapes[1][0]:
        raise ValueError(f"{name}: src_pts and tgt_pts must have the same number of correspondences, "
                         f"got {shapes[0][0]} and {shapes[1][0]}")
    if shapes[0][0] < min_k:
        raise ValueError(f"{name}: needs at least {min_k} correspondences, got {shapes[0][0]}")
    for label, p in (("src_pts", src_pts), ("tgt_pts", tgt_pts)):
        finite = torch.isfinite(p).all().item() if isinstance(p, torch.Tensor) else np.isfinite(np.asarray(p, np.float64)).all()
        if not finite:
            raise ValueError(f"{name}: {label} contains NaN or infinite values")


def _to_numpy64(p) -> np.ndarray:
    if isinstance(p, torch.Tensor):
        return p.detach().to("cpu", torch.float64).numpy()
    return np.asarray(p, dtype=np.float64)


def _compose(R, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def _centred(src_pts, tgt_pts, device):
    """(K, 3) correspondences on ``device`` (None: the input tensor's, else CPU), each cloud centred
    on its mean in float64: (Xc64, Yc64, their float32 copies Xc, Yc, means cx, cy, device)."""
    if device is None:
        device = src_pts.device if isinstance(src_pts, torch.Tensor) else torch.device("cpu")
    device = torch.device(device)
    X = torch.as_tensor(src_pts).to(device=device, dtype=torch.float64)
    Y = torch.as_tensor(tgt_pts).to(device=device, dtype=torch.float64)
    cx, cy = X.mean(0), Y.mean(0)
    Xc64, Yc64 = X - cx, Y - cy
    return Xc64, Yc64, Xc64.float(), Yc64.float(), cx, cy, device


def _uncentred(R: torch.Tensor, t: torch.Tensor, cx: torch.Tensor, cy: torch.Tensor) -> np.ndarray:
    """The (4, 4) float64 transform of the original clouds from a centred fit Yc ~ R Xc + t."""
    R = R.cpu().numpy()
    t = t.cpu().numpy()
    cx, cy = cx.cpu().numpy(), cy.cpu().numpy()
    # Centred fit Yc ~ R Xc + t  =>  Y ~ R X + (t + cy - R cx).
    return _compose(R, t + cy - R @ cx)


# ----------------------------------------------------------------------------------------------
# Weighted SVD (Kabsch)
# ----------------------------------------------------------------------------------------------
def weighted_svd(src_pts, tgt_pts, weights=None) -> np.ndarray:
    """Least-squares rigid transform minimising sum_k w_k ||R x_k + t - y_k||^2 (no scale).

    src_pts, tgt_pts: (K, 3) corresponding points, metres (numpy or torch); weights: (K,) >= 0 or None
    (uniform). A reflection in the SVD solution is corrected to a proper rotation.
    Returns (4, 4) float64. Needs at least 3 correspondences with positive weight.
    """
    _as_pairs(src_pts, tgt_pts, 3, "weighted_svd")
    X, Y = _to_numpy64(src_pts), _to_numpy64(tgt_pts)
    if weights is None:
        w = np.ones(len(X))
    else:
        w = _to_numpy64(weights)
        if w.shape != (len(X),):
            raise ValueError(f"weighted_svd: weights must have shape ({len(X)},), got {w.shape}")
        if not np.isfinite(w).all() or (w < 0).any():
            raise ValueError("weighted_svd: weights must be finite and non-negative")
        if np.count_nonzero(w) < 3:
            raise ValueError(f"weighted_svd: needs at least 3 positive weights, got {np.count_nonzero(w)}")
    w = w / w.sum()
    cx, cy = w @ X, w @ Y
    H = (X - cx).T @ (w[:, None] * (Y - cy))          # sum_k w_k x_k y_k^T, (3, 3)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0
    R = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
    return _compose(R, cy - R @ cx)


def weighted_svd_torch(src: torch.Tensor, tgt: torch.Tensor, weights: Optional[torch.Tensor] = None,
                       eps: float = 1e-8) -> torch.Tensor:
    """Differentiable batched weighted Kabsch.

    src, tgt: (B, K, 3) float tensors, metres; weights: (B, K) >= 0 or None (uniform).
    Returns (B, 4, 4) in the input dtype and device; gradients flow to src, tgt and weights.
    eps keeps the weight normalisation finite when a batch's weights are all zero.
    """
    if src.ndim != 3 or src.shape[-1] != 3 or src.shape != tgt.shape:
        raise ValueError(f"weighted_svd_torch: src and tgt must both be (B, K, 3), got {tuple(src.shape)} "
                         f"and {tuple(tgt.shape)}")
    B, K, _ = src.shape
    if K < 3:
        raise ValueError(f"weighted_svd_torch: needs at least 3 correspondences, got {K}")
    if weights is None:
        weights = torch.ones(B, K, dtype=src.dtype, device=src.device)
    if weights.shape != (B, K):
        raise ValueError(f"weighted_svd_torch: weights must be (B, K) = ({B}, {K}), got {tuple(weights.shape)}")
    w = weights / (weights.sum(dim=1, keepdim=True) + eps)
    cx = (w[..., None] * src).sum(1)                    # (B, 3)
    cy = (w[..., None] * tgt).sum(1)
    H = (src - cx[:, None]).transpose(1, 2) @ (w[..., None] * (tgt - cy[:, None]))   # (B, 3, 3)
    U, _, Vh = torch.linalg.svd(H)
    V = Vh.transpose(1, 2)
    d = torch.sign(torch.det(V @ U.transpose(1, 2)))
    d = torch.where(d == 0, torch.ones_like(d), d)
    D = torch.diag_embed(torch.stack([torch.ones_like(d), torch.ones_like(d), d], dim=-1))
    R = V @ D @ U.transpose(1, 2)
    t = cy - (R @ cx[..., None])[..., 0]
    bottom = torch.zeros(B, 1, 4, dtype=src.dtype, device=src.device)
    bottom[..., 3] = 1.0
    return torch.cat([torch.cat([R, t[..., None]], dim=2), bottom], dim=1)


# ----------------------------------------------------------------------------------------------
# RANSAC
# ----------------------------------------------------------------------------------------------
def count_inliers(src_pts, tgt_pts, T: Optional[np.ndarray], distance: float) -> int:
    """How many correspondences (src_pts (K, 3), tgt_pts (K, 3), metres) T (4, 4) src -> tgt maps
    closer than ``distance`` metres to their partner: strictly closer, as RANSAC counts. 0 when T
    is None (no estimate) or K is 0."""
    X, Y = _to_numpy64(src_pts), _to_numpy64(tgt_pts)
    if T is None or len(X) == 0:
        return 0
    T = np.asarray(T, dtype=np.float64)
    r = X @ T[:3, :3].T + T[:3, 3] - Y
    return int(np.count_nonzero((r * r).sum(1) < float(distance) ** 2))


def ransac(src_pts, tgt_pts, distance: float = 0.05, max_iteration: int = 50000, seed: int = 0,
           backend: str = "torch", confidence: float = 0.999, ransac_n: int = 3,
           device=None, torch_confidence: float = 1.0) -> np.ndarray:
    """RANSAC over putative correspondences (src_pts[k] <-> tgt_pts[k]).

    src_pts, tgt_pts: (K, 3) numpy arrays or torch tensors, metres. distance: inlier threshold on
    ||R x + t - y||, metres. backend "open3d": registration_ransac_based_on_correspondence with
    point-to-point estimation and no checkers, stopped by max_iteration and confidence.
    backend "torch": our batched RANSAC (see _ransac_torch); `confidence` only applies to open3d.
    torch_confidence (torch backend only): 1 (the published protocol) evaluates all max_iteration
    hypotheses; below 1 it stops once adaptive_hypotheses(best inlier ratio so far) hypotheses
    have been scored (checked between batches), max_iteration still the cap.
    device: where the torch backend scores the hypotheses (the model's device in the pipeline);
    defaults to the input tensor's device, else CPU. The result does not depend on it beyond float
    rounding: the hypotheses are drawn on CPU for every device.
    Returns (4, 4) float64 mapping src into tgt.
    """
    if backend not in _BACKENDS:
        raise ValueError(f"ransac: backend must be one of {_BACKENDS}, got {backend!r}")
    if int(ransac_n) != ransac_n or ransac_n < 3:
        raise ValueError(f"ransac: ransac_n must be an integer >= 3, got {ransac_n!r}")
    _as_pairs(src_pts, tgt_pts, int(ransac_n), "ransac")
    if not (np.isfinite(distance) and distance > 0):
        raise ValueError(f"ransac: distance must be a positive number of metres, got {distance!r}")
    if int(max_iteration) != max_iteration or max_iteration < 1:
        raise ValueError(f"ransac: max_iteration must be a positive integer, got {max_iteration!r}")
    if not (0.0 < confidence <= 1.0):
        raise ValueError(f"ransac: confidence must be in (0, 1], got {confidence!r}")
    if not (0.0 < torch_confidence <= 1.0):
        raise ValueError(f"ransac: torch_confidence must be in (0, 1], got {torch_confidence!r}")
    if backend == "open3d":
        return _ransac_open3d(_to_numpy64(src_pts), _to_numpy64(tgt_pts), float(distance),
                              int(max_iteration), int(seed), float(confidence), int(ransac_n))
    return _ransac_torch(src_pts, tgt_pts, float(distance), int(max_iteration), int(seed),
                         int(ransac_n), device, confidence=float(torch_confidence))


def _ransac_open3d(X, Y, distance, max_iteration, seed, confidence, ransac_n) -> np.ndarray:
    import open3d as o3d
    reg = o3d.pipelines.registration
    o3d.utility.random.seed(seed)
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(X))
    tgt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(Y))
    idx = np.arange(len(X), dtype=np.int32)
    corres = o3d.utility.Vector2iVector(np.stack([idx, idx], axis=1))
    # Keyword arguments only: positional RANSACConvergenceCriteria(50000, 1000) silently means
    # confidence 1000 (clamped to 1) in Open3D >= 0.12.
    result = reg.registration_ransac_based_on_correspondence(
        source=src, target=tgt, corres=corres, max_correspondence_distance=distance,
        estimation_method=reg.TransformationEstimationPointToPoint(False), ransac_n=ransac_n,
        checkers=[], criteria=reg.RANSACConvergenceCriteria(max_iteration=max_iteration,
                                                            confidence=confidence))
    return np.asarray(result.transformation, dtype=np.float64).copy()


def _sample_distinct(K: int, B: int, n: int, gen: torch.Generator, device) -> torch.Tensor:
    """(B, n) int64: B samples of n distinct indices in [0, K), uniform over subsets.

    Index j is drawn from the K - j values not taken yet, then shifted past the taken ones
    (visited in ascending order), which is exact sampling without replacement.
    """
    idx = torch.empty(B, n, dtype=torch.int64, device=device)
    for j in range(n):
        r = torch.randint(0, K - j, (B,), generator=gen, device=device)
        if j:
            taken, _ = idx[:, :j].sort(dim=1)
            for i in range(j):
                r += (r >= taken[:, i]).long()
        idx[:, j] = r
    return idx


def _det3(A: torch.Tensor) -> torch.Tensor:
    """Determinants of a (B, 3, 3) batch by the triple product."""
    a, b, c = A[:, 0], A[:, 1], A[:, 2]
    return (a[:, 0] * (b[:, 1] * c[:, 2] - b[:, 2] * c[:, 1]) - a[:, 1] * (b[:, 0] * c[:, 2] - b[:, 2] * c[:, 0])
            + a[:, 2] * (b[:, 0] * c[:, 1] - b[:, 1] * c[:, 0]))


def _cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Cross products of (..., 3) batches, elementwise (torch.linalg.cross dispatches per call)."""
    a0, a1, a2 = a.unbind(-1)
    b0, b1, b2 = b.unbind(-1)
    return torch.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], dim=-1)


def _unit(v: torch.Tensor):
    """(v / |v|, |v|) for a (B, 3) batch (a zero vector stays zero)."""
    n = v.norm(dim=-1, keepdim=True)
    return v / n.clamp_min(torch.finfo(v.dtype).tiny), n[..., 0]


def _triangle_frames(p: torch.Tensor):
    """Right-handed frames of centred triangles p (B, 3, 3), rows the points: e1 along p1 - p0, u
    the plane's normal, e2 = u x e1, each (B, 3); and the sine of the angle at p0 (B,)."""
    d1, d2 = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]
    e1, l1 = _unit(d1)
    u, area2 = _unit(_cross(d1, d2))
    sine = area2 / (l1 * d2.norm(dim=-1)).clamp_min(torch.finfo(p.dtype).tiny)
    return e1, _cross(u, e1), u, sine


def _kabsch_triplets(xs: torch.Tensor, ys: torch.Tensor):
    """Kabsch for 3-point samples in closed form, without an SVD: xs, ys (B, 3, 3) -> R (B, 3, 3),
    t (B, 3), ok (B,).

    Three centred points lie in a plane, so the cross-covariance has rank 2 and the optimal
    rotation maps one triangle's plane onto the other's: in frames (e1, e2, normal) built from each
    triangle's own points the problem is a 2D orthogonal Procrustes, solved by the rotation with
    cos / sin proportional to the summed dot / cross products of the in-plane coordinates. A
    reflection never fits better: both triangles are positively oriented in their own frames, so
    the in-plane cross-covariance has a non-negative determinant (Cauchy-Binet: a sum of products
    of same-signed minors). A mirrored triangle thus gets the plane flipped, as the SVD's
    determinant fix gives. Same rotations as the SVD to float rounding (tests/method/
    test_estimators.py), 2-2.5x faster RANSAC on CPU at 100-300 correspondences, where the batched
    3x3 SVD was most of its time. ok is False for a degenerate sample (a triangle angle's sine
    under 1e-4 in either cloud: collinear or coincident points).
    """
    mx, my = xs.mean(1), ys.mean(1)
    a, b = xs - mx[:, None], ys - my[:, None]
    e1, e2, u, sine_x = _triangle_frames(a)
    f1, f2, v, sine_y = _triangle_frames(b)
    px, py = (a * e1[:, None]).sum(-1), (a * e2[:, None]).sum(-1)      # (B, 3) in-plane coordinates
    qx, qy = (b * f1[:, None]).sum(-1), (b * f2[:, None]).sum(-1)
    c, s = (px * qx + py * qy).sum(1), (px * qy - py * qx).sum(1)
    norm = torch.hypot(c, s).clamp_min(torch.finfo(a.dtype).tiny)
    c, s = c / norm, s / norm
    # R = [f1 f2 v] [[c, -s, 0], [s, c, 0], [0, 0, 1]] [e1 e2 u]^T
    g1, g2 = c[:, None] * f1 + s[:, None] * f2, c[:, None] * f2 - s[:, None] * f1
    R = g1[:, :, None] * e1[:, None, :] + g2[:, :, None] * e2[:, None, :] + v[:, :, None] * u[:, None, :]
    t = my - (R * mx[:, None, :]).sum(-1)
    ok = (sine_x > 1e-4) & (sine_y > 1e-4)
    return R, t, ok & torch.isfinite(R).flatten(1).all(1) & torch.isfinite(t).all(1)


def _kabsch_samples(xs: torch.Tensor, ys: torch.Tensor):
    """Closed-form Kabsch for each minimal sample: xs, ys (B, n, 3) -> R (B, 3, 3), t (B, 3), ok (B,).
    Three points (RANSAC's samples) go to :func:`_kabsch_triplets`; more by SVD.

    ok is False for degenerate samples (collinear or coincident points in either cloud: the
    cross-covariance then has rank < 2 and the rotation is not determined).
    """
    if xs.shape[1] == 3:
        return _kabsch_triplets(xs, ys)
    # Elementwise products instead of bmm/det: for 3x3 batches torch's batched matmul costs more
    # than the SVD itself on CPU.
    mx, my = xs.mean(1), ys.mean(1)
    H = ((xs - mx[:, None])[:, :, :, None] * (ys - my[:, None])[:, :, None, :]).sum(1)   # (B, 3, 3)
    U, S, Vh = torch.linalg.svd(H)
    d = torch.sign(_det3(U) * _det3(Vh))
    d = torch.where(d == 0, torch.ones_like(d), d)
    Vh = torch.cat([Vh[:, :2], Vh[:, 2:] * d[:, None, None]], dim=1)
    R = (Vh.transpose(1, 2)[:, :, None, :] * U[:, None, :, :]).sum(-1)           # V D U^T
    t = my - (R * mx[:, None, :]).sum(-1)
    ok = S[:, 1] > 1e-5 * S[:, 0].clamp_min(torch.finfo(S.dtype).tiny)
    return R, t, ok & torch.isfinite(R).flatten(1).all(1) & torch.isfinite(t).all(1)


def _residual_features(Xc: torch.Tensor, Yc: torch.Tensor, distance: float):
    """Per-correspondence side of the expanded squared residual.

    ||R x + t - y||^2 = |x|^2 + |y|^2 + phi(x, y) . h(R, t) with phi = [x, vec(y x^T), y, 1] and
    h = [2 R^T t, -2 vec(R), -2 t, |t|^2] (using |R x| = |x|). Xc, Yc: (K, 3) centred points.
    Returns phi (16, K) and thr (K,) such that a pair is an inlier iff h . phi < thr.
    """
    K = Xc.shape[0]
    phi = torch.cat([Xc, (Yc[:, :, None] * Xc[:, None, :]).reshape(K, 9), Yc,
                     torch.ones(K, 1, dtype=Xc.dtype, device=Xc.device)], dim=1).T.contiguous()
    thr = distance ** 2 - (Xc * Xc).sum(1) - (Yc * Yc).sum(1)
    return phi, thr


def _hypothesis_coeffs(R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """(B, 3, 3), (B, 3) -> (B, 16): the hypothesis side h of _residual_features."""
    Rt_t = (R * t[:, :, None]).sum(1)                                   # R^T t
    return torch.cat([2 * Rt_t, -2 * R.reshape(-1, 9), -2 * t, (t * t).sum(1, keepdim=True)], dim=1)


FIRST_BATCH = 256   # adaptive RANSAC's first scored batch; batches then double up to the chunk


def adaptive_hypotheses(inliers: int, K: int, confidence: float, n: int = 3) -> float:
    """The standard RANSAC bound: hypotheses needed to draw, with probability ``confidence``, at
    least one all-inlier minimal sample of ``n`` correspondences when ``inliers`` of the ``K`` are
    inliers, log(1 - confidence) / log(1 - w^n) with w = inliers / K (sampling with replacement).
    inf when confidence is 1 or no inlier is known; 0 when every correspondence is an inlier."""
    if confidence >= 1.0 or inliers <= 0:
        return math.inf
    p = (min(inliers, K) / K) ** n
    if p >= 1.0:
        return 0.0
    return math.log1p(-confidence) / math.log1p(-p)


@torch.no_grad()
def _ransac_torch(src_pts, tgt_pts, distance, max_iteration, seed, ransac_n, device,
                  chunk: Optional[int] = None, refine_rounds: int = 3, confidence: float = 1.0) -> np.ndarray:
    """Batched RANSAC: every hypothesis is scored, the best (most inliers, first on ties) refined.

    Minimal samples come from a CPU torch.Generator seeded with `seed`, in chunks of `chunk`
    hypotheses, and are then moved to the working device: a seed draws the same hypotheses on
    every device (CUDA's generator would draw others), so a CUDA run scores what a CPU run scores
    and only float rounding of the scores can tell them apart. The squared residual ||R x + t - y||^2 is expanded as a dot product of a
    16-vector per hypothesis with a 16-vector per correspondence, so scoring a chunk is one matrix
    product (B, 16) @ (16, K) plus a comparison; the clouds are centred first so that float32 is
    accurate for indoor scenes (residual error ~1e-6 m^2 against a 2.5e-3 m^2 threshold; it grows
    with the squared extent, so clouds tens of metres across would need float64). The winner is refitted by
    SVD (float64) on its inliers, up to refine_rounds times while the inlier count grows.
    The same seed, K, chunk and device give the same result; the hypotheses drawn depend on chunk
    (each chunk draws its indices column by column).

    confidence < 1: adaptive termination. The hypotheses are drawn exactly as above (whole chunks
    from the generator), but each chunk is scored in batches, the first FIRST_BATCH hypotheses and
    doubling up to the chunk, and after each batch the loop stops once the number scored reaches
    adaptive_hypotheses(best count, K, confidence). The hypotheses scored are therefore a prefix
    of the fixed run's sequence: the result is the fixed run's whenever its winner lies in that
    prefix. confidence 1 scores every chunk in one batch, as before.
    """
    Xc64, Yc64, Xc, Yc, cx, cy, device = _centred(src_pts, tgt_pts, device)
    K = Xc64.shape[0]

    phi, thr = _residual_features(Xc, Yc, distance)

    if chunk is None:
        chunk = int(min(8192, max(256, 2 ** 23 // K)))     # ~32 MB float32 score buffer
    chunk = min(chunk, max_iteration)
    cpu = torch.device("cpu")
    gen = torch.Generator(device=cpu)
    gen.manual_seed(seed)
    buf = torch.empty(chunk, K, device=device)
    mask = torch.empty(chunk, K, dtype=torch.bool, device=device)
    best_count, best_R, best_t = -1, None, None
    adaptive = confidence < 1.0
    batch, scored, needed = (min(FIRST_BATCH, chunk) if adaptive else chunk), 0, math.inf
    for start in range(0, max_iteration, chunk):
        if scored >= needed:
            break
        b_chunk = min(chunk, max_iteration - start)
        idx_chunk = _sample_distinct(K, b_chunk, ransac_n, gen, cpu)
        lo = 0
        while lo < b_chunk and scored < needed:
            b = min(batch, b_chunk - lo)
            idx = idx_chunk[lo:lo + b].to(device)
            R, t, ok = _kabsch_samples(Xc[idx], Yc[idx])
            torch.mm(_hypothesis_coeffs(R, t), phi, out=buf[:b])
            torch.lt(buf[:b], thr, out=mask[:b])
            counts = mask[:b].sum(1)
            counts = torch.where(ok, counts, torch.full_like(counts, -1))
            j = int(torch.argmax(counts))          # first maximum on ties
            c = int(counts[j])
            if c > best_count:
                best_count, best_R, best_t = c, R[j].double(), t[j].double()
            lo += b
            scored += b
            if adaptive:
                needed = adaptive_hypotheses(best_count, K, confidence, ransac_n)
                batch = min(2 * batch, chunk)
    if best_count < 0:
        raise ValueError("ransac: every minimal sample is degenerate (collinear or coincident "
                         "correspondences); the transform is not determined")

    def inliers(R, t):
        return ((Xc64 @ R.T + t - Yc64) ** 2).sum(1) < distance ** 2

    R, t = best_R, best_t
    inl = inliers(R, t)
    for _ in range(refine_rounds):
        if int(inl.sum()) < 3:
            break
        T = weighted_svd_torch(Xc64[inl][None], Yc64[inl][None])[0]
        R2, t2 = T[:3, :3], T[:3, 3]
        inl2 = inliers(R2, t2)
        if int(inl2.sum()) < int(inl.sum()):
            break
        changed = not torch.equal(inl2, inl)
        R, t, inl = R2, t2, inl2
        if not changed:
            break
    return _uncentred(R, t, cx, cy)
