"""Rigid KPConv with linear influence.

    out_i = 1/n_i * sum_k W_k^T sum_{j in N(i)} max(0, 1 - ||(x_j - x_i) - k_k|| / sigma) f_j

with W of shape (K, C_in, C_out) and n_i the number of real (non-shadow) neighbours of i, at least 1.

Averaging (the 1/n_i): the original KPConv sums; Predator and GeoTransformer (the 3DMatch line whose
settings we follow) divide by the neighbour count. We divide, so a point's response does not grow
with the local density (neighbour counts range from 1 to the cap, and uncapped levels vary more);
``average=False`` gives the plain sum. Our count is the number of non-shadow indices, not Predator's
count of neighbours with a positive feature sum (which depends on the features' signs).

Shadow neighbours (index == N_support) read a padding point placed far away (so every influence is
zero) with a zero feature, so they contribute nothing whatever the kernel.

Coordinates are inputs, not parameters: the influence weights are computed without gradient, and
depend only on (queries, supports, neighbour table, kernel points, sigma). An InfluenceCache lets
every KPConv of one forward pass that reads the same table with the same kernel reuse them
(KPFCN.forward makes one per call); kpconv_influence computes them alone.

Two implementations give the same operator (the tests hold them to each other and to a naive loop):
  * torch ops (any device): influence by |a|^2 - 2 a.k + |k|^2, features gathered into (n, H, C_in)
    chunks and contracted with einsum;
  * on CPU with ``cpu_kernels=True``: the Numba kernels of kpconv.cpu_kernels, which never
    materialise the gathered features and whose backward uses a reverse neighbour table instead of
    index_put (see that module for why). Sums are taken in another order, so results differ from
    the torch ops by float rounding only.
"""
from __future__ import annotations

import math
from typing import Optional

import numpy as np
import torch
from torch import nn
from torch.autograd.function import once_differentiable

from kpconv import cpu_kernels as _cpu
from kpconv.config import FRAME_AXES
from kpconv.kernel_points import kernel_points as _kernel_points
from kpconv.local_frames import local_frames

# Bound on the elements of one chunk's (n, H, max(K, C_in)) temporaries, so a 40k-point level at
# full width stays within a few hundred MB of working memory on CPU.
_CHUNK_ELEMENTS = 1 << 24
_FAR = 1.0e6
# dtypes the Numba kernels take (the CPU path falls back to torch ops for others, e.g. float16)
_NUMPY_DTYPES = {torch.float32: np.float32, torch.float64: np.float64, torch.int64: np.int64}


def _check_tensors(**named):
    for name, (t, nd) in named.items():
        if not isinstance(t, torch.Tensor):
            raise ValueError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
        if t.dim() != nd:
            raise ValueError(f"{name} must have {nd} dimensions, got shape {tuple(t.shape)}")


def _check_geometry(q_points, s_points, neighbors, kernel_points, sigma):
    _check_tensors(q_points=(q_points, 2), s_points=(s_points, 2), neighbors=(neighbors, 2),
                   kernel_points=(kernel_points, 2))
    if q_points.shape[1] != 3 or s_points.shape[1] != 3 or kernel_points.shape[1] != 3:
        raise ValueError("q_points, s_points and kernel_points must have shape (N, 3)")
    if neighbors.dtype != torch.int64:
        raise ValueError(f"neighbors must be int64, got {neighbors.dtype}")
    if neighbors.shape[0] != q_points.shape[0]:
        raise ValueError(f"neighbors has {neighbors.shape[0]} rows for {q_points.shape[0]} queries")
    if not sigma > 0:
        raise ValueError(f"sigma must be > 0, got {sigma!r}")
    if neighbors.numel() and any(int(v) < 0 or int(v) > s_points.shape[0] for v in torch.aminmax(neighbors)):
        raise ValueError(f"neighbor indices must lie in [0, {s_points.shape[0]}] (the last is the shadow)")


def _check_features(s_points, s_feats, kernel_points, weight):
    _check_tensors(s_feats=(s_feats, 2), weight=(weight, 3))
    if s_feats.shape[0] != s_points.shape[0]:
        raise ValueError(f"s_feats has {s_feats.shape[0]} rows for {s_points.shape[0]} support points")
    k, c_in, _ = weight.shape
    if kernel_points.shape[0] != k:
        raise ValueError(f"weight has {k} kernel slices for {kernel_points.shape[0]} kernel points")
    if s_feats.shape[1] != c_in:
        raise ValueError(f"s_feats has {s_feats.shape[1]} channels, the weight expects {c_in}")


def _empty(shape, dtype: torch.dtype) -> torch.Tensor:
    """An uninitialised CPU tensor for a kernel to overwrite, allocated by numpy: torch.empty under
    torch.use_deterministic_algorithms(True) (training's exact-resume mode) first fills it with NaN,
    one more pass over the largest arrays of the forward for nothing."""
    return torch.from_numpy(np.empty(shape, dtype=_NUMPY_DTYPES[dtype]))


def _use_cpu_kernels(cpu_kernels: bool, *tensors) -> bool:
    return cpu_kernels and all(t.device.type == "cpu" and t.dtype in _NUMPY_DTYPES for t in tensors)


class Influence:
    """Influence weights of one (queries, supports, neighbour table, kernel, sigma) set, no gradient.

    neighbors: the (contiguous) (Nq, H) table they belong to; counts (Nq, 1): its number of real
    neighbours per row, at least 1, in `dtype`; num_supports Ns. The weights are kept either dense,
    (Nq, H, K) in `dtype` (torch ops), or sparse as kpconv.cpu_kernels stores them (`sparse` =
    (slot_offsets, kernel_index, weights) numpy arrays; CPU kernels). The reverse neighbour table
    the CPU backward needs is built on first use and kept, so convolutions sharing this object
    share it too.
    """

    def __init__(self, neighbors: torch.Tensor, counts: torch.Tensor, num_supports: int, num_kernel_points: int,
                 dtype: torch.dtype, weights: Optional[torch.Tensor] = None, sparse=None):
        self.neighbors, self.counts, self.num_supports = neighbors, counts, num_supports
        self.shape = (*neighbors.shape, num_kernel_points)
        self.dtype, self.sparse, self._weights, self._reverse = dtype, sparse, weights, None

    @property
    def weights(self) -> torch.Tensor:
        """Dense (Nq, H, K) weights (built from the sparse form on first use)."""
        if self._weights is None:
            out = _empty(self.shape, self.dtype)
            _cpu.densify(*self.sparse, out.numpy())
            self._weights = out
        return self._weights

    def reverse_table(self):
        """(order, offsets) numpy int64 of kpconv.cpu_kernels.reverse_table (CPU only)."""
        if self._reverse is None:
            self._reverse = _cpu.reverse_table(self.neighbors.numpy(), self.num_supports)
        return self._reverse


def _influence_torch(q_points, s_points, neighbors, kp, sigma, dtype, frames=None, radial=False):
    nq, h = neighbors.shape
    k = kp.shape[0]
    s_pad = torch.cat([s_points.to(dtype), s_points.new_full((1, 3), _FAR).to(dtype)], 0)
    kp = kp.to(dtype)
    kp_sq = (kp * kp).sum(1)                                           # (K,)
    chunk = max(1, _CHUNK_ELEMENTS // (h * max(k, 3)))
    parts = []
    for start in range(0, nq, chunk):
        inds = neighbors[start:start + chunk]
        rel = s_pad[inds] - q_points[start:start + chunk].to(dtype)[:, None, :]
        if frames is not None:
            rel = torch.einsum("nij,nhj->nhi", frames[start:start + chunk].to(dtype), rel)
            if radial:
                rel = torch.stack([torch.hypot(rel[..., 0], rel[..., 1]), torch.zeros_like(rel[..., 1]),
                                   rel[..., 2]], -1)
        rel = rel.reshape(-1, 3)
        # ||rel - k||^2 = |rel|^2 - 2 rel.k + |k|^2: no (n,H,K,3) temporary; then the influence
        # max(0, 1 - d / sigma) in place, one (n*H, K) buffer in all.
        infl = torch.addmm((rel * rel).sum(1, keepdim=True), rel, kp.T, alpha=-2.0).add_(kp_sq)
        infl = infl.clamp_(min=0.0).sqrt_().mul_(-1.0 / sigma).add_(1.0).clamp_(min=0.0)
        parts.append(infl.reshape(inds.shape[0], h, k))
    return torch.cat(parts, 0) if len(parts) > 1 else parts[0]


@torch.no_grad()
def kpconv_influence(q_points: torch.Tensor, s_points: torch.Tensor, neighbors: torch.Tensor,
                     kernel_points: torch.Tensor, sigma: float, dtype: torch.dtype = torch.float32,
                     cpu_kernels: bool = True, frames: Optional[torch.Tensor] = None,
                     radial: bool = False) -> Influence:
    """Influence weights max(0, 1 - ||(s_j - q_i) - k_m|| / sigma) of every (query, neighbour slot,
    kernel point), shadow slots 0, and the real-neighbour counts.

    q_points (Nq,3), s_points (Ns,3), kernel_points (K,3) metres; neighbors (Nq,H) int64 into
    s_points, shadow = Ns; sigma metres; frames: None, or (Nq,3,3) per-query frames
    (kpconv.local_frames), the offset then read as frames[i] @ (s_j - q_i); radial (with frames):
    that offset (x, y, z) read as (sqrt(x^2 + y^2), 0, z), its distance from the frame's z axis and
    its height along it, so the frames' x and y axes play no part.
    -> Influence with weights (Nq,H,K) in `dtype`.
    """
    _check_geometry(q_points, s_points, neighbors, kernel_points, sigma)
    if frames is not None and (not isinstance(frames, torch.Tensor) or frames.shape != (q_points.shape[0], 3, 3)):
        raise ValueError(f"frames must be a ({q_points.shape[0]}, 3, 3) tensor, got "
                         f"{tuple(frames.shape) if isinstance(frames, torch.Tensor) else type(frames).__name__}")
    if radial and frames is None:
        raise ValueError("radial offsets need frames (the axis they are measured from)")
    nq, h = neighbors.shape
    k = kernel_points.shape[0]
    ns = s_points.shape[0]
    neighbors = neighbors.contiguous()
    counts = (neighbors < ns).sum(1, keepdim=True).clamp(min=1).to(dtype)
    if _use_cpu_kernels(cpu_kernels, q_points, s_points, neighbors) and dtype in _NUMPY_DTYPES:
        # Two passes over the coordinates (count, then fill the positive weights): cheaper than
        # storing the dense table, two thirds zeros, and compressing it.
        args = (q_points.contiguous().numpy(), s_points.contiguous().numpy(), neighbors.numpy(),
                np.ascontiguousarray(kernel_points.detach().cpu().double().numpy().T), float(sigma),
                np.ascontiguousarray(frames.detach().cpu().double().numpy()) if frames is not None
                else np.zeros((1, 3, 3)), frames is not None, bool(radial))
        slot_offsets = np.zeros(nq * h + 1, np.int64)
        kernel_index = np.empty(0, np.int16 if k < 2 ** 15 else np.int64)
        values = np.empty(0, _NUMPY_DTYPES[dtype])
        _cpu.influence_kernel(*args, False, slot_offsets, kernel_index, values)
        np.cumsum(slot_offsets, out=slot_offsets)
        nnz = int(slot_offsets[-1])
        kernel_index = np.empty(nnz, kernel_index.dtype)
        values = np.empty(nnz, values.dtype)
        _cpu.influence_kernel(*args, True, slot_offsets, kernel_index, values)
        return Influence(neighbors, counts, ns, k, dtype, sparse=(slot_offsets, kernel_index, values))
    if nq == 0 or h == 0:
        weights = q_points.new_zeros((nq, h, k), dtype=dtype)
    else:
        weights = _influence_torch(q_points, s_points, neighbors, kernel_points, sigma, dtype, frames, radial)
    return Influence(neighbors, counts, ns, k, dtype, weights=weights)


class InfluenceCache:
    """Influences of ONE batch (one forward pass), shared by the KPConvs that read the same queries,
    supports and neighbour table (the same tensor objects) with the same kernel points and sigma.

    An entry holds its tensors, which keeps their ids from being reused while the cache lives; make
    a new cache for each batch (KPFCN.forward does) and never keep one across batches.
    """

    def __init__(self):
        self._entries = {}
        self._frames = {}
        self.computed = 0      # number of influences computed (the rest were shared)

    def frames(self, q_points, s_points, neighbors, q_refs, cpu_kernels: bool = True) -> torch.Tensor:
        """kpconv.local_frames.local_frames of these inputs, computed on first request."""
        key = (id(q_points), id(s_points), id(neighbors), id(q_refs))
        entry = self._frames.get(key)
        if entry is None or any(a is not b for a, b in zip(entry, (q_points, s_points, neighbors, q_refs))):
            frames = local_frames(q_points, s_points, neighbors, q_refs, cpu_kernels)
            entry = (q_points, s_points, neighbors, q_refs, frames)
            self._frames[key] = entry
        return entry[4]

    def get(self, q_points, s_points, neighbors, kernel_points, sigma: float, dtype,
            cpu_kernels: bool = True, q_refs: Optional[torch.Tensor] = None, radial: bool = False) -> Influence:
        """The Influence of these inputs (arguments as kpconv_influence), computed on first request;
        with q_refs (the queries' reference points), in their local frames (shared alike)."""
        key = (id(q_points), id(s_points), id(neighbors), tuple(kernel_points.detach().flatten().tolist()),
               float(sigma), dtype, bool(cpu_kernels), None if q_refs is None else id(q_refs), bool(radial))
        entry = self._entries.get(key)
        if entry is None or entry[0] is not q_points or entry[1] is not s_points or entry[2] is not neighbors \
                or entry[3] is not q_refs:
            frames = None if q_refs is None else self.frames(q_points, s_points, neighbors, q_refs, cpu_kernels)
            infl = kpconv_influence(q_points, s_points, neighbors, kernel_points, sigma, dtype, cpu_kernels, frames,
                                    radial)
            entry = (q_points, s_points, neighbors, q_refs, infl)
            self._entries[key] = entry
            self.computed += 1
        return entry[4]


class _ContractCPU(torch.autograd.Function):
    """per_kernel (Nq,K,C) = sum_h influence[:, h, :, None] * feats[neighbors[:, h]] (Numba, CPU);
    gradient for feats only (the influence carries none)."""

    @staticmethod
    def forward(ctx, feats, infl: Influence):
        nq, _, k = infl.shape
        out = _empty((nq, k, feats.shape[1]), feats.dtype)
        _cpu.contract(*infl.sparse, infl.neighbors.numpy(), feats.detach().contiguous().numpy(), out.numpy())
        ctx.infl = infl
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, grad):
        infl = ctx.infl
        order, offsets = infl.reverse_table()
        out = _empty((infl.num_supports, grad.shape[2]), grad.dtype)
        _cpu.contract_transpose(*infl.sparse, infl.shape[1], order, offsets, grad.contiguous().numpy(), out.numpy())
        return out, None


def kpconv(q_points: torch.Tensor, s_points: torch.Tensor, neighbors: torch.Tensor, s_feats: torch.Tensor,
           kernel_points: torch.Tensor, weight: torch.Tensor, sigma: float, average: bool = True,
           influence: Optional[Influence] = None, cpu_kernels: bool = True,
           frames: Optional[torch.Tensor] = None, radial: bool = False) -> torch.Tensor:
    """Rigid KPConv.

    q_points (Nq,3), s_points (Ns,3) metres; neighbors (Nq,H) int64 into s_points, shadow = Ns;
    s_feats (Ns,C_in); kernel_points (K,3) metres (already scaled by the radius); weight (K,C_in,C_out);
    sigma metres. influence: precomputed kpconv_influence of these inputs in s_feats' dtype
    (InfluenceCache), else computed here (in `frames`, (Nq,3,3) per-query local frames, if given,
    with radial offsets if `radial`: kpconv_influence).
    cpu_kernels: the Numba path for CPU tensors.
    -> (Nq, C_out), dtype of s_feats.
    """
    _check_tensors(q_points=(q_points, 2), s_points=(s_points, 2), neighbors=(neighbors, 2),
                   s_feats=(s_feats, 2), kernel_points=(kernel_points, 2), weight=(weight, 3))
    dtype = s_feats.dtype
    if influence is not None and frames is not None:
        raise ValueError("pass frames or a precomputed influence, not both (the influence already holds its frames)")
    if influence is None:  # validates the geometry (the cache did, when it computed `influence`)
        influence = kpconv_influence(q_points, s_points, neighbors, kernel_points, sigma, dtype, cpu_kernels, frames,
                                     radial)
    _check_features(s_points, s_feats, kernel_points, weight)
    if influence.shape != (*neighbors.shape, kernel_points.shape[0]) or influence.dtype != dtype:
        raise ValueError(f"influence of shape {influence.shape} ({influence.dtype}) does not "
                         f"match neighbors {tuple(neighbors.shape)}, {kernel_points.shape[0]} kernel points, {dtype}")
    nq, h = neighbors.shape
    k, c_in, c_out = weight.shape
    if nq == 0 or h == 0:
        return s_feats.new_zeros((nq, c_out))
    w_flat = weight.reshape(k * c_in, c_out)
    if influence.sparse is not None and _use_cpu_kernels(cpu_kernels, s_feats):
        out = _ContractCPU.apply(s_feats, influence).reshape(nq, k * c_in) @ w_flat
        return out / influence.counts if average else out
    infl, inds = influence.weights, influence.neighbors
    f_pad = torch.cat([s_feats, s_feats.new_zeros((1, c_in))], 0)
    chunk = max(1, _CHUNK_ELEMENTS // (h * max(k, c_in, 3)))
    outs = []
    for start in range(0, nq, chunk):
        gathered = f_pad[inds[start:start + chunk]]                                   # (n,H,C_in)
        per_kernel = torch.einsum("nhk,nhc->nkc", infl[start:start + chunk], gathered)  # (n,K,C_in)
        out = per_kernel.reshape(-1, k * c_in) @ w_flat                               # (n,C_out)
        if average:
            out = out / influence.counts[start:start + chunk]
        outs.append(out)
    return torch.cat(outs, 0)


class KPConv(nn.Module):
    """Rigid KPConv layer; kernel points fixed (buffer), scaled by ``radius``; sigma = influence extent.

    radius and sigma in metres (for KPFCN level l: radius = conv_radius*dl_l, sigma = KP_extent*dl_l).
    cpu_kernels: use the Numba kernels for CPU tensors (False: torch ops everywhere).
    local_frames: read each query's neighbour offsets in its local frame (kpconv.local_frames), which
    makes the layer invariant to a rigid motion of its input; forward then needs q_refs.
    frame_axes (with local_frames, FRAME_AXES): "xyz" reads the offset in all three axes of the
    frame; "normal" in cylindrical coordinates about its z axis only (kpconv_influence's radial).
    """

    def __init__(self, in_channels: int, out_channels: int, radius: float, sigma: float,
                 num_kernel_points: int = 15, average: bool = True, cpu_kernels: bool = True,
                 local_frames: bool = False, frame_axes: str = "xyz"):
        super().__init__()
        if frame_axes not in FRAME_AXES:
            raise ValueError(f"frame_axes must be one of {', '.join(FRAME_AXES)}, got {frame_axes!r}")
        for name, v in (("in_channels", in_channels), ("out_channels", out_channels)):
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        if not sigma > 0:
            raise ValueError(f"sigma must be > 0, got {sigma!r}")
        self.in_channels, self.out_channels = in_channels, out_channels
        self.radius, self.sigma, self.average = float(radius), float(sigma), bool(average)
        self.cpu_kernels, self.local_frames = bool(cpu_kernels), bool(local_frames)
        self.radial = self.local_frames and frame_axes == "normal"
        self.register_buffer("kernel_points", torch.from_numpy(np.array(_kernel_points(num_kernel_points, radius))))
        self.weight = nn.Parameter(torch.empty(num_kernel_points, in_channels, out_channels))
        self.reset_parameters()

    def reset_parameters(self) -> None:
        # Kaiming-uniform over the fan-in of one kernel slice, as a Linear of width C_in would get.
        bound = 1.0 / math.sqrt(self.in_channels)
        nn.init.uniform_(self.weight, -bound, bound)

    def forward(self, q_points, s_points, neighbors, s_feats, cache: Optional[InfluenceCache] = None,
                q_refs: Optional[torch.Tensor] = None):
        """q_refs (Nq, 3): the queries' reference points (kpconv.local_frames.reference_points),
        needed (and only read) with local_frames."""
        if self.local_frames and q_refs is None:
            raise ValueError("a KPConv with local_frames needs q_refs (the queries' reference points)")
        refs = q_refs if self.local_frames else None
        infl, frames = None, None
        if cache is not None:
            infl = cache.get(q_points, s_points, neighbors, self.kernel_points, self.sigma, s_feats.dtype,
                             self.cpu_kernels, refs, self.radial)
        elif refs is not None:
            frames = local_frames(q_points, s_points, neighbors, refs, self.cpu_kernels)
        return kpconv(q_points, s_points, neighbors, s_feats, self.kernel_points, self.weight,
                      self.sigma, self.average, influence=infl, cpu_kernels=self.cpu_kernels, frames=frames,
                      radial=self.radial)

    def extra_repr(self) -> str:
        return (f"{self.in_channels}, {self.out_channels}, K={self.weight.shape[0]}, radius={self.radius:g}, "
                f"sigma={self.sigma:g}, average={self.average}" + (", local_frames" if self.local_frames else "")
                + (" (radial)" if self.radial else ""))
