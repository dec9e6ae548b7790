"""KPFCN configuration as typed data (rgm_scene.config embeds it as the `backbone` section)."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import List, Optional

# Radius-neighbour searches of build_pyramid (kpconv.neighbors.resolve_backend says which "auto" takes)
NEIGHBOR_BACKENDS = ("auto", "numba", "torch", "keops")
# How a KPConv with local frames reads an offset (kpconv.conv.KPConv): in the frame's three axes, or
# as its distance from the frame's z axis (the normal) and its height along it
FRAME_AXES = ("xyz", "normal")


@dataclass
class KPFCNConfig:
    """KPFCN settings (kpconv.fcn). Lengths in metres."""
    first_subsampling_dl: float = 0.025
    num_layers: int = 4
    conv_radius: float = 2.5          # neighbourhood radius, in units of the level's voxel size
    kp_extent: float = 2.0            # kernel point influence, in units of the level's voxel size
    num_kernel_points: int = 15
    in_features_dim: int = 1
    first_feats_dim: int = 64         # width of the first layer; later widths double per level
    final_feats_dim: int = 528        # V: superpoint feature size
    neighbor_limits: Optional[List[int]] = field(default_factory=lambda: [38, 36, 36, 38])
    norm: str = "instance"            # instance | group | batch
    group_norm_groups: int = 32
    # Speed switches (kpconv.conv, kpconv.blocks; benchmarks/perf_kpfcn.py measures each). Outputs
    # are the same with any setting: share_influence gives identical values, the other two differ
    # by float rounding only. All False reproduces the original implementation.
    share_influence: bool = True      # influence weights computed once per neighbour table per batch
    cpu_kernels: bool = True          # Numba KPConv contraction / influence / max pool for CPU tensors
    two_pass_norm: bool = True        # mean then centred mean square, affine folded in (not var_mean)
    # Where the pyramid's radius neighbours are searched (NEIGHBOR_BACKENDS): "auto" takes Numba for
    # a CPU model, pykeops (else torch brute force) beside a CUDA one. Every backend gives the same
    # tables (see kpconv.neighbors), so this is a speed setting, not part of the architecture.
    neighbor_backend: str = "auto"
    # Beyond the paper: each KPConv reads its neighbours' offsets in the query's local frame
    # (kpconv.local_frames), so the features no longer depend on the scan's orientation. Part of
    # the architecture: weights trained with one setting are meaningless under the other.
    local_frames: bool = False
    # the frames' reference point: the mean of the coarsest level's points of the cloud weighted by
    # a Gaussian of this scale, metres (kpconv.local_frames.reference_points); null: the cloud's centroid
    frame_context_sigma: Optional[float] = 0.5
    # "normal" drops the frame's in-plane axes, whose choice between two fragments is the least
    # consistent part of the frame (docs/checkpoint.md): the kernel then sees a neighbourhood as a
    # spin image does, by height along the normal and distance from it (FRAME_AXES)
    frame_axes: str = "xyz"
    architecture: List[str] = field(default_factory=lambda: [
        "simple", "resnetb",
        "resnetb_strided", "resnetb", "resnetb",
        "resnetb_strided", "resnetb", "resnetb",
        "resnetb_strided", "resnetb", "resnetb",
        "nearest_upsample", "unary",
    ])
