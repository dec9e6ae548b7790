"""radius_neighbors(backend=...) and build_pyramid(neighbor_backend=...): the "auto" rule, and the
Numba, torch and pykeops backends against each other and scipy cKDTree on a small room-like scan.

On CPU the three backends give identical arrays (distances in float64 with the same rounding, ties
by index, the strict radius); the tests compare arrays exactly. pykeops' modules are compiled on
first use and cached on disk: with the cache filled (as by tests/backbone/test_neighbors_keops.py)
this module takes about 10 s on 2 cores; into an empty cache its K buckets (8, 16, 48, 64) and the
count reduction add about 15 s each. Its tests are skipped where pykeops cannot compile.
"""
import numpy as np
import pytest
import torch

from kpconv import neighbors, neighbors_keops
from kpconv.grid import grid_subsample
from kpconv.neighbors import radius_neighbors, resolve_backend
from kpconv.pyramid import build_pyramid

from test_neighbors import _ball_reference, _check_rows

_KEOPS_OK, _KEOPS_WHY = neighbors_keops.keops_available()
needs_keops = pytest.mark.skipif(not _KEOPS_OK, reason=f"pykeops cannot compile here: {_KEOPS_WHY}")
BACKENDS = ["numba", "torch", pytest.param("keops", marks=needs_keops)]
DL = 0.05


def _room_pair(seed=0):
    """Two overlapping views of a 1.6 m room corner (floor, two walls, a box; 2 mm noise), voxelised
    at DL: (points (N, 3) float32 metres, lengths (2,)), about 1.5k + 1.5k points."""
    rng = np.random.default_rng(seed)

    def plane(o, u, v, n):
        return np.asarray(o) + rng.random((n, 1)) * np.asarray(u) + rng.random((n, 1)) * np.asarray(v)

    room = np.concatenate([plane([0, 0, 0], [1.6, 0, 0], [0, 1.6, 0], 8000),
                           plane([0, 0, 0], [1.6, 0, 0], [0, 0, 1.0], 5000),
                           plane([0, 0, 0], [0, 1.6, 0], [0, 0, 1.0], 5000),
                           plane([0.6, 0.6, 0.4], [0.4, 0, 0], [0, 0.4, 0], 600),
                           plane([0.6, 0.6, 0.0], [0.4, 0, 0], [0, 0, 0.4], 600)])
    room += rng.normal(0.0, 0.002, room.shape)
    a = np.radians(25.0)  # tilted: planes on voxel boundaries would straddle two layers
    rot = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    room = room @ rot.T
    src, tgt = room[room[:, 0] < 1.0], room[room[:, 0] > 0.3]
    return grid_subsample(np.concatenate([src, tgt]).astype(np.float32), np.array([len(src), len(tgt)]), DL)


@pytest.fixture(scope="module")
def scan():
    return _room_pair()


def test_auto_rule(monkeypatch):
    assert resolve_backend("auto", "cpu") == "numba"
    assert resolve_backend("auto", torch.device("cpu")) == "numba"
    for b in ("numba", "torch"):
        assert resolve_backend(b, "cuda") == b  # explicit choices are kept (numba: via the CPU)
    # CUDA: pykeops when it works on that device, else the torch brute force; never a CUDA call here
    monkeypatch.setattr(neighbors_keops, "keops_available", lambda dev: (True, ""))
    assert resolve_backend("auto", "cuda:0") == "keops"
    monkeypatch.setattr(neighbors_keops, "keops_available", lambda dev: (False, "no nvrtc"))
    assert resolve_backend("auto", "cuda") == "torch"
    with pytest.raises(RuntimeError, match="no nvrtc"):
        resolve_backend("keops", "cpu")
    with pytest.raises(ValueError, match="backend must be one of"):
        resolve_backend("open3d", "cpu")
    p, n = _room_pair()
    with pytest.raises(ValueError, match="backend must be one of"):
        radius_neighbors(p, p, n, n, 0.1, backend="cuda")


@pytest.mark.parametrize("backend", BACKENDS)
def test_uncapped_sets_equal_ckdtree(scan, backend):
    p, n = scan
    r = 2.5 * DL
    out = radius_neighbors(p, p, n, n, r, backend=backend)
    _check_rows(out, p, p, n, n, _ball_reference(p, p, n, n, r), r)
    np.testing.assert_array_equal(out, radius_neighbors(p, p, n, n, r, backend="numba"))


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("limit", [1, 12, 36])
def test_capped_equals_numba(scan, backend, limit):
    p, n = scan
    coarse, nc = grid_subsample(p, n, 2 * DL)
    for q, s, ql, sl in ((p, p, n, n), (coarse, p, nc, n), (p, coarse, n, nc)):  # neighbours, pools, upsamples
        expect = radius_neighbors(q, s, ql, sl, 2.5 * DL, limit, backend="numba")
        got = radius_neighbors(torch.from_numpy(q), torch.from_numpy(s), ql, sl, 2.5 * DL, limit, backend=backend)
        assert torch.is_tensor(got) and got.dtype == torch.int64
        np.testing.assert_array_equal(got.numpy(), expect)
    assert radius_neighbors(p, p, n, n, 2.5 * DL).shape[1] > 12  # the caps 1 and 12 cut


@pytest.mark.parametrize("backend", BACKENDS)
def test_ties_straddling_the_cap_keep_the_lower_index(backend):
    # integer lattice with duplicates: most distances tie, also across the cap
    rng = np.random.default_rng(1)
    g = rng.integers(0, 6, (1200, 3)).astype(np.float32) * 0.1
    ql = np.array([500, 700])
    for limit in (3, 10, 40):
        np.testing.assert_array_equal(radius_neighbors(g, g, ql, ql, 0.25, limit, backend=backend),
                                      radius_neighbors(g, g, ql, ql, 0.25, limit, backend="numba"))


def test_pyramid_is_the_same_with_every_backend(scan, monkeypatch):
    p, n = scan
    limits = [20, 20, 20, 20]
    ref = build_pyramid(p, n, 4, DL, 2.5, limits, neighbor_backend="numba")
    assert ref.neighbor_backend == "numba"
    assert build_pyramid(p, n, 4, DL, 2.5, limits).neighbor_backend == "numba"  # auto on CPU
    calls = []
    real = neighbors._radius_neighbors_torch
    monkeypatch.setattr(neighbors, "_radius_neighbors_torch", lambda *a, **k: calls.append(1) or real(*a, **k))
    names = ["torch"] + (["keops"] if _KEOPS_OK else [])
    for name in names:
        pyr = build_pyramid(torch.from_numpy(p), torch.from_numpy(n), 4, DL, 2.5, limits, device="cpu",
                            neighbor_backend=name)
        assert pyr.neighbor_backend == name and pyr.to("cpu").neighbor_backend == name
        for field in ("points", "lengths", "neighbors", "pools", "upsamples"):
            for a, b in zip(getattr(pyr, field), getattr(ref, field)):
                assert a.device.type == "cpu" and a.dtype == b.dtype
                assert torch.equal(a, b), (name, field)
    assert len(calls) == 10  # the torch pyramid really ran the torch search: 4 + 3 + 3 calls
