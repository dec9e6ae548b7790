"""Kernel point dispositions for rigid KPConv: deterministic, computed once and cached.

One point is pinned at the centre; the others minimise the repulsive energy sum 1/d_ij inside the
unit ball (the centre repels them too). Every force on a point of the sphere pushes it outwards, so
at the optimum the free points sit on the unit sphere: we optimise their directions only
(L-BFGS from several seeded starts, lowest energy kept), then shrink the whole disposition by
``SHELL_RATIO`` = 0.66 as KPConv does, so the shell lies well inside the conv radius.
For K = 15 this gives 14 points at radius 0.66 with a minimal pairwise distance of about 0.59.

The result for the default K is stored in ``kpconv/data/k15.npy`` (written by ``python -m
kpconv.kernel_points``) so every machine uses bit-identical kernels; other K are computed on demand.
"""
from __future__ import annotations

import functools
import logging
import sys
from pathlib import Path

import numpy as np
from scipy.optimize import minimize

SHELL_RATIO = 0.66
DEFAULT_SEED = 42
NUM_STARTS = 16
DATA_DIR = Path(__file__).resolve().parent / "data"

_log = logging.getLogger(__name__)


def _energy_and_grad(flat: np.ndarray, n: int):
    """Repulsive energy of n unit directions (given unnormalised, flat (3n,)) plus the centre."""
    x = flat.reshape(n, 3)
    r = np.linalg.norm(x, axis=1, keepdims=True)
    u = x / r
    diff = u[:, None, :] - u[None, :, :]                     # (n, n, 3)
    d2 = np.sum(diff * diff, axis=-1)
    np.fill_diagonal(d2, 1.0)
    inv_d = 1.0 / np.sqrt(d2)
    np.fill_diagonal(inv_d, 0.0)
    # Distance to the centre is always 1 on the sphere: a constant n, kept for the true energy.
    energy = 0.5 * inv_d.sum() + n
    grad_u = -np.sum((inv_d ** 3)[:, :, None] * diff, axis=1)  # dE/du_i
    # Chain rule through u = x / |x|: remove the radial part, divide by |x|.
    grad_x = (grad_u - np.sum(grad_u * u, axis=1, keepdims=True) * u) / r
    return energy, grad_x.ravel()


def compute_kernel_points(num_points: int = 15, seed: int = DEFAULT_SEED,
                          num_starts: int = NUM_STARTS) -> np.ndarray:
    """Optimise a disposition: -> (num_points, 3) float32, unit-ball coordinates, row 0 = centre."""
    if not isinstance(num_points, (int, np.integer)) or num_points < 1:
        raise ValueError(f"num_points must be a positive integer, got {num_points!r}")
    n = int(num_points) - 1
    if n == 0:
        return np.zeros((1, 3), np.float32)
    if n == 1:
        return np.array([[0, 0, 0], [SHELL_RATIO, 0, 0]], np.float32)
    rng = np.random.default_rng(seed)
    best_e, best_u = np.inf, None
    for _ in range(num_starts):
        x0 = rng.standard_normal((n, 3))
        res = minimize(_energy_and_grad, x0.ravel(), args=(n,), jac=True, method="L-BFGS-B",
                       options={"maxiter": 2000, "gtol": 1e-10, "ftol": 1e-15})
        if res.fun < best_e - 1e-12:
            x = res.x.reshape(n, 3)
            best_e, best_u = res.fun, x / np.linalg.norm(x, axis=1, keepdims=True)
    pts = np.vstack([np.zeros((1, 3)), best_u]) * SHELL_RATIO
    return pts.astype(np.float32)


def data_file(num_points: int) -> Path:
    return DATA_DIR / f"k{int(num_points)}.npy"


@functools.lru_cache(maxsize=None)
def _cached(num_points: int) -> np.ndarray:
    path = data_file(num_points)
    if path.is_file():
        pts = np.load(path)
        if pts.shape != (num_points, 3) or pts.dtype != np.float32 or not np.isfinite(pts).all():
            raise ValueError(f"kernel point file {path} is corrupt: shape {pts.shape}, dtype {pts.dtype}")
    else:
        # 16 L-BFGS starts take seconds for larger K: say why the first convolution is slow
        _log.info(f"no stored kernel points for K = {num_points} ({path}): computing them")
        pts = compute_kernel_points(num_points)
    pts.setflags(write=False)
    return pts


def kernel_points(num_points: int = 15, radius: float = 1.0) -> np.ndarray:
    """Kernel points scaled by ``radius`` (metres): -> (num_points, 3) float32, row 0 = centre."""
    if not isinstance(num_points, (int, np.integer)) or num_points < 1:
        raise ValueError(f"num_points must be a positive integer, got {num_points!r}")
    if not np.isfinite(radius) or radius <= 0:
        raise ValueError(f"kernel radius must be a positive finite number, got {radius!r}")
    return (_cached(int(num_points)) * np.float32(radius)).astype(np.float32)


def write_data_file(num_points: int = 15) -> Path:
    """Recompute the disposition and store it under kpconv/data/ (the shipped cache)."""
    DATA_DIR.mkdir(parents=True, exist_ok=True)
    path = data_file(num_points)
    np.save(path, compute_kernel_points(num_points))
    _cached.cache_clear()
    return path


if __name__ == "__main__":
    k = int(sys.argv[1]) if len(sys.argv) > 1 else 15
    print(f"wrote {write_data_file(k)}")
