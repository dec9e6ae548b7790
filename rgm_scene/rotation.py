"""``rgm-benchmark --rotate SEED``: every pair's target fragment turned by a random rotation.

Each benchmark pair (src = fragment j, tgt = fragment i) gets its own rotation R, uniform over
SO(3) (``scipy.spatial.transform.Rotation.random``) and seeded by SEED and the pair's identity
(scene, i, j), so a pair is turned the same way for every method, checkpoint and run. The target
fragment i is turned about its centroid c (the mean of the raw fragment file's points, before any
voxelisation, so the motion does not depend on a method's voxel size):

    M = [[R, c - R c], [0, 0, 0, 1]],   tgt' = M tgt,   T_gt' = M T_gt,   gt.info Lambda' = Lambda.

Why the target and why Lambda is unchanged: the official RMSE of an estimate T_est is a quadratic
form in the error dT = inv(T_gt) @ T_est, which acts in the *source* frame. The same alignment in
the turned problem is T_est' = M T_est, and dT' = inv(M T_gt) M T_est = dT exactly, so with the
same Lambda the official RMSE (and success) of every estimate error is the same as in the original
problem, to float rounding. The true point residuals agree too: ||T_est' x - T_gt' x|| = ||M (T_est x
- T_gt x)|| = ||T_est x - T_gt x|| for every source point x. Turning the source instead would
conjugate dT by M, and Lambda would have to follow to first order only (the quaternion part of the
error is not linear in the translation part), so the criterion would not be exactly the original.
tests/harness/test_rotation.py checks both claims against a brute-force correspondence RMSE.

``--rotate-about heading`` (beyond the paper) draws R as a turn about the target fragment's own y
axis instead, its angle uniform over the circle: the family of the yaw training augmentation. In
3DMatch-style fragments y is the first camera's down axis, tilted from the vertical by its pitch
(about 20 deg on real fragments, docs/real_benchmark.md), so the turn is mostly a new heading with
some tip of the floor; the same centroid, criterion and seeding.
"""
from __future__ import annotations

import dataclasses
import hashlib
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from rgm_scene.data.threedmatch import PairRecord, fragment_path, load_fragment
from rgm_scene.geometry import about_point, uniform_rotation, yaw_rotation
from rgm_scene.protocol import ROTATE_ABOUT

PairId = Tuple[str, int, int]   # (scene, i, j)


def check_rotate_seed(seed) -> None:
    """ValueError unless ``seed`` is None (no rotation) or an integer >= 0."""
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0):
        raise ValueError(f"rotate must be an integer seed >= 0 (or None: no rotation), got {seed!r}")


def check_rotate_about(about) -> None:
    """ValueError unless ``about`` is one of ROTATE_ABOUT."""
    if about not in ROTATE_ABOUT:
        raise ValueError(f"rotate_about must be one of {', '.join(ROTATE_ABOUT)}, got {about!r}")


def pair_rotation(seed: int, scene: str, i: int, j: int, about: str = "so3") -> np.ndarray:
    """(3, 3) float64 rotation for pair (scene, i, j) under ``seed``: uniform over SO(3), or for
    ``about='heading'`` about the y axis by an angle uniform in [0, 2 pi). The same for every
    method and run, independent across pairs (a digest of seed and pair seeds it; the heading's
    digest has its own prefix, so its draws are not the SO(3) ones')."""
    check_rotate_seed(seed)
    check_rotate_about(about)
    prefix = "rotate" if about == "so3" else "rotate-heading"
    digest = hashlib.sha256(f"{prefix}/{int(seed)}/{scene}/{int(i)}/{int(j)}".encode()).digest()
    rng = np.random.default_rng(int.from_bytes(digest[:8], "little"))
    # the training augmentations' own draws: the heading is yaw sampling's turn, without its jitter
    return uniform_rotation(rng) if about == "so3" else yaw_rotation(rng, 0.0)


def fragment_centroids(fragments_root, records: Sequence[PairRecord]) -> Dict[Tuple[str, int], np.ndarray]:
    """{(scene, i): (3,) float64 centroid in metres} of every record's target fragment i, each
    file read once."""
    out = {}
    for r in records:
        if (r.scene, r.i) not in out:
            pts = load_fragment(fragment_path(fragments_root, r.scene, r.i, r.tgt_path), dtype=np.float64)
            out[(r.scene, r.i)] = pts.mean(axis=0)
    return out


def target_motions(seed: Optional[int], fragments_root, records: Sequence[PairRecord],
                   about: str = "so3") -> Dict[PairId, np.ndarray]:
    """{(scene, i, j): M (4, 4)} turning each record's target fragment (module docstring) by
    :func:`pair_rotation` ``about``; {} for seed None."""
    check_rotate_seed(seed)
    check_rotate_about(about)
    if seed is None:
        return {}
    centroids = fragment_centroids(fragments_root, records)
    return {(r.scene, r.i, r.j): about_point(pair_rotation(seed, r.scene, r.i, r.j, about),
                                             centroids[(r.scene, r.i)])
            for r in records}


def rotated_record(rec: PairRecord, M: np.ndarray) -> PairRecord:
    """The record of the turned problem: T_gt' = M T_gt (src -> turned tgt); gt.info, overlap and
    the fragment paths unchanged (module docstring). A new record; ``rec`` is not changed."""
    return dataclasses.replace(rec, transform=np.asarray(M, np.float64) @ np.asarray(rec.transform, np.float64))


def rotated_records(records: Sequence[PairRecord], motions: Dict[PairId, np.ndarray]) -> List[PairRecord]:
    """:func:`rotated_record` of each record with its motion; the records as they are for {}."""
    if not motions:
        return list(records)
    return [rotated_record(r, motions[(r.scene, r.i, r.j)]) for r in records]


def write_rotated_benchmark(folder, split: str, records: Sequence[PairRecord]) -> None:
    """``<folder>/<split>/<scene>/gt.log, gt.info`` of the turned records, so that the run's
    est_traj/ can be scored by the official scripts against the ground truth it was made for."""
    from rgm_scene.data.gt_files import write_gt_info, write_gt_log

    scenes: Dict[str, List[PairRecord]] = {}
    for r in records:
        scenes.setdefault(r.scene, []).append(r)
    for scene, rs in scenes.items():
        d = Path(folder) / split / scene
        write_gt_log(d / "gt.log", [(r.i, r.j, r.n_fragments, r.transform) for r in rs])
        if all(r.information is not None for r in rs):
            write_gt_info(d / "gt.info", [(r.i, r.j, r.n_fragments, r.information) for r in rs])
