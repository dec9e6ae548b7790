"""FPFH + RANSAC baseline (Open3D): the classical method every learned result is compared with."""
from __future__ import annotations

import time
from typing import Optional

import numpy as np
import open3d as o3d

from rgm_scene.geometry import check_cloud
from rgm_scene.spatial import kdtree

reg = o3d.pipelines.registration


def _features(points: np.ndarray, voxel_size: float):
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points)).voxel_down_sample(voxel_size)
    if len(pcd.points) < 3:
        raise ValueError(f"fewer than 3 points remain after voxelising at {voxel_size} m")
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2.0 * voxel_size, max_nn=30))
    fpfh = reg.compute_fpfh_feature(pcd, o3d.geometry.KDTreeSearchParamHybrid(radius=5.0 * voxel_size,
                                                                               max_nn=100))
    return pcd, fpfh


def fpfh_features(points: np.ndarray, voxel_size: float):
    """One cloud's FPFH input to :func:`register_fpfh`: (points (N', 3) float64, the cloud (N, 3)
    metres voxelised at ``voxel_size``; features (N', 33) float64), normals within 2 voxels, FPFH
    within 5 (at most 100 neighbours). A function of the cloud alone, so the benchmark caches it
    per fragment."""
    pcd, f = _features(points, voxel_size)
    return np.asarray(pcd.points).copy(), np.asarray(f.data).T.copy()


def feature_matches(f_src: np.ndarray, f_tgt: np.ndarray, mutual: bool = True) -> np.ndarray:
    """(K, 2) int indices (src, tgt) of nearest neighbours in feature space, sorted by src index.

    f_src (N, D), f_tgt (M, D) float features (scipy cKDTree, exact). ``mutual`` keeps only pairs
    that are each other's nearest neighbour, which is what Open3D's feature-matching RANSAC uses.
    """
    a = np.ascontiguousarray(f_src, dtype=np.float64)
    b = np.ascontiguousarray(f_tgt, dtype=np.float64)
    if a.ndim != 2 or b.ndim != 2 or a.shape[1] != b.shape[1] or len(a) == 0 or len(b) == 0:
        raise ValueError(f"features must be non-empty (N, D) and (M, D), got {a.shape} and {b.shape}")
    src_idx = np.arange(len(a))
    _, s2t = kdtree(b).query(a, k=1, workers=-1)
    if mutual:
        _, t2s = kdtree(a).query(b, k=1, workers=-1)
        keep = t2s[s2t] == src_idx
    else:
        keep = np.ones(len(a), dtype=bool)
    return np.stack([src_idx[keep], s2t[keep]], axis=1).astype(np.int64)


def register_fpfh(src, tgt, voxel_size: float = 0.025, seed: int = 0, max_iteration: int = 50000,
                  distance: Optional[float] = None, mutual_filter: bool = True,
                  confidence: float = 0.999, estimator: str = "ransac", sc2_params=None,
                  features=None) -> dict:
    """Register src (N, 3) onto tgt (M, 3) (metres) with FPFH features and Open3D RANSAC (or, with
    ``estimator`` 'sc2', SC2-PCR on the same mutual matches: rgm_scene.sc2, ``sc2_params`` an
    SC2Params or None for its defaults; no random step, so ``seed`` is RANSAC's only).

    Both clouds are voxelised at ``voxel_size``; normals use radius 2 * voxel, FPFH radius 5 * voxel
    (max 100 neighbours). RANSAC: ransac_n 3, inlier distance ``distance`` (1.5 * voxel by default),
    edge-length (0.9) and distance checkers, at most ``max_iteration`` trials (Open3D stops earlier
    once ``confidence`` is reached; 1.0 runs them all), seeded
    through ``o3d.utility.random.seed``.

    Returns dict(transform (4, 4) float64 mapping src into tgt, src_corr (K, 3), tgt_corr (K, 3)
    float32: the mutual FPFH nearest-neighbour matches (for IR / FMR), src_down (N', 3), tgt_down
    (M', 3) float64: the voxelised clouds (what a refinement such as ICP runs on), seconds: wall time).
    ``features``: (src, tgt) :func:`fpfh_features` of these clouds at this voxel, when already
    computed (the benchmark's per-fragment cache); the same result as computing them here.
    """
    src = check_cloud(src, "src")
    tgt = check_cloud(tgt, "tgt")
    if not voxel_size > 0:
        raise ValueError(f"voxel_size must be > 0 metres, got {voxel_size}")
    if max_iteration < 1:
        raise ValueError(f"max_iteration must be >= 1, got {max_iteration}")
    dist = 1.5 * voxel_size if distance is None else float(distance)
    if not dist > 0:
        raise ValueError(f"distance must be > 0 metres, got {dist}")
    if estimator not in ("ransac", "sc2"):
        raise ValueError(f"unknown estimator {estimator!r} (choose from ransac, sc2)")
    t0 = time.perf_counter()
    o3d.utility.random.seed(int(seed))
    (sp, src_f), (tp, tgt_f) = features if features is not None else (
        fpfh_features(src, voxel_size), fpfh_features(tgt, voxel_size))
    corr = feature_matches(src_f, tgt_f, mutual=mutual_filter)
    if len(corr) < 3:
        raise ValueError(f"only {len(corr)} feature matches: too few for RANSAC (need 3)")
    if estimator == "sc2":
        from rgm_scene.sc2 import sc2
        T = sc2(sp[corr[:, 0]], tp[corr[:, 1]], sc2_params)
    else:
        T = _ransac_matches(_point_cloud(sp), _point_cloud(tp), corr, dist, max_iteration, confidence)
    return dict(transform=T, src_corr=sp[corr[:, 0]].astype(np.float32), tgt_corr=tp[corr[:, 1]].astype(np.float32),
                src_down=sp.copy(), tgt_down=tp.copy(), seconds=time.perf_counter() - t0)


def _point_cloud(points: np.ndarray):
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))


def _ransac_matches(src_pcd, tgt_pcd, corr, dist, max_iteration, confidence) -> np.ndarray:
    """Open3D's correspondence RANSAC with the FPFH baseline's checkers: (4, 4) float64."""
    # registration_ransac_based_on_feature_matching does exactly this (feature nearest neighbours,
    # mutual filter, correspondence RANSAC); matching once here gives the correspondences for
    # IR / FMR without a second feature search, halving the run time.
    result = reg.registration_ransac_based_on_correspondence(
        source=src_pcd, target=tgt_pcd, corres=o3d.utility.Vector2iVector(corr.astype(np.int32)),
        max_correspondence_distance=dist,
        estimation_method=reg.TransformationEstimationPointToPoint(with_scaling=False),
        ransac_n=3,
        checkers=[reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
                  reg.CorrespondenceCheckerBasedOnDistance(dist)],
        criteria=reg.RANSACConvergenceCriteria(max_iteration=int(max_iteration), confidence=float(confidence)))
    return np.asarray(result.transformation, dtype=np.float64).copy()
