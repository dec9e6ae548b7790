"""Per-point local reference frames, so that a KPConv sees each neighbourhood in a frame that turns
with the cloud (KPFCNConfig.local_frames; beyond the paper, which augments rotations instead).

Why: a rigid KPConv compares the neighbour offsets x_j - x_i with kernel points fixed in the world
axes, so its response changes when a scan is turned, and the features the matching head sees with
it. Training on every rotation (issue 19) cost the width-16 and width-32 models far more plain
low-overlap recall than it gave back on turned pairs (docs/checkpoint.md). Expressing the offsets
of query i in its own frame F_i, which turns with the cloud (F_i -> F_i R^T when the cloud is
turned by R), makes every convolution, and so the whole KPFCN, invariant to a rigid motion of the
input, up to the grid subsampling (its voxel grid stays in the world axes).

The frame of query i, in float64, from the offsets r_j = s_j - q_i of its real neighbours in the
convolution's own table (shadows ignored) and from a reference point c_i that moves with the cloud:
  * the covariance C_i = mean_j r_j r_j^T; z_i its eigenvector of least variance (the surface
    normal on a flat patch), signed towards c_i;
  * x_i: the direction to c_i projected on the plane normal to z_i, where that projection holds at
    least a fifth of |c_i - q_i|; otherwise the eigenvector of most variance, signed towards the
    neighbours' mean offset; y_i = z_i x x_i (a rotation, never a mirror, so the network still tells
    a scene from its mirror image).
A frame from the patch alone fails where it matters: on a flat patch the sign of the normal is
noise, and so is the in-plane axis wherever the patch is about as wide in every direction (most
points of an indoor scan). The reference point settles both from the surroundings. It is the
Gaussian-weighted mean (scale sigma, about a metre across) of the coarsest pyramid level's points
of the query's own cloud (reference_points): the surroundings that two overlapping fragments share,
where the centroid of a whole fragment lies elsewhere in each. On 21 SynthMatch val pairs, matched
points of the two fragments got opposite normals 20-27 % of the time with the whole cloud's
centroid and 10-20 % with sigma 0.5 m, and their in-plane axes a median 57-76 degrees apart with
the eigenvector against 47-50 with the projected direction (docs/checkpoint.md).
A query without a real neighbour, or whose offsets are all zero, starts from the identity instead of
eigenvectors (every offset is zero, so any frame gives the same response).
"""
from __future__ import annotations

from typing import Optional

import numpy as np
import torch

from kpconv import cpu_kernels as _cpu

# Elements per chunk of the torch paths' temporaries ((n, H, 3) offsets, (n, M) context weights,
# float64): a few tens of MB whatever the level's size.
_CHUNK = 1 << 21
_NUMBA = (torch.float32, torch.float64)
# x follows the reference point's direction where its projection on the tangent plane keeps at
# least this share of its length (the reference not within ~11 degrees of the normal)
_MIN_TANGENT = 0.2


@torch.no_grad()
def reference_points(points: torch.Tensor, lengths: torch.Tensor, context: torch.Tensor,
                     context_lengths: torch.Tensor, sigma: Optional[float]) -> torch.Tensor:
    """The frames' reference point of each point: the mean of its own cloud's context points
    weighted by exp(-d^2 / (2 sigma^2)), d the distance to the point; sigma None: the plain mean
    (the cloud's centroid).

    points (N, 3), context (M, 3) metres, stacked by (B,) int64 lengths / context_lengths (the same
    B clouds); sigma metres. -> (N, 3) float64.
    """
    if lengths.dim() != 1 or lengths.shape != context_lengths.shape:
        raise ValueError(f"lengths of shape {tuple(lengths.shape)} and context_lengths of shape "
                         f"{tuple(context_lengths.shape)} must be the same (B,)")
    if int(lengths.sum()) != points.shape[0]:
        raise ValueError(f"lengths sum to {int(lengths.sum())} for {points.shape[0]} points")
    if int(context_lengths.sum()) != context.shape[0]:
        raise ValueError(f"context_lengths sum to {int(context_lengths.sum())} for {context.shape[0]} context points")
    for b in range(lengths.shape[0]):
        if int(lengths[b]) > 0 and int(context_lengths[b]) == 0:
            raise ValueError(f"cloud {b} has points but no context points")
    if sigma is None:
        return _repeat_means(context, context_lengths, lengths)
    if not sigma > 0:
        raise ValueError(f"sigma must be > 0 or None, got {sigma!r}")
    out = torch.empty((points.shape[0], 3), dtype=torch.float64, device=points.device)
    starts, ctx_starts = _starts(lengths), _starts(context_lengths)
    for b in range(lengths.shape[0]):
        q = points[starts[b]:starts[b + 1]].to(torch.float64)
        c = context[ctx_starts[b]:ctx_starts[b + 1]].to(torch.float64)
        if q.shape[0] == 0:
            continue
        rows = max(1, _CHUNK // c.shape[0])
        for i in range(0, q.shape[0], rows):
            d2 = torch.cdist(q[i:i + rows], c).square_()
            # shifted by each row's nearest context point, so the largest weight is 1 (no 0 / 0)
            w = torch.exp(-(d2 - d2.amin(1, keepdim=True)) / (2.0 * sigma * sigma))
            out[starts[b] + i:starts[b] + i + w.shape[0]] = (w @ c) / w.sum(1, keepdim=True)
    return out


def _starts(lengths: torch.Tensor):
    return [0] + torch.cumsum(lengths, 0).tolist()


def _repeat_means(context, context_lengths, lengths):
    means = torch.stack([c.to(torch.float64).mean(0) if c.shape[0] else c.new_zeros(3, dtype=torch.float64)
                         for c in torch.split(context, context_lengths.tolist())])
    return torch.repeat_interleave(means, lengths.to(means.device), 0)


@torch.no_grad()
def local_frames(q_points: torch.Tensor, s_points: torch.Tensor, neighbors: torch.Tensor,
                 q_refs: torch.Tensor, cpu_kernels: bool = True) -> torch.Tensor:
    """Frames of the queries (module docstring).

    q_points (Nq, 3), s_points (Ns, 3) metres; neighbors (Nq, H) int64 into s_points, shadow = Ns;
    q_refs (Nq, 3) the queries' reference points (reference_points). cpu_kernels: the Numba kernel
    for CPU tensors (Jacobi eigenvectors; torch.linalg.eigh otherwise, the same frames up to
    float64 rounding). -> (Nq, 3, 3) float64, row k = axis k (x, y, z) in world coordinates, so
    F @ r gives an offset's coordinates in the frame.
    """
    if q_refs.shape != q_points.shape:
        raise ValueError(f"q_refs must have shape {tuple(q_points.shape)}, got {tuple(q_refs.shape)}")
    frames = _eigen_frames(q_points, s_points, neighbors, q_refs.to(torch.float64), cpu_kernels)
    to_ref = q_refs.to(torch.float64) - q_points.to(torch.float64)
    z = frames[:, 2]
    tangent = to_ref - (to_ref * z).sum(1, keepdim=True) * z
    length = tangent.norm(dim=1, keepdim=True)
    use = length > _MIN_TANGENT * to_ref.norm(dim=1, keepdim=True)
    x = torch.where(use, tangent / length.clamp(min=1e-300), frames[:, 0])
    return torch.stack([x, torch.cross(z, x, dim=1), z], 1)


def _eigen_frames(q_points, s_points, neighbors, refs, cpu_kernels):
    """Frames with z signed towards refs and x the eigenvector of most variance."""
    nq, h = neighbors.shape
    dev = q_points.device
    on_cpu = all(t.device.type == "cpu" for t in (q_points, s_points, neighbors))
    if cpu_kernels and on_cpu and q_points.dtype in _NUMBA and s_points.dtype in _NUMBA:
        frames = np.empty((nq, 3, 3), np.float64)
        _cpu.local_frames_kernel(q_points.contiguous().numpy(), s_points.contiguous().numpy(),
                                 neighbors.contiguous().numpy(), refs.contiguous().numpy(), frames)
        return torch.from_numpy(frames)
    frames = torch.eye(3, dtype=torch.float64, device=dev).repeat(nq, 1, 1)
    if nq == 0 or h == 0:
        return frames
    s_pad = torch.cat([s_points.to(torch.float64), s_points.new_zeros((1, 3), dtype=torch.float64)], 0)
    ns = s_points.shape[0]
    rows = max(1, _CHUNK // (3 * h))
    for start in range(0, nq, rows):
        end = min(nq, start + rows)
        inds = neighbors[start:end]
        q = q_points[start:end].to(torch.float64)
        real = (inds < ns).to(torch.float64)[..., None]                         # (n, H, 1)
        rel = (s_pad[inds] - q[:, None, :]) * real                              # (n, H, 3), shadows 0
        count = real.sum(1).clamp(min=1.0)                                      # (n, 1)
        cov = torch.einsum("nhi,nhj->nij", rel, rel) / count[..., None]
        _, vecs = torch.linalg.eigh(cov)                                        # ascending eigenvalues
        z, x = vecs[:, :, 0], vecs[:, :, 2]
        to_centre = refs[start:end] - q
        z = z * torch.where((to_centre * z).sum(1, keepdim=True) < 0, -1.0, 1.0)
        mean = rel.sum(1) / count
        x = x * torch.where((mean * x).sum(1, keepdim=True) < 0, -1.0, 1.0)
        y = torch.cross(z, x, dim=1)
        f = torch.stack([x, y, z], 1)
        degenerate = (rel.abs().amax((1, 2)) == 0)
        frames[start:end] = torch.where(degenerate[:, None, None], frames[start:end], f)
    return frames
