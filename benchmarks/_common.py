"""What the benchmark scripts share: their input data when the real 3DMatch pairs are absent (a
clone without ../shared), timing a call, and writing their results.

The scripts import it as ``benchmarks._common``; run them from the checkout as
``python -m benchmarks.<name>``.
"""
from __future__ import annotations

import json
import statistics
import time
from pathlib import Path
from typing import Callable, Optional, Tuple

import numpy as np

PAIR_SAMPLES = 250       # room_corner_pair's default: ~24k + 17k points at 2.5 cm, a voxelised real pair
FULL_RES_SAMPLES = 350   # ~350k + 250k raw points, the two largest full-resolution real fragments


def timed(fn: Callable, repeats: int, sync: Callable[[], None] = lambda: None,
          slow_s: Optional[float] = None):
    """(seconds of a first warm-up call, median seconds of ``repeats`` further calls (None for 0),
    last result). ``sync`` waits for queued device work after each call; a warm-up slower than
    ``slow_s`` seconds cuts the further calls to one."""
    t = time.perf_counter()
    out = fn()
    sync()
    first = time.perf_counter() - t
    if slow_s is not None and first > slow_s:
        repeats = 1
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        sync()
        times.append(time.perf_counter() - t)
    return first, statistics.median(times) if times else None, out


def write_json(path, result) -> None:
    """Write ``result`` as indented JSON to ``path`` (folders created) and say so; None: nothing."""
    if path is None:
        return
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=2))
    print(f"wrote {path}")


def room_corner_pair(seed: int = 0, samples: int = PAIR_SAMPLES) -> Tuple[np.ndarray, np.ndarray]:
    """Two overlapping views of a 1.9 m room corner (floor, two walls, a box) with 2 mm noise:
    (src (N, 3), tgt (M, 3)) float32 metres, deterministic for a seed. ``samples`` points along
    each side of a wall: 250 puts them every 7.6 mm, and 2.5 cm voxels then leave about
    24k + 17k points, near the real redkitchen_0_5_regtr pair's 19k + 19k; the point count grows
    with samples squared."""
    rng = np.random.default_rng(seed)
    n_box = max(2, round(samples * 0.24))

    def plane(origin, u, v, nu, nv):
        a, b = np.meshgrid(np.linspace(0, 1, nu), np.linspace(0, 1, nv))
        return np.asarray(origin, float) + a.reshape(-1, 1) * u + b.reshape(-1, 1) * v

    parts = [plane(np.zeros(3), [2.5, 0, 0], [0, 2.5, 0], samples, samples),          # floor
             plane(np.zeros(3), [2.5, 0, 0], [0, 0, 2.5], samples, samples),          # wall y = 0
             plane(np.zeros(3), [0, 2.5, 0], [0, 0, 2.5], samples, samples),          # wall x = 0
             plane([0.9, 0.9, 0.6], [0.6, 0, 0], [0, 0.6, 0], n_box, n_box),          # box top
             plane([0.9, 0.9, 0.0], [0.6, 0, 0], [0, 0, 0.6], n_box, n_box),          # box side
             plane([0.9, 0.9, 0.0], [0, 0.6, 0], [0, 0, 0.6], n_box, n_box)]          # box side
    room = np.concatenate(parts) * 0.76 + rng.normal(0, 0.002, (sum(len(p) for p in parts), 3))
    src = room[room[:, 0] + room[:, 1] < 2.4]
    tgt = room[room[:, 0] + room[:, 1] > 0.9]
    # Tilt the room: planes lying on voxel boundaries would straddle two voxel layers.
    a, b = np.radians(30.0), np.radians(20.0)
    rot = (np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
           @ np.array([[1, 0, 0], [0, np.cos(b), -np.sin(b)], [0, np.sin(b), np.cos(b)]]))
    return (src @ rot.T).astype(np.float32), (tgt @ rot.T).astype(np.float32)


def real_or_generated_pair(data: Path, name: str,
                           samples: int = PAIR_SAMPLES) -> Tuple[np.ndarray, np.ndarray, str]:
    """(src (N, 3), tgt (M, 3) float32 metres, which data it is): the real pair ``data/pairs/<name>``,
    or :func:`room_corner_pair` with ``samples`` when that folder is absent."""
    d = Path(data) / "pairs" / name
    if (d / "src.npy").is_file() and (d / "tgt.npy").is_file():
        return (np.load(d / "src.npy").astype(np.float32), np.load(d / "tgt.npy").astype(np.float32),
                f"real 3DMatch pair {name}")
    src, tgt = room_corner_pair(samples=samples)
    return src, tgt, f"generated room-corner pair ({samples} samples per side; {d} not found)"
