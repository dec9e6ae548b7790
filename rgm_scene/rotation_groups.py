"""The finite rotation groups that serve as test-time rotation hypotheses (beyond the paper).

A model trained with small rotation augmentation registers a pair only when the two clouds are
already roughly aligned in orientation. Running pass 1 once per element of a finite rotation group
(src turned about its centroid) bounds the remaining misalignment of the best element by the
group's covering radius: the largest angle from any rotation to the nearest element. The groups
are the proper symmetry groups of the tetrahedron (12 elements), octahedron (24) and icosahedron
(60); their covering radii are measured by :func:`covering_radius_deg` (tests/method/
test_rotation_groups.py checks them against a dense sample of SO(3)).
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np

GROUP_ORDERS = (1, 12, 24, 60)   # 1: no search (the paper), src as given
# matching.rotation_frame: the group acts in src's own axes (none), or between the two clouds'
# Manhattan frames (rgm_scene.manhattan; the octahedral group only)
ROTATION_FRAMES = ("none", "manhattan")
MOVED_CLOUDS = ("src", "tgt")   # matching.moved_cloud: the cloud the hypotheses and later passes move


def _axis_angle(axis, deg: float) -> np.ndarray:
    """(3, 3) rotation by ``deg`` degrees about ``axis`` (Rodrigues)."""
    k = np.asarray(axis, dtype=np.float64)
    k = k / np.linalg.norm(k)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    a = np.deg2rad(deg)
    return np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K


def _closure(generators) -> np.ndarray:
    """Every product of ``generators`` ((3, 3) rotations): the finite group they generate, the
    identity first, then in order of discovery (breadth first), so the order is reproducible."""
    elems = [np.eye(3)]
    keys = {tuple(np.round(np.eye(3), 6).ravel())}
    frontier = [np.eye(3)]
    while frontier:
        nxt = []
        for g in frontier:
            for h in generators:
                p = h @ g
                key = tuple(np.round(p, 6).ravel() + 0.0)   # + 0.0: -0.0 and 0.0 are one key
                if key not in keys:
                    keys.add(key)
                    elems.append(p)
                    nxt.append(p)
        frontier = nxt
        if len(elems) > 60:
            raise AssertionError("the generators do not generate a finite group of order <= 60")
    return np.stack(elems)


@lru_cache(maxsize=None)
def _group(order: int) -> np.ndarray:
    if order == 1:
        return np.eye(3)[None]
    if order == 12:     # tetrahedral: 180 deg about x, 120 deg about the body diagonal
        gens = [_axis_angle([1, 0, 0], 180), _axis_angle([1, 1, 1], 120)]
    elif order == 24:   # octahedral: 90 deg about x, 120 deg about the body diagonal
        gens = [_axis_angle([1, 0, 0], 90), _axis_angle([1, 1, 1], 120)]
    else:               # icosahedral: 72 deg about a vertex (0, 1, phi), 120 deg about the body diagonal
        phi = (1 + 5 ** 0.5) / 2
        gens = [_axis_angle([0, 1, phi], 72), _axis_angle([1, 1, 1], 120)]
    g = _closure(gens)
    if len(g) != order:
        raise AssertionError(f"rotation group of order {order} came out with {len(g)} elements")
    return g


def check_group_order(order, name: str) -> None:
    """ValueError naming ``name`` unless ``order`` is one of GROUP_ORDERS."""
    if order not in GROUP_ORDERS:
        raise ValueError(f"{name} must be one of {', '.join(map(str, GROUP_ORDERS))} (1 = off), got {order!r}")


def rotation_group(order: int) -> np.ndarray:
    """The rotation group of ``order`` (GROUP_ORDERS) as (order, 3, 3) float64, the identity first."""
    if order not in GROUP_ORDERS:
        raise ValueError(f"no rotation group of order {order} (choose from {', '.join(map(str, GROUP_ORDERS))})")
    return _group(order).copy()


def covering_radius_deg(group: np.ndarray, samples: np.ndarray) -> float:
    """The largest angle (degrees) from any of ``samples`` ((S, 3, 3) rotations) to its nearest
    element of ``group`` ((K, 3, 3)): the group's covering radius as far as the samples reach."""
    # the angle between R and G is arccos((trace(G^T R) - 1) / 2); the nearest G has the largest trace
    tr = np.einsum("kij,sij->sk", group, samples)
    best = np.clip((tr.max(axis=1) - 1) / 2, -1.0, 1.0)
    return float(np.rad2deg(np.arccos(best)).max())
