"""Per-point local reference frames, so that a KPConv sees each neighbourhood in a frame that turns
with the cloud (KPFCNConfig.local_frames; beyond the paper, which augments rotations instead).

Why: a rigid KPConv compares the neighbour offsets x_j - x_i with kernel points fixed in the world
axes, so its response changes when a scan is turned, and the features the matching head sees with
it. Training on every rotation (issue 19) cost the width-16 and width-32 models far more plain
low-overlap recall than it gave back on turned pairs (docs/checkpoint.md). Expressing the offsets
of query i in its own frame F_i, which turns with the cloud (F_i -> F_i R^T when the cloud is
turned by R), makes every convolution, and so the whole KPFCN, invariant to a rigid motion of the
input, up to the grid subsampling (its voxel grid stays in the world axes).

The frame of query i, from the offsets r_j = s_j - q_i of its real neighbours in the convolution's
own table (shadows ignored), in float64:
  * the covariance C_i = mean_j r_j r_j^T; z_i its eigenvector of least variance (the surface
    normal on a planar patch), x_i that of most variance, y_i = z_i x x_i (a rotation, never a
    mirror, so the network still tells a scene from its mirror image);
  * the sign of z_i: towards the centroid of the query's own cloud (its batch element at the query
    level). Indoor scans are seen from inside the room, so a wall's or a floor's normal points into
    the room in both fragments of a pair, where a sign chosen from the patch alone is noise on flat
    patches;
  * the sign of x_i: towards the side that holds the neighbours' mean offset.
Where the eigenvalues coincide the axes within their eigenspace are arbitrary; the offsets are then
spread alike in those directions up to second order (a flat disk, an isolated pair of points), which
is where the kernel's response depends least on them. A query without a real neighbour, or whose
offsets are all zero, gets the identity (every offset is zero, so any frame gives the same response).
"""
from __future__ import annotations

import numpy as np
import torch

from kpconv import cpu_kernels as _cpu

# Queries per chunk: the (n, H, 3) float64 offsets of a 40k-point level fit a few tens of MB.
_CHUNK = 1 << 15
_NUMBA = (torch.float32, torch.float64)


def cloud_centroids(points: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
    """(N, 3) stacked points, (B,) int64 lengths -> (N, 3) float64: each point's cloud centroid."""
    if int(lengths.sum()) != points.shape[0]:
        raise ValueError(f"lengths sum to {int(lengths.sum())} for {points.shape[0]} points")
    batch = torch.repeat_interleave(torch.arange(lengths.shape[0], device=points.device), lengths.to(points.device))
    sums = torch.zeros((lengths.shape[0], 3), dtype=torch.float64, device=points.device)
    sums.index_add_(0, batch, points.to(torch.float64))
    means = sums / lengths.to(points.device).clamp(min=1).to(torch.float64)[:, None]
    return means[batch]


@torch.no_grad()
def local_frames(q_points: torch.Tensor, s_points: torch.Tensor, neighbors: torch.Tensor,
                 q_lengths: torch.Tensor, cpu_kernels: bool = True) -> torch.Tensor:
    """Frames of the queries (module docstring).

    q_points (Nq, 3), s_points (Ns, 3) metres; neighbors (Nq, H) int64 into s_points, shadow = Ns;
    q_lengths (B,) int64, the queries' batch lengths. cpu_kernels: the Numba kernel for CPU tensors
    (Jacobi eigenvectors; torch.linalg.eigh otherwise, the same frames up to float64 rounding).
    -> (Nq, 3, 3) float64, row k = axis k (x, y, z) in world coordinates, so F @ r gives an
    offset's coordinates in the frame.
    """
    nq, h = neighbors.shape
    dev = q_points.device
    centroids = cloud_centroids(q_points, q_lengths)
    on_cpu = all(t.device.type == "cpu" for t in (q_points, s_points, neighbors))
    if cpu_kernels and on_cpu and q_points.dtype in _NUMBA and s_points.dtype in _NUMBA:
        frames = np.empty((nq, 3, 3), np.float64)
        _cpu.local_frames_kernel(q_points.contiguous().numpy(), s_points.contiguous().numpy(),
                                 neighbors.contiguous().numpy(), centroids.numpy(), frames)
        return torch.from_numpy(frames)
    frames = torch.eye(3, dtype=torch.float64, device=dev).repeat(nq, 1, 1)
    if nq == 0 or h == 0:
        return frames
    s_pad = torch.cat([s_points.to(torch.float64), s_points.new_zeros((1, 3), dtype=torch.float64)], 0)
    ns = s_points.shape[0]
    for start in range(0, nq, max(1, _CHUNK // max(h, 1))):
        end = min(nq, start + max(1, _CHUNK // max(h, 1)))
        inds = neighbors[start:end]
        q = q_points[start:end].to(torch.float64)
        real = (inds < ns).to(torch.float64)[..., None]                         # (n, H, 1)
        rel = (s_pad[inds] - q[:, None, :]) * real                              # (n, H, 3), shadows 0
        count = real.sum(1).clamp(min=1.0)                                      # (n, 1)
        cov = torch.einsum("nhi,nhj->nij", rel, rel) / count[..., None]
        _, vecs = torch.linalg.eigh(cov)                                        # ascending eigenvalues
        z, x = vecs[:, :, 0], vecs[:, :, 2]
        to_centre = centroids[start:end] - q
        z = z * torch.where((to_centre * z).sum(1, keepdim=True) < 0, -1.0, 1.0)
        mean = rel.sum(1) / count
        x = x * torch.where((mean * x).sum(1, keepdim=True) < 0, -1.0, 1.0)
        y = torch.cross(z, x, dim=1)
        f = torch.stack([x, y, z], 1)
        degenerate = (rel.abs().amax((1, 2)) == 0)
        frames[start:end] = torch.where(degenerate[:, None, None], frames[start:end], f)
    return frames
