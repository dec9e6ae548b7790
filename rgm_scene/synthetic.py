"""Synthetic correspondence problems with a known rigid motion: the one generator of the estimator
tests (tests/method) and the estimator benchmarks (benchmarks/perf_ransac, perf_estimators)."""
from __future__ import annotations

from typing import Tuple

import numpy as np
from scipy.spatial.transform import Rotation

from rgm_scene.geometry import rotation_error_deg


def random_transform(rng: np.random.Generator) -> np.ndarray:
    """(4, 4) float64: a rotation uniform over SO(3) and a translation uniform in [-1, 1]^3 metres."""
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=rng.integers(1 << 31)).as_matrix()
    T[:3, 3] = rng.uniform(-1.0, 1.0, 3)
    return T


def correspondence_problem(K: int, outlier_ratio: float, seed: int, noise: float = 0.005,
                           extent: float = 1.5) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """K correspondences in a (2 extent)^3 m box: inliers = T x + N(0, noise^2), outliers (a share
    ``outlier_ratio``) uniform in the target's box. Returns src (K, 3) float32, tgt (K, 3) float32
    metres and T (4, 4) float64 mapping src into tgt; deterministic for a seed."""
    rng = np.random.default_rng(seed)
    T = random_transform(rng)
    X = rng.uniform(-extent, extent, (K, 3))
    Y = X @ T[:3, :3].T + T[:3, 3] + rng.normal(0.0, noise, (K, 3))
    n_out = int(round(outlier_ratio * K))
    out = rng.permutation(K)[:n_out]
    Y[out] = rng.uniform(-extent, extent, (n_out, 3)) @ T[:3, :3].T + T[:3, 3]
    return X.astype(np.float32), Y.astype(np.float32), T


def transform_errors(T_est: np.ndarray, T_gt: np.ndarray) -> Tuple[float, float]:
    """(rotation error in degrees, translation error in metres) of a (4, 4) estimate."""
    return rotation_error_deg(T_est, T_gt), float(np.linalg.norm(T_est[:3, 3] - T_gt[:3, 3]))
