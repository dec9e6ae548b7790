"""Manhattan frames: a cloud's three dominant orthogonal surface directions (beyond the paper).

Indoor scans are mostly floors, walls and box-like furniture, whose normals cluster about three
orthogonal directions. Those directions, estimated from the cloud alone, turn with the cloud, so
two scans of one room give frames M_src and M_tgt with R_gt M_src = M_tgt G for one G of the
octahedral group (the 24 proper symmetries of the axes: a frame's axes have no names or signs).
The 24 rotations M_tgt G M_src^T are therefore rotation hypotheses, one of them close to the truth
however either scan is turned, which the test-time rotation search (``matching.rotation_frame``,
docs/rotation_search.md) runs instead of the fixed group's elements. A cloud without three
dominant directions (clutter only, or a single plane) gets a frame that fits nothing well; its
``support`` (the fraction of normals within ``angle_deg`` of an axis) says so.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rgm_scene.geometry import orthonormalize
from rgm_scene.rotation_groups import rotation_group


@dataclass
class ManhattanFrame:
    """A cloud's frame: ``R`` (3, 3) float64, columns the axes; ``support`` in [0, 1]."""
    R: np.ndarray
    support: float


def cloud_normals(points: np.ndarray, radius: float, max_nn: int = 30) -> np.ndarray:
    """Unit normals (N, 3) float64 of ``points`` (N, 3) metres, from the neighbours within
    ``radius`` metres (at most ``max_nn``); their signs are arbitrary."""
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=max_nn))
    n = np.asarray(pcd.normals)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def _tent(c: np.ndarray, cos_thr: float) -> np.ndarray:
    """The vote of a normal at |cos| ``c`` to an axis: 1 on the axis (either sign), falling
    linearly to 0 at ``cos_thr`` and beyond."""
    return np.clip((c - cos_thr) / (1.0 - cos_thr), 0.0, None)


def _votes(normals: np.ndarray, axes: np.ndarray, cos_thr: float) -> np.ndarray:
    """(A,) soft votes of ``normals`` (N, 3) for each of ``axes`` (A, 3): the sum of their tents."""
    return _tent(np.abs(normals @ axes.T), cos_thr).sum(axis=0)


def _frame_votes(normals: np.ndarray, frames: np.ndarray, cos_thr: float) -> np.ndarray:
    """(F,) votes for each of ``frames`` (F, 3, 3): each normal votes for its nearest axis only."""
    c = np.abs(normals @ frames.transpose(1, 0, 2).reshape(3, -1)).reshape(len(normals), len(frames), 3)
    return _tent(c.max(axis=2), cos_thr).sum(axis=0)


def manhattan_frame(normals: np.ndarray, angle_deg: float = 10.0, candidates: int = 400,
                    voters: int = 4000, refine_iterations: int = 5, seed: int = 0) -> ManhattanFrame:
    """The Manhattan frame of unit ``normals`` (N, 3), N >= 3.

    The first axis is the candidate direction (a sample of the normals) with the most votes; the
    second the candidate nearly perpendicular to it, projected into its plane, whose frame (with
    the cross product as third axis) has the most votes (the votes of a sample of ``voters``
    normals: the choice needs counts, not every normal). Then ``refine_iterations`` rounds assign
    each normal within ``angle_deg`` of an axis to it and fit the rotation to those normals
    (orthogonal Procrustes, the normals' signs matched to the axes)."""
    n = np.asarray(normals, np.float64)
    if n.ndim != 2 or n.shape[1] != 3 or len(n) < 3:
        raise ValueError(f"normals must be (N, 3) with N >= 3, got shape {n.shape}")
    cos_thr = float(np.cos(np.deg2rad(angle_deg)))
    sin_thr = float(np.sin(np.deg2rad(angle_deg)))
    rng = np.random.default_rng(seed)
    vote = n[rng.choice(len(n), size=min(voters, len(n)), replace=False)]
    cand = vote[:candidates]   # a random sample already
    a1 = cand[int(np.argmax(_votes(vote, cand, cos_thr)))]
    # second-axis candidates: the normals nearly perpendicular to a1, projected into its plane
    perp = vote[np.abs(vote @ a1) < sin_thr]
    if len(perp) == 0:   # a single dominant plane: any perpendicular will do, support says the rest
        perp = np.cross(a1, np.eye(3)[int(np.argmin(np.abs(a1)))])[None]
    perp = perp[:candidates]
    perp = perp - np.outer(perp @ a1, a1)
    perp /= np.linalg.norm(perp, axis=1, keepdims=True)
    frames = np.stack([np.broadcast_to(a1, perp.shape), perp, np.cross(a1, perp)], axis=2)
    R = frames[int(np.argmax(_frame_votes(vote, frames, cos_thr)))]
    for _ in range(refine_iterations):
        c = n @ R                                   # (N, 3): cosines to each axis
        k = np.abs(c).argmax(axis=1)
        near = np.abs(c[np.arange(len(n)), k]) >= cos_thr
        if near.sum() < 3:
            break
        signed = n[near] * np.sign(c[near, k[near]])[:, None]
        # Procrustes: the rotation taking e_k to the signed normals assigned to axis k
        H = signed.T @ np.eye(3)[k[near]]
        U, _, Vt = np.linalg.svd(H)
        R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    R = orthonormalize(R)
    c = np.abs(n @ R).max(axis=1)
    return ManhattanFrame(R, float((c >= cos_thr).mean()))


def cloud_frame(points: np.ndarray, normal_radius: float, angle_deg: float) -> ManhattanFrame:
    """:func:`manhattan_frame` of ``points`` (N, 3) metres, N >= 3, from their normals within
    ``normal_radius`` metres."""
    return manhattan_frame(cloud_normals(points, normal_radius), angle_deg=angle_deg)


def frame_turns(M_src: np.ndarray, M_tgt: np.ndarray) -> np.ndarray:
    """(24, 3, 3) float64 rotations M_tgt G M_src^T, G over the octahedral group (identity first),
    from the two clouds' frames (3, 3): turns of src, one of which aligns the two frames' axes as
    the true rotation does."""
    return np.einsum("ij,gjk,lk->gil", M_tgt, rotation_group(24), M_src)


def frame_hypotheses(src: np.ndarray, tgt: np.ndarray, normal_radius: float, angle_deg: float) -> np.ndarray:
    """:func:`frame_turns` of the Manhattan frames of src (N, 3) and tgt (M, 3) metres."""
    return frame_turns(cloud_frame(src, normal_radius, angle_deg).R, cloud_frame(tgt, normal_radius, angle_deg).R)
