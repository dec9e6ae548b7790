"""KPFCN built from the architecture list of a KPFCNConfig.

Block names: unary, simple, simple_strided, resnetb, resnetb_strided, nearest_upsample.
Widths, with F = first_feats_dim and w_l = 2 F 2^l the width of level l:
  simple -> w_l / 2 (F at level 0); resnetb, unary (encoder) -> w_l; *_strided -> w_{l+1};
  nearest_upsample (level l+1 -> l) keeps the width and concatenates the skip of level l (the
  features that entered the level's strided block, width w_l); a decoder unary -> w_l, except the
  LAST block of the list, which must be a unary and is a plain Linear to final_feats_dim (no norm,
  no activation: the output feeds a matching head that normalises as it needs).
For the 3DMatch defaults (F = 64): 64, 128 | 256 | 512 | 1024, upsample to level 2 + skip 512
-> 1536 -> 528. The output level is superpoint_level(cfg) (= num_layers - 2 with the defaults).
"""
from __future__ import annotations

from typing import List, NamedTuple, Optional

import torch
from torch import nn

from kpconv.blocks import NORMS, NearestUpsampleBlock, ResnetBottleneckBlock, SimpleBlock, UnaryBlock
from kpconv.config import FRAME_AXES, KPFCNConfig
from kpconv.conv import InfluenceCache
from kpconv.local_frames import reference_points

BLOCKS = ("unary", "simple", "simple_strided", "resnetb", "resnetb_strided", "nearest_upsample")


class _Step(NamedTuple):
    name: str
    level_in: int
    level_out: int
    in_dim: int
    out_dim: int
    decoder: bool


def _plan(cfg: KPFCNConfig) -> List[_Step]:
    """Validate cfg and lay out each block's levels and widths."""
    if not isinstance(cfg, KPFCNConfig):
        raise ValueError(f"cfg must be a KPFCNConfig, got {type(cfg).__name__}")
    for key in ("num_layers", "num_kernel_points", "in_features_dim", "first_feats_dim", "final_feats_dim"):
        v = getattr(cfg, key)
        if not isinstance(v, int) or v < 1:
            raise ValueError(f"KPFCNConfig.{key} must be a positive integer, got {v!r}")
    for key in ("first_subsampling_dl", "conv_radius", "kp_extent"):
        v = getattr(cfg, key)
        if not (isinstance(v, (int, float)) and v > 0):
            raise ValueError(f"KPFCNConfig.{key} must be > 0, got {v!r}")
    sigma = cfg.frame_context_sigma
    if sigma is not None and (isinstance(sigma, bool) or not isinstance(sigma, (int, float)) or not sigma > 0):
        raise ValueError(f"KPFCNConfig.frame_context_sigma must be > 0 or None, got {sigma!r}")
    if cfg.frame_axes not in FRAME_AXES:
        raise ValueError(f"KPFCNConfig.frame_axes must be one of {', '.join(FRAME_AXES)}, got {cfg.frame_axes!r}")
    if cfg.norm not in NORMS:
        raise ValueError(f"KPFCNConfig.norm must be one of {', '.join(NORMS)}, got {cfg.norm!r}")
    arch = cfg.architecture
    if not arch:
        raise ValueError("KPFCNConfig.architecture is empty")
    for name in arch:
        if name not in BLOCKS:
            raise ValueError(f"unknown block {name!r} in KPFCNConfig.architecture (known: {', '.join(BLOCKS)})")
    n_strided = sum(name.endswith("_strided") for name in arch)
    if n_strided != cfg.num_layers - 1:
        raise ValueError(f"architecture has {n_strided} strided blocks but num_layers = {cfg.num_layers} "
                         f"needs {cfg.num_layers - 1}")
    if arch[-1] != "unary":
        raise ValueError(f"architecture must end with 'unary' (the projection to final_feats_dim), "
                         f"got {arch[-1]!r}")

    width = lambda level: 2 * cfg.first_feats_dim * 2 ** level
    steps, level, dim, decoder = [], 0, cfg.in_features_dim, False
    skips = {}
    for i, name in enumerate(arch):
        last = i == len(arch) - 1
        if name == "nearest_upsample":
            if level == 0:
                raise ValueError(f"block {i} 'nearest_upsample' has no coarser level to read at level 0")
            decoder = True
            if level - 1 not in skips:
                raise ValueError(f"block {i} 'nearest_upsample' has no skip features at level {level - 1}")
            steps.append(_Step(name, level, level - 1, dim, dim + skips[level - 1], True))
            level, dim = level - 1, dim + skips[level - 1]
            continue
        if decoder and name != "unary":
            raise ValueError(f"block {i} {name!r}: only 'unary' and 'nearest_upsample' may follow an upsample")
        if name.endswith("_strided"):
            skips[level] = dim
            out = width(level + 1)
            steps.append(_Step(name, level, level + 1, dim, out, False))
            level += 1
        else:
            out = cfg.final_feats_dim if last else (width(level) // 2 if name == "simple" else width(level))
            steps.append(_Step(name, level, level, dim, out, decoder))
        dim = out
    return steps


def superpoint_level(cfg: KPFCNConfig) -> int:
    """The pyramid level whose points the KPFCN outputs features for (2 for the 3DMatch defaults)."""
    return _plan(cfg)[-1].level_out


class KPFCN(nn.Module):
    """KPConv fully convolutional network; forward(pyramid, features=None) -> (N_s, final_feats_dim)."""

    def __init__(self, cfg: KPFCNConfig):
        super().__init__()
        self.cfg = cfg
        self.steps = _plan(cfg)
        self.output_level = self.steps[-1].level_out
        blocks = []
        for i, st in enumerate(self.steps):
            dl = cfg.first_subsampling_dl * 2 ** st.level_in
            conv_args = dict(radius=cfg.conv_radius * dl, sigma=cfg.kp_extent * dl,
                             num_kernel_points=cfg.num_kernel_points, norm=cfg.norm, groups=cfg.group_norm_groups,
                             strided=st.name.endswith("_strided"), cpu_kernels=cfg.cpu_kernels,
                             two_pass_norm=cfg.two_pass_norm, local_frames=cfg.local_frames,
                             frame_axes=cfg.frame_axes)
            if st.name == "nearest_upsample":
                blocks.append(NearestUpsampleBlock(st.level_out))
            elif st.name == "unary":
                last = i == len(self.steps) - 1
                blocks.append(UnaryBlock(st.in_dim, st.out_dim, st.level_in, None if last else cfg.norm,
                                         cfg.group_norm_groups, activation=not last,
                                         two_pass_norm=cfg.two_pass_norm))
            elif st.name.startswith("simple"):
                blocks.append(SimpleBlock(st.in_dim, st.out_dim, st.level_in, **conv_args))
            else:
                blocks.append(ResnetBottleneckBlock(st.in_dim, st.out_dim, st.level_in, **conv_args))
        self.blocks = nn.ModuleList(blocks)

    def _check_pyramid(self, pyramid, features: Optional[torch.Tensor]) -> torch.Tensor:
        cfg = self.cfg
        for key in ("points", "lengths", "neighbors", "pools", "upsamples", "voxel_sizes"):
            if not hasattr(pyramid, key):
                raise ValueError(f"pyramid has no field {key!r} (expected a kpconv.pyramid.Pyramid)")
        if len(pyramid.points) < cfg.num_layers:
            raise ValueError(f"pyramid has {len(pyramid.points)} levels, the network needs {cfg.num_layers}")
        for level in range(cfg.num_layers):
            want = cfg.first_subsampling_dl * 2 ** level
            got = float(pyramid.voxel_sizes[level])
            if abs(got - want) > 1e-6 * want:
                raise ValueError(f"pyramid level {level} has voxel size {got:g} m, the network expects {want:g} m "
                                 f"(first_subsampling_dl * 2**level)")
        pts0 = pyramid.points[0]
        if features is None:
            return torch.ones((pts0.shape[0], cfg.in_features_dim), dtype=torch.float32, device=pts0.device)
        if not isinstance(features, torch.Tensor):
            raise ValueError(f"features must be a torch.Tensor, got {type(features).__name__}")
        if features.shape != (pts0.shape[0], cfg.in_features_dim):
            raise ValueError(f"features must have shape ({pts0.shape[0]}, {cfg.in_features_dim}), "
                             f"got {tuple(features.shape)}")
        if not torch.is_floating_point(features):
            raise ValueError(f"features must be floating point, got {features.dtype}")
        if not torch.isfinite(features).all():
            raise ValueError("features contain NaN or Inf")
        return features

    def forward(self, pyramid, features: Optional[torch.Tensor] = None) -> torch.Tensor:
        x = self._check_pyramid(pyramid, features)
        # Influence weights depend on this batch's coordinates only: shared by the convolutions of
        # this call that read the same neighbour table with the same kernel, then dropped.
        cache = InfluenceCache() if self.cfg.share_influence else None
        refs = None
        if self.cfg.local_frames:  # the frames' reference points, per level, from the coarsest level
            ctx, ctx_len = pyramid.points[self.cfg.num_layers - 1], pyramid.lengths[self.cfg.num_layers - 1]
            refs = [reference_points(pyramid.points[l], pyramid.lengths[l], ctx, ctx_len,
                                     self.cfg.frame_context_sigma) for l in range(self.cfg.num_layers)]
        skips = {}
        for st, block in zip(self.steps, self.blocks):
            if st.name.endswith("_strided"):
                skips[st.level_in] = x
            x = block(x, pyramid, cache, refs)
            if st.name == "nearest_upsample":
                x = torch.cat([x, skips[st.level_out]], 1)
        return x
