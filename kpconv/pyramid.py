"""Multi-level stacked batch for KPFCN: points, neighbours, pools, upsamples per level.

Level 0 is the input (already voxelised at first_dl); level l+1 = grid_subsample(level l,
first_dl * 2**(l+1)). With dl_l = first_dl * 2**l and r_l = radius_ratio * dl_l:
  neighbors[l]  level l -> level l within r_l, capped at neighbor_limits[l];
  pools[l]      level l+1 -> level l within r_l, capped at neighbor_limits[l];
  upsamples[l]  level l -> level l+1 within max(r_{l+1}, 1.75 dl_{l+1}), capped at neighbor_limits[l+1]. Each level-l
                point lies in a level-(l+1) voxel whose barycentre is closer than its diagonal
                sqrt(3) dl_{l+1} < r_{l+1}, so column 0 is always the true nearest coarse point.
Grid subsampling runs with the Numba kernels on CPU. The radius searches run where the neighbour
backend says (kpconv.neighbors.resolve_backend for `device`): with Numba on CPU, then moved to
`device`; with pykeops or torch, on `device` itself (the levels are moved there first), so a CUDA
model gets its tables built beside it. Every backend gives the same tables.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, List, Optional, Sequence

import numpy as np
import torch

from .checks import check_lengths, check_points, check_positive
from .grid import grid_subsample
from .neighbors import count_radius_neighbors, radius_neighbors, resolve_backend

# Upsample radius, in coarse voxels: above the voxel diagonal sqrt(3), so no point lacks a neighbour.
_UP_RATIO_MIN = 1.75


@dataclass
class Pyramid:
    """L levels of a stacked batch (torch tensors); shadow index of a level-l array = N_l."""
    points: List[torch.Tensor]      # L x (N_l, 3) float32, metres
    lengths: List[torch.Tensor]     # L x (B,) int64
    neighbors: List[torch.Tensor]   # L x (N_l, K_l) int64 into level l
    pools: List[torch.Tensor]       # (L-1) x (N_{l+1}, K) int64 into level l
    upsamples: List[torch.Tensor]   # (L-1) x (N_l, K) int64 into level l+1
    voxel_sizes: List[float]        # L, metres
    neighbor_backend: str = "numba"  # the radius search that built the tables (resolve_backend's answer)

    def to(self, device) -> "Pyramid":
        mv = lambda ts: [t.to(device) for t in ts]  # noqa: E731
        return Pyramid(mv(self.points), mv(self.lengths), mv(self.neighbors), mv(self.pools),
                       mv(self.upsamples), list(self.voxel_sizes), self.neighbor_backend)

    @property
    def num_layers(self) -> int:
        return len(self.points)


def _as_numpy_points(points, lengths):
    if torch.is_tensor(points):
        points = points.detach().cpu().numpy()
    if not isinstance(points, np.ndarray):
        raise ValueError(f"points must be a numpy array or torch tensor, got {type(points).__name__}")
    check_points(points)
    return np.ascontiguousarray(points), check_lengths(lengths, points.shape[0])


def _check_common(num_layers, first_dl, radius_ratio):
    if isinstance(num_layers, bool) or not isinstance(num_layers, (int, np.integer)) or num_layers < 1:
        raise ValueError(f"num_layers must be an int >= 1, got {num_layers!r}")
    return check_positive(first_dl, "first_dl"), check_positive(radius_ratio, "radius_ratio")


def _levels(points, lengths, num_layers, first_dl):
    pts, lens = [points], [lengths]
    for l in range(1, num_layers):
        p, n = grid_subsample(pts[-1], lens[-1], first_dl * 2 ** l)
        pts.append(p)
        lens.append(n)
    return pts, lens


def build_pyramid(points, lengths, num_layers: int = 4, first_dl: float = 0.025, radius_ratio: float = 2.5,
                  neighbor_limits: Optional[Sequence[Optional[int]]] = None, device="cpu",
                  neighbor_backend: str = "auto") -> Pyramid:
    """Pyramid of a stacked batch: points (N, 3) float32 metres (voxelised at first_dl), lengths (B,).

    neighbor_limits: None (uncapped) or one cap (int or None) per level. device: where the
    tensors go. neighbor_backend: "auto" | "numba" | "torch" | "keops", resolved for `device` by
    kpconv.neighbors.resolve_backend ("auto": Numba for a CPU device, pykeops or else torch for
    CUDA); the answer is recorded in Pyramid.neighbor_backend.
    """
    points, lengths = _as_numpy_points(points, lengths)
    first_dl, radius_ratio = _check_common(num_layers, first_dl, radius_ratio)
    if neighbor_limits is None:
        limits = [None] * num_layers
    else:
        limits = list(neighbor_limits)
        if len(limits) < num_layers:
            raise ValueError(f"neighbor_limits has {len(limits)} entries but num_layers is {num_layers}")
    device = torch.device(device)
    backend = resolve_backend(neighbor_backend, device)
    pts, lens = _levels(points, lengths, num_layers, first_dl)
    dls = [first_dl * 2 ** l for l in range(num_layers)]
    # Numba searches the numpy levels; the other backends search tensors already on `device`
    where = pts if backend == "numba" else [torch.from_numpy(p).to(device) for p in pts]

    def search(q: int, s: int, r: float, lim):
        """Level q's points -> level s's within r metres, capped at lim."""
        return radius_neighbors(where[q], where[s], lens[q], lens[s], r, lim, backend=backend)

    neighbors, pools, upsamples = [], [], []
    for l in range(num_layers):
        r = radius_ratio * dls[l]
        neighbors.append(search(l, l, r, limits[l]))
        if l + 1 < num_layers:
            pools.append(search(l + 1, l, r, limits[l]))
            r_up = max(radius_ratio, _UP_RATIO_MIN) * dls[l + 1]
            up = search(l, l + 1, r_up, limits[l + 1])
            if up.shape[0] and (up.shape[1] == 0 or bool((up[:, 0] == pts[l + 1].shape[0]).any())):
                # cannot happen for a grid-subsampled level; a violation means a kernel bug
                raise RuntimeError(f"upsample level {l}: a point has no coarse neighbour within {r_up} m")
            upsamples.append(up)
    t = lambda a: (a if torch.is_tensor(a) else torch.from_numpy(a)).to(device)  # noqa: E731
    return Pyramid(points=[t(p) for p in where], lengths=[t(n.astype(np.int64)) for n in lens],
                   neighbors=[t(a) for a in neighbors], pools=[t(a) for a in pools],
                   upsamples=[t(a) for a in upsamples], voxel_sizes=dls, neighbor_backend=backend)


def calibrate_neighbor_limits(samples: Iterable, num_layers: int = 4, first_dl: float = 0.025,
                              radius_ratio: float = 2.5, percentile: float = 80) -> List[int]:
    """Per-level neighbour cap: the `percentile` of uncapped neighbourhood sizes over samples.

    samples: iterable of (points (N, 3) float32 metres voxelised at first_dl, lengths (B,)).
    KPConv's rule (a cap that leaves `percentile` % of the neighbourhoods untouched).
    """
    first_dl, radius_ratio = _check_common(num_layers, first_dl, radius_ratio)
    if not 0 < percentile <= 100:
        raise ValueError(f"percentile must be in (0, 100], got {percentile}")
    counts = [[] for _ in range(num_layers)]
    for points, lengths in samples:
        points, lengths = _as_numpy_points(points, lengths)
        pts, lens = _levels(points, lengths, num_layers, first_dl)
        for l in range(num_layers):
            r = radius_ratio * first_dl * 2 ** l
            counts[l].append(count_radius_neighbors(pts[l], pts[l], lens[l], lens[l], r))
    if not counts[0]:
        raise ValueError("samples is empty: need at least one (points, lengths) to calibrate")
    limits = []
    for l in range(num_layers):
        c = np.concatenate(counts[l])
        if c.size == 0:
            raise ValueError(f"no points at level {l} in the samples: cannot calibrate")
        limits.append(max(1, int(np.ceil(np.percentile(c, percentile)))))
    return limits
