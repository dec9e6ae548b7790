"""KPFCN building blocks. Each block maps features at one pyramid level to features at its output level:

    block(x, pyramid) -> features, with x (N_l, C_in) rows in the stacked order of pyramid.points[l].

`pyramid` is a kpconv.pyramid.Pyramid (only its points, lengths, neighbors, pools and upsamples are read).
Blocks with a KPConv also take ``cache``, a kpconv.conv.InfluenceCache of the current batch, so the
convolutions that read the same neighbour table compute its influence weights once, and ``refs``,
the per-level reference points of the local frames (kpconv.local_frames; None without them).

Normalisation (``norm``):
  * "instance": per channel, over the points of ONE batch element (src and tgt separately, via the
    level's lengths), with a learned scale and shift. Predator's InstanceNorm1d runs over the whole
    stacked batch, which mixes src and tgt statistics and makes a fragment's features depend on its
    partner; normalising per element keeps each fragment's features a function of that fragment alone.
  * "group": GroupNorm, again per batch element; groups = gcd(group_norm_groups, channels) so narrow
    layers of small models stay valid.
  * "batch": torch BatchNorm1d over all stacked points (running statistics in eval mode).
  * None: no normalisation (the Linear then has a bias).
Activation: LeakyReLU(0.1).
"""
from __future__ import annotations

import math
from typing import Optional

import torch
from torch import nn
from torch.autograd.function import once_differentiable

from kpconv import cpu_kernels as _cpu
from kpconv.conv import InfluenceCache, KPConv, _empty, _use_cpu_kernels

NORMS = ("instance", "group", "batch")
NEGATIVE_SLOPE = 0.1


def _per_group(v: torch.Tensor, groups: int) -> torch.Tensor:
    """(C,) per-channel means -> (C,) the mean over each of `groups` equal groups of channels."""
    c = v.shape[0]
    if groups == c:
        return v
    return v.view(groups, c // groups).mean(1, keepdim=True).expand(groups, c // groups).reshape(c)


def _empty_like(x: torch.Tensor) -> torch.Tensor:
    return _empty(tuple(x.shape), x.dtype) if _use_cpu_kernels(True, x) else torch.empty_like(x)


class _SegmentAffineNorm(torch.autograd.Function):
    """Two-pass segment norm with its affine, y = w * xhat + b, and the closed-form backward

        dx = rstd * (w g - mean_G(w g) - xhat mean_G(w g xhat)),  dw = sum g xhat,  db = sum g

    (mean_G over the rows of the element and the channels of the group): four passes over (N, C)
    where autograd through the composite ops takes about twice as many, and no torch.cat of the
    elements (each writes its rows of one output)."""

    @staticmethod
    def forward(ctx, x, weight, bias, sizes, groups, eps):
        xhat = _empty_like(x)
        rstds, start = [], 0
        for size in sizes:
            if size:
                part, out = x[start:start + size], xhat[start:start + size]
                torch.sub(part, _per_group(part.mean(0), groups), out=out)
                rstd = torch.rsqrt(_per_group((out * out).mean(0), groups) + eps)
                out.mul_(rstd)
                rstds.append(rstd)
            start += size
        ctx.save_for_backward(xhat, weight, *rstds)
        ctx.sizes, ctx.groups = sizes, groups
        return torch.addcmul(bias, xhat, weight)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad):
        xhat, weight, *rstds = ctx.saved_tensors
        grad = grad.contiguous()
        gx = _empty_like(grad) if ctx.needs_input_grad[0] else None
        gw, gb = torch.zeros_like(weight), torch.zeros_like(weight)
        start, k = 0, 0
        for size in ctx.sizes:
            if not size:
                continue
            g, xh, rstd = grad[start:start + size], xhat[start:start + size], rstds[k]
            s1, s2 = g.sum(0), (g * xh).sum(0)
            gb += s1
            gw += s2
            if gx is not None:
                a = rstd * _per_group(weight * s1, ctx.groups) / size
                b = rstd * _per_group(weight * s2, ctx.groups) / size
                out = gx[start:start + size]
                torch.addcmul(-a, g, rstd * weight, out=out)
                out.addcmul_(xh, -b)
            start, k = start + size, k + 1
        return gx, gw, gb, None, None, None


def segment_group_norm(x: torch.Tensor, lengths: torch.Tensor, groups: int, eps: float = 1e-5,
                       weight: Optional[torch.Tensor] = None, bias: Optional[torch.Tensor] = None,
                       two_pass: bool = True) -> torch.Tensor:
    """Normalise x (N, C) per batch element (rows split by lengths (B,)) and per group of C/groups
    channels to zero mean, unit (biased) variance, then scale by weight (C,) and shift by bias (C,)
    when given. Empty elements are allowed. -> (N, C).

    two_pass: mean, then the mean square of the centred values (and, with weight and bias, the
    hand-written backward of _SegmentAffineNorm); torch.var_mean over rows (two_pass=False, the
    original code, differentiated by autograd) is 2-5x slower than both passes together on CPU.
    The two agree up to float rounding (~1e-7 relative in float32, ~1e-14 in float64).
    """
    n, c = x.shape
    if c % groups:
        raise ValueError(f"{c} channels cannot be split into {groups} groups")
    sizes = [int(v) for v in lengths.tolist()]
    if sum(sizes) != n:
        raise ValueError(f"lengths sum to {sum(sizes)} but there are {n} feature rows")
    if two_pass and weight is not None and bias is not None:
        return _SegmentAffineNorm.apply(x, weight, bias, sizes, groups, eps)
    # A loop over the (few) batch elements of contiguous rows: plain reductions, much faster on CPU
    # than scatter/index_add segment sums.
    parts = []
    for part in torch.split(x, sizes):
        if part.shape[0] == 0:
            parts.append(part)
            continue
        if two_pass:
            xc = part - _per_group(part.mean(0), groups)
            scale = torch.rsqrt(_per_group((xc * xc).mean(0), groups) + eps)
            if weight is not None:
                scale = scale * weight
            parts.append(xc * scale + bias if bias is not None else xc * scale)
            continue
        g = part.reshape(part.shape[0], groups, c // groups)
        var, mean = torch.var_mean(g, dim=(0, 2), keepdim=True, correction=0)
        y = ((g - mean) * torch.rsqrt(var + eps)).reshape(part.shape)
        if weight is not None:
            y = y * weight
        parts.append(y + bias if bias is not None else y)
    return torch.cat(parts, 0) if len(parts) > 1 else parts[0]


class Norm(nn.Module):
    """Feature normalisation chosen by name (see the module docstring); forward(x (N,C), lengths (B,))."""

    def __init__(self, kind: Optional[str], channels: int, groups: int = 32, two_pass: bool = True):
        super().__init__()
        self.two_pass = bool(two_pass)
        if kind is not None and kind not in NORMS:
            raise ValueError(f"unknown norm {kind!r} (choose from {', '.join(NORMS)})")
        self.kind, self.channels = kind, channels
        self.groups = channels if kind == "instance" else math.gcd(int(groups), channels)
        if kind == "batch":
            self.bn = nn.BatchNorm1d(channels)
        elif kind is not None:
            self.weight = nn.Parameter(torch.ones(channels))
            self.bias = nn.Parameter(torch.zeros(channels))

    def forward(self, x: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
        if self.kind is None:
            return x
        if self.kind == "batch":
            return self.bn(x)
        return segment_group_norm(x, lengths, self.groups, weight=self.weight, bias=self.bias,
                                  two_pass=self.two_pass)

    def extra_repr(self) -> str:
        return f"{self.kind}, {self.channels}, groups={self.groups}"


class _MaxPoolCPU(torch.autograd.Function):
    """max_pool by kpconv.cpu_kernels: no (M, H, C) gathered copy, and a backward that adds each
    output's gradient to its arg-max row instead of scattering a (M, H, C) tensor with index_put."""

    @staticmethod
    def forward(ctx, x, inds):
        m, c = inds.shape[0], x.shape[1]
        out = _empty((m, c), x.dtype)
        arg = _empty((m, c), torch.int64)
        _cpu.max_pool(x.detach().contiguous().numpy(), inds.contiguous().numpy(), out.numpy(), arg.numpy())
        ctx.save_for_backward(arg)
        ctx.num_rows = x.shape[0]
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, grad):
        (arg,) = ctx.saved_tensors
        out = grad.new_zeros((ctx.num_rows, grad.shape[1]))
        _cpu.max_pool_backward(grad.contiguous().numpy(), arg.numpy(), out.numpy())
        return out, None


def max_pool(x: torch.Tensor, inds: torch.Tensor, cpu_kernels: bool = True) -> torch.Tensor:
    """Max of x (N, C) over each row of inds (M, H) int64 (shadow = N ignored). -> (M, C);
    a row with no real index gives zeros. cpu_kernels: Numba kernel for CPU tensors (same values;
    the torch ops also turn a max of +-inf into 0, which finite features never produce)."""
    if _use_cpu_kernels(cpu_kernels, x, inds):
        return _MaxPoolCPU.apply(x, inds)
    pad = torch.cat([x, x.new_full((1, x.shape[1]), -math.inf)], 0)
    out = pad[inds].max(1).values
    return torch.where(torch.isinf(out), torch.zeros_like(out), out)


class UnaryBlock(nn.Module):
    """Pointwise Linear + norm + LeakyReLU(0.1) at one level (norm=None: plain Linear with bias)."""

    def __init__(self, in_dim: int, out_dim: int, level: int, norm: Optional[str] = "instance",
                 groups: int = 32, activation: bool = True, two_pass_norm: bool = True):
        super().__init__()
        self.level = level
        self.linear = nn.Linear(in_dim, out_dim, bias=norm is None)
        self.norm = Norm(norm, out_dim, groups, two_pass_norm)
        self.act = nn.LeakyReLU(NEGATIVE_SLOPE) if activation else nn.Identity()

    def forward(self, x, pyramid, cache: Optional[InfluenceCache] = None, refs=None):
        return self.act(self.norm(self.linear(x), pyramid.lengths[self.level]))


def _conv_context(pyramid, level: int, strided: bool, refs=None):
    """(queries, supports, neighbour table, output lengths, the queries' reference points or None)
    of a KPConv reading level `level`; refs: the per-level reference points of the local frames."""
    out = level + 1 if strided else level
    table = pyramid.pools[level] if strided else pyramid.neighbors[level]
    return (pyramid.points[out], pyramid.points[level], table, pyramid.lengths[out],
            None if refs is None else refs[out])


class SimpleBlock(nn.Module):
    """KPConv + norm + LeakyReLU. Strided: queries are level+1 points, neighbours the pools."""

    def __init__(self, in_dim: int, out_dim: int, level: int, radius: float, sigma: float,
                 num_kernel_points: int = 15, norm: Optional[str] = "instance", groups: int = 32,
                 strided: bool = False, cpu_kernels: bool = True, two_pass_norm: bool = True,
                 local_frames: bool = False, frame_axes: str = "xyz"):
        super().__init__()
        self.level, self.strided = level, strided
        self.conv = KPConv(in_dim, out_dim, radius, sigma, num_kernel_points, cpu_kernels=cpu_kernels,
                           local_frames=local_frames, frame_axes=frame_axes)
        self.norm = Norm(norm, out_dim, groups, two_pass_norm)
        self.act = nn.LeakyReLU(NEGATIVE_SLOPE)

    def forward(self, x, pyramid, cache: Optional[InfluenceCache] = None, refs=None):
        q, s, nb, out_len, q_refs = _conv_context(pyramid, self.level, self.strided, refs)
        return self.act(self.norm(self.conv(q, s, nb, x, cache, q_refs), out_len))


class ResnetBottleneckBlock(nn.Module):
    """unary in->out/4, KPConv out/4->out/4 + norm + act, unary out/4->out (no act); shortcut:
    max-pooled over the pools when strided, unary (no act) when widths differ; sum, LeakyReLU."""

    def __init__(self, in_dim: int, out_dim: int, level: int, radius: float, sigma: float,
                 num_kernel_points: int = 15, norm: Optional[str] = "instance", groups: int = 32,
                 strided: bool = False, cpu_kernels: bool = True, two_pass_norm: bool = True,
                 local_frames: bool = False, frame_axes: str = "xyz"):
        super().__init__()
        self.level, self.strided, self.cpu_kernels = level, strided, bool(cpu_kernels)
        mid = max(1, out_dim // 4)
        self.unary1 = UnaryBlock(in_dim, mid, level, norm, groups, two_pass_norm=two_pass_norm)
        self.conv = KPConv(mid, mid, radius, sigma, num_kernel_points, cpu_kernels=cpu_kernels,
                           local_frames=local_frames, frame_axes=frame_axes)
        self.conv_norm = Norm(norm, mid, groups, two_pass_norm)
        out_level = level + 1 if strided else level
        self.unary2 = UnaryBlock(mid, out_dim, out_level, norm, groups, activation=False, two_pass_norm=two_pass_norm)
        self.shortcut = (UnaryBlock(in_dim, out_dim, out_level, norm, groups, activation=False,
                                    two_pass_norm=two_pass_norm)
                         if in_dim != out_dim else None)
        self.act = nn.LeakyReLU(NEGATIVE_SLOPE)

    def forward(self, x, pyramid, cache: Optional[InfluenceCache] = None, refs=None):
        q, s, nb, out_len, q_refs = _conv_context(pyramid, self.level, self.strided, refs)
        y = self.unary1(x, pyramid)
        y = self.act(self.conv_norm(self.conv(q, s, nb, y, cache, q_refs), out_len))
        y = self.unary2(y, pyramid)
        sc = max_pool(x, nb, self.cpu_kernels) if self.strided else x
        if self.shortcut is not None:
            sc = self.shortcut(sc, pyramid)
        return self.act(y + sc)


class NearestUpsampleBlock(nn.Module):
    """Features of level+1 copied to each level point from its nearest level+1 point (upsamples col 0)."""

    def __init__(self, level: int):
        super().__init__()
        self.level = level

    def forward(self, x, pyramid, cache: Optional[InfluenceCache] = None, refs=None):
        idx = pyramid.upsamples[self.level][:, 0]
        pad = torch.cat([x, x.new_zeros((1, x.shape[1]))], 0)
        return pad[idx]

    def extra_repr(self) -> str:
        return f"level {self.level + 1} -> {self.level}"
