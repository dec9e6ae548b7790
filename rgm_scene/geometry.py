"""Rigid geometry: point-cloud validation, voxel subsampling, rigid transforms (sampling,
orthonormalisation, application) and error measures.

Transforms are (4, 4) float64 homogeneous matrices mapping src into tgt; points are (N, 3) metres.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def _check_shape(x, name: str) -> np.ndarray:
    x = np.asarray(x)
    if x.ndim != 2 or x.shape[1] != 3:
        raise ValueError(f"{name} must be (N, 3) metres, got shape {x.shape}")
    return x


def check_cloud(x, name: str = "points", allow_empty: bool = False) -> np.ndarray:
    """The package's point validator: (N, 3) finite floating-point metres, N >= 1 (N = 0 too with
    ``allow_empty``: an empty correspondence set is a result, not an input error). Returns float64
    (a float32 input converts exactly)."""
    x = _check_shape(x, name)
    if len(x) == 0 and not allow_empty:
        raise ValueError(f"{name} is empty")
    if not np.issubdtype(x.dtype, np.floating) or not np.all(np.isfinite(x)):
        raise ValueError(f"{name} holds NaN, inf or non-float values: coordinates must be finite "
                         f"floating-point numbers")
    return x.astype(np.float64)


def voxelize(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """Voxel-grid subsample (N, 3) float32 metres: one barycentre per occupied voxel (the same
    kpconv.grid routine the backbone's pyramid uses)."""
    # imported here so that the transform helpers (metrics, report) do not start numba
    from kpconv.grid import grid_subsample

    pts = np.ascontiguousarray(points, dtype=np.float32)
    out, _ = grid_subsample(pts, np.array([len(pts)], dtype=np.int64), voxel_size)
    return out


# float32 spacing is 1 mm at 1e4 m: beyond that, a cast would quantise scans visibly.
FLOAT32_MAX_METRES = 1.0e4


def to_float32(x, name: str = "points") -> np.ndarray:
    """(N, 3) coordinates as float32, refused when they lie so far from the origin that float32
    would quantise them (more than FLOAT32_MAX_METRES)."""
    x = np.asarray(x)
    far = float(np.abs(x).max()) if x.size else 0.0
    if far > FLOAT32_MAX_METRES:
        step = float(np.spacing(np.float32(far)))
        raise ValueError(f"{name}: coordinates reach {far:.3g} m from the origin, where float32 keeps "
                         f"only {step:.3g} m steps; subtract the cloud's centre first (rgm-register does)")
    return x.astype(np.float32)


def _as_rotation(R, name: str) -> np.ndarray:
    R = np.asarray(R, dtype=np.float64)
    if R.shape == (4, 4):
        R = R[:3, :3]
    if R.shape != (3, 3):
        raise ValueError(f"{name} must be a (3, 3) rotation or (4, 4) transform, got shape {R.shape}")
    if not np.all(np.isfinite(R)):
        raise ValueError(f"{name} holds NaN or inf")
    return R


def _as_transform(T, name: str = "T") -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"{name} must be a (4, 4) transform, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ValueError(f"{name} holds NaN or inf")
    return T


def random_rotation(rng: np.random.Generator, max_deg: float) -> np.ndarray:
    """(3, 3) float64 rotation about a uniformly random axis by an angle uniform in [0, max_deg].

    ``max_deg`` >= 180 reaches every rotation (360 is the usual "full SO(3)" training setting).
    """
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    if not np.isfinite(max_deg) or max_deg < 0:
        raise ValueError(f"max_deg must be a finite angle >= 0 degrees, got {max_deg}")
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = np.deg2rad(rng.uniform(0.0, max_deg))
    # Rodrigues' formula.
    K = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return np.eye(3) + np.sin(angle) * K + (1.0 - np.cos(angle)) * (K @ K)


def yaw_rotation(rng: np.random.Generator, jitter_deg: float) -> np.ndarray:
    """(3, 3) float64 rotation: a turn about the y axis by an angle uniform in [0, 360) deg, then
    :func:`random_rotation` by at most ``jitter_deg``. In a depth camera's frame (x right, y down,
    z forward) y is the image's vertical, within the camera's pitch of gravity, so the first turn is
    the operator turning about themself: any heading, the scan still upright."""
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    a = rng.uniform(0.0, 2.0 * np.pi)
    c, s = np.cos(a), np.sin(a)
    yaw = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    return random_rotation(rng, jitter_deg) @ yaw


def uniform_rotation(rng: np.random.Generator) -> np.ndarray:
    """(3, 3) float64 rotation drawn uniformly over SO(3) (the Haar measure), from ``rng``."""
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    return Rotation.random(random_state=rng).as_matrix()


def orthonormalize(R) -> np.ndarray:
    """Nearest rotation (Frobenius norm) to a (3, 3) matrix, via SVD with det = +1."""
    R = _as_rotation(R, "R")
    U, _, Vt = np.linalg.svd(R)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def apply_transform(points, T) -> np.ndarray:
    """Apply T (4, 4) to points (N, 3); computed in float64, returned in the points' dtype."""
    # shape only: any numeric cloud is moved as given (integer grids, empty sets)
    pts = _check_shape(points, "points")
    T = _as_transform(T)
    out = pts.astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    return out.astype(pts.dtype if np.issubdtype(pts.dtype, np.floating) else np.float64)


def about_point(R: np.ndarray, c: np.ndarray) -> np.ndarray:
    """(4, 4) float64 rigid motion x -> R (x - c) + c: R (3, 3) turning about c (3,) metres."""
    M = np.eye(4)
    M[:3, :3] = R
    M[:3, 3] = np.asarray(c, np.float64) - R @ np.asarray(c, np.float64)
    return M


def inverse_transform(T) -> np.ndarray:
    """Inverse of a (4, 4) transform (exact matrix inverse: stored gt rotations are not exactly
    orthonormal, and the official evaluation inverts them as matrices)."""
    T = _as_transform(T)
    if np.abs(T[3] - [0.0, 0.0, 0.0, 1.0]).max() > 1e-9:
        raise ValueError(f"T must have last row 0 0 0 1, got {T[3].tolist()}")
    return np.linalg.inv(T)


def rotation_error_deg(R_est, R_gt) -> float:
    """Geodesic angle in degrees between R_est and the orthonormalised R_gt ((3,3) or (4,4))."""
    R_est = _as_rotation(R_est, "R_est")
    R_gt = orthonormalize(R_gt)
    return float(np.degrees(rotation_angle(R_gt.T @ R_est)))


def rotation_angle(M) -> float:
    """Angle in radians, in [0, pi], of the (3, 3) rotation M.

    atan2(sin, cos) with the sine from the skew part ||vee(M - M^T)|| / 2 and the cosine from
    (trace(M) - 1) / 2: accurate to float64 rounding over the whole range. arccos of the cosine
    alone turns a 1e-16 rounding of the trace into ~1e-6 deg near 0 (and likewise near 180 deg),
    so its result depended on the BLAS's summation order.
    """
    M = np.asarray(M, dtype=np.float64)
    sin = 0.5 * np.linalg.norm([M[2, 1] - M[1, 2], M[0, 2] - M[2, 0], M[1, 0] - M[0, 1]])
    cos = 0.5 * (np.trace(M) - 1.0)
    return float(np.arctan2(sin, cos))


def translation_error(t_est, t_gt) -> float:
    """Euclidean distance in metres between translations ((3,), (3, 1) or the (4, 4) transforms)."""
    def vec(t, name):
        t = np.asarray(t, dtype=np.float64)
        if t.shape == (4, 4):
            t = t[:3, 3]
        t = t.reshape(-1)
        if t.shape != (3,):
            raise ValueError(f"{name} must be a 3-vector or (4, 4) transform, got shape {np.shape(t)}")
        return t
    return float(np.linalg.norm(vec(t_est, "t_est") - vec(t_gt, "t_gt")))
