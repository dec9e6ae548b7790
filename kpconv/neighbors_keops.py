"""Radius neighbours with pykeops LazyTensor reductions (CPU through g++, CUDA tensors on the GPU).

Same contract as kpconv.neighbors.radius_neighbors: an (Nq, K) int64 array of support indices,
nearest first, ties at equal distance by lower index, only supports strictly within the radius and
in the query's own batch element, rows padded with the shadow index Ns = len(supports); K is the
largest neighbour count, or min(that, limit) when capped, and a capped row holds the `limit`
nearest in that (distance, index) order. Distances are compared in float64.

How: queries and supports (float64) are sorted into cubic cells of side `cell_size` (default: the
radius) keyed by (batch element, z, y, x). Each query cell is a KeOps cluster whose reduction runs
over the <= 9 contiguous support runs (3 x-adjacent cells each) around it: a block-sparse,
block-diagonal KeOps reduction (`LazyTensor.ranges`), so no pair of different batch elements and no
far pair is ever evaluated. `block_sparse=False` keeps only the block-diagonal batch split (every
pair of one element: the plain brute force, for comparison).
1. Uncapped: a KeOps Sum of Step(r^2 - d^2) counts each query's neighbours (K = max + 1).
2. Kmin_argKmin with K' = a value from a fixed ladder >= K (each K' is one KeOps compile, cached
   on disk by pykeops), so that at least one candidate beyond the cut is fetched.
3. The candidates' squared distances are recomputed in torch float64 exactly as the Numba kernel
   computes them ((dx^2 + dy^2) + dz^2), sorted by (distance, index), cut at the radius and limit.
4. A row whose fetched candidates cannot prove the result (the K'-th KeOps distance does not lie
   clearly beyond the cut: a tie straddling it, or rounding at the radius) is recomputed exactly
   by a dense torch search of its element. For real coordinates this is a handful of rows.

pykeops is imported on first use, so kpconv imports without it. Speed on CPU (2 shared cores,
benchmarks/perf_neighbors_backends.py): about 10x slower than the Numba kernel and 70x faster
than the torch brute force over one pyramid. The KeOps CPU code runs under OpenMP; on a loaded
machine its default busy waiting costs several-fold (OMP_WAIT_POLICY=PASSIVE avoids that).
"""
from __future__ import annotations

import numpy as np
import torch

from .checks import check_limit, check_positive, check_radius_query

# K' ladder: few distinct values, so few KeOps compiles (each ~15 s on CPU, then cached on disk)
_K_LADDER = (8, 16, 32, 48, 64, 96, 128, 192, 256, 384, 512, 768, 1024)
# relative margin on KeOps distances (float64 rounding differs from the torch recomputation)
_REL_MARGIN = 1e-9
_FALLBACK_CHUNK = 1 << 22  # elements of a (rows x supports) distance block in the exact fallback


_AVAILABLE: dict = {}  # device -> keops_available's answer, one probe per device and process


def keops_available(device="cpu") -> tuple[bool, str]:
    """(True, "") when pykeops imports and compiles a tiny reduction on ``device`` (a torch.device
    or its name: CPU through g++, CUDA through nvrtc); else (False, reason). Probed once per device
    in a process: kpconv.neighbors asks before every "auto" search on CUDA."""
    dev = torch.device(device)
    key = str(dev)
    if key not in _AVAILABLE:
        try:
            from pykeops.torch import LazyTensor
            x = torch.zeros((2, 3), dtype=torch.float64, device=dev)
            LazyTensor(x[:, None, :]).sqdist(LazyTensor(x[None, :, :])).sum(dim=1)
            _AVAILABLE[key] = (True, "")
        except Exception as exc:  # noqa: BLE001 - any failure (import, compiler, loader) means "unusable"
            _AVAILABLE[key] = (False, f"{type(exc).__name__}: {exc}".strip()[:500])
    return _AVAILABLE[key]


def _k_bucket(k: int) -> int:
    for v in _K_LADDER:
        if k <= v:
            return v
    return -(-k // 512) * 512


def _cell_keys(q, s, q_elem, s_elem, cell):
    """int64 cell keys (elem, z, y, x), x fastest, of queries q (Nq, 3) and supports s (Ns, 3)
    float64; cells padded by one on each side so that x +- 1, y +- 1, z +- 1 never wrap.
    Returns (q_keys, s_keys, nx, nxy)."""
    both = torch.cat([q, s]) if s.shape[0] else q
    lo = torch.floor(both.min(dim=0).values / cell) - 1
    ci = lambda p: (torch.floor(p / cell) - lo).to(torch.int64)  # noqa: E731
    cq, cs = ci(q), ci(s)
    dims = torch.cat([cq, cs]).max(dim=0).values + 2
    nx, ny, nz = (int(v) for v in dims.tolist())
    if float(nx) * ny * nz * (int(max(q_elem.max(), s_elem.max())) + 1) >= 4.0e18:
        raise ValueError(f"cell size {cell} is too small for the extent of the clouds "
                         "(the cell keys would overflow 64 bits)")
    per_elem = nx * ny * nz
    key = lambda c, e: e * per_elem + (c[:, 2] * ny + c[:, 1]) * nx + c[:, 0]  # noqa: E731
    return key(cq, q_elem), key(cs, s_elem), nx, nx * ny


def _clusters(sorted_keys):
    """Clusters of equal consecutive keys: (unique keys (C,), ranges (C, 2) int64 [start, end))."""
    uk, counts = torch.unique_consecutive(sorted_keys, return_counts=True)
    ends = torch.cumsum(counts, 0)
    return uk, torch.stack([ends - counts, ends], dim=1)


def _reduction_ranges(cluster_keys, other_sorted_keys, offsets):
    """Per cluster, the runs of the other side's sorted points with keys in [k + o - 1, k + o + 1]
    for each row offset o: (slices (C,) cumulative run counts, runs (R, 2) [start, end))."""
    lo = (cluster_keys[:, None] + offsets[None, :] - 1).reshape(-1)
    hi = (cluster_keys[:, None] + offsets[None, :] + 1).reshape(-1)
    a = torch.searchsorted(other_sorted_keys, lo, right=False)
    b = torch.searchsorted(other_sorted_keys, hi, right=True)
    keep = (b > a).reshape(cluster_keys.shape[0], -1)
    runs = torch.stack([a, b], dim=1)[keep.reshape(-1)]
    return torch.cumsum(keep.sum(dim=1), 0), runs


def _keops_ranges(q_keys, s_keys, offsets):
    """KeOps block-sparse ranges for sorted query / support keys: the 6-tuple of int32 tensors
    (ranges_i, slices_i, redranges_j, ranges_j, slices_j, redranges_i), or None if no pair."""
    qk, qr = _clusters(q_keys)
    sk, sr = _clusters(s_keys)
    slices_i, red_j = _reduction_ranges(qk, s_keys, offsets)
    slices_j, red_i = _reduction_ranges(sk, q_keys, offsets)
    if red_j.shape[0] == 0:
        return None
    i32 = lambda t: t.to(torch.int32).contiguous()  # noqa: E731
    return tuple(i32(t) for t in (qr, slices_i, red_j, sr, slices_j, red_i))


def _exact_rows(rows, q, s, q_elem, s_starts, r2, limit):
    """Dense exact search for the rows `rows` (positions in q (Nq, 3) float64) against their
    element's supports in s (Ns, 3) float64: (len(rows), w) int64 global support indices sorted by
    (distance, index), -1 past each row's end; w = the largest count, capped at limit."""
    chunks = []  # (row positions, index block)
    elems = q_elem[rows]
    for b in torch.unique(elems).tolist():
        sel = torch.nonzero(elems == b).flatten()
        s0, s1 = int(s_starts[b]), int(s_starts[b + 1])
        sb = s[s0:s1]
        step = max(1, _FALLBACK_CHUNK // max(s1 - s0, 1))
        for a in range(0, sel.shape[0], step):
            part = sel[a:a + step]
            d = sb[None, :, :] - q[rows[part]][:, None, :]
            d2 = d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1] + d[..., 2] * d[..., 2]
            # supports are in index order, so a stable sort orders ties by index
            d2s, o = torch.sort(d2, dim=1, stable=True)
            k = int((d2s < r2).sum(dim=1).max()) if s1 > s0 else 0
            k = k if limit is None else min(k, limit)
            chunks.append((part, torch.where(d2s[:, :k] < r2, o[:, :k] + s0, torch.full_like(o[:, :k], -1))))
    w = max((c.shape[1] for _, c in chunks), default=0)
    out = torch.full((rows.shape[0], w), -1, dtype=torch.int64, device=q.device)
    for part, c in chunks:
        out[part, :c.shape[1]] = c
    return out


def radius_neighbors_keops(queries, supports, q_lengths, s_lengths, radius, limit=None, *,
                           block_sparse=True, cell_size=None):
    """Indices of the supports within `radius` of each query, per batch element, with pykeops.

    queries (Nq, 3), supports (Ns, 3) float32 metres, both numpy or both torch (one device, CPU or
    CUDA); q_lengths, s_lengths (B,) int; radius metres > 0; limit None or int >= 1.
    Returns (Nq, K) int64, nearest first (ties by index), shadow-padded with Ns: numpy in -> numpy
    out, torch in -> torch out on the same device. Same result as kpconv.neighbors.radius_neighbors.
    block_sparse: evaluate only nearby cell pairs (default) or every same-element pair.
    cell_size: cell side in metres for the block-sparse clusters, >= radius (default radius).
    """
    from pykeops.torch import LazyTensor

    limit = check_limit(limit)
    q_t, s_t = torch.is_tensor(queries), torch.is_tensor(supports)
    if q_t != s_t:
        raise ValueError("queries and supports must both be numpy arrays or both torch tensors")
    ql, sl, r = check_radius_query(queries, supports, q_lengths, s_lengths, radius)
    cell = r if cell_size is None else check_positive(cell_size, "cell_size")
    if cell < r:
        raise ValueError(f"cell_size {cell} must be >= radius {r}")
    if q_t:
        if queries.device != supports.device:
            raise ValueError(f"queries are on {queries.device} but supports on {supports.device}")
        device = queries.device
        q = queries.detach().to(torch.float64).contiguous()
        s = supports.detach().to(torch.float64).contiguous()
    else:
        device = torch.device("cpu")
        q = torch.from_numpy(np.ascontiguousarray(queries)).to(torch.float64)
        s = torch.from_numpy(np.ascontiguousarray(supports)).to(torch.float64)
    nq, ns = q.shape[0], s.shape[0]
    finish = (lambda t: t) if q_t else (lambda t: t.cpu().numpy())  # noqa: E731
    if nq == 0 or ns == 0:
        return finish(torch.full((nq, 0), ns, dtype=torch.int64, device=device))

    r2 = r * r
    q_elem = torch.repeat_interleave(torch.arange(ql.shape[0], device=device), torch.from_numpy(ql).to(device))
    s_elem = torch.repeat_interleave(torch.arange(sl.shape[0], device=device), torch.from_numpy(sl).to(device))
    s_starts = np.concatenate([[0], np.cumsum(sl)])
    if block_sparse:
        # the margin makes a pruned pair (cells two apart along an axis) farther than r despite
        # the rounding of p / cell
        qkey, skey, nx, nxy = _cell_keys(q, s, q_elem, s_elem, cell * (1.0 + _REL_MARGIN))
        offsets = torch.tensor([dz * nxy + dy * nx for dz in (-1, 0, 1) for dy in (-1, 0, 1)],
                               dtype=torch.int64, device=device)
    else:  # one cluster per batch element: [k - 1, k + 1] would also take the neighbouring
        qkey, skey = q_elem * 4, s_elem * 4  # elements, so space element keys by more than 2
        offsets = torch.zeros(1, dtype=torch.int64, device=device)
    qkey, q_perm = torch.sort(qkey, stable=True)
    skey, s_perm = torch.sort(skey, stable=True)
    qs, ss, q_elem_s = q[q_perm].contiguous(), s[s_perm].contiguous(), q_elem[q_perm]
    ranges = _keops_ranges(qkey, skey, offsets)
    if ranges is None:  # no query has a support cell nearby
        return finish(torch.full((nq, 0), ns, dtype=torch.int64, device=device))

    d2_lazy = LazyTensor(qs[:, None, :]).sqdist(LazyTensor(ss[None, :, :]))
    d2_lazy.ranges = ranges
    if limit is None:
        r2_lazy = LazyTensor(torch.tensor([r2], dtype=torch.float64, device=device))
        count = (r2_lazy - d2_lazy).step().sum(dim=1)
        count.ranges = ranges
        need = int(count.max()) + 1 if nq else 1
    else:
        need = limit + 1
    kp = _k_bucket(need)
    vals, j = d2_lazy.Kmin_argKmin(kp, dim=1)
    fetched = torch.isfinite(vals)
    gidx = torch.where(fetched, s_perm[j], torch.full_like(j, ns))
    d = s[torch.where(fetched, gidx, torch.zeros_like(gidx))] - qs[:, None, :]
    d2 = d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1] + d[..., 2] * d[..., 2]
    d2 = torch.where(fetched, d2, torch.full_like(d2, float("inf")))
    # order by (distance, index): sort by distance; rows with equal distances (rare for real
    # coordinates) are re-sorted by index first, then stably by distance
    d2, o = torch.sort(d2, dim=1)
    gidx = torch.gather(gidx, 1, o)
    tied = torch.nonzero(((d2[:, 1:] == d2[:, :-1]) & torch.isfinite(d2[:, 1:])).any(dim=1)).flatten()
    if tied.shape[0]:
        tg, o = torch.sort(gidx[tied], dim=1)
        td = torch.gather(d2[tied], 1, o)
        td, o = torch.sort(td, dim=1, stable=True)
        d2[tied], gidx[tied] = td, torch.gather(tg, 1, o)
    inside = d2 < r2
    cnt = inside.sum(dim=1)

    # is the fetched set enough? any unfetched support has a KeOps distance >= the K'-th one
    far = vals[:, -1] * (1.0 - _REL_MARGIN)
    if limit is None:
        unsafe = ~(far >= r2)
    else:
        full = cnt >= limit
        cut = d2[:, limit - 1]  # kp > limit
        unsafe = torch.where(full, ~(far > cut), ~(far >= r2))
    bad = torch.nonzero(unsafe).flatten()

    width_cap = kp if limit is None else limit
    res = torch.where(inside, gidx, torch.full_like(gidx, -1))[:, :width_cap]
    if bad.shape[0]:
        exact = _exact_rows(bad, qs, s, q_elem_s, s_starts, r2, limit)
        if exact.shape[1] > res.shape[1]:
            res = torch.cat([res, torch.full((nq, exact.shape[1] - res.shape[1]), -1, dtype=torch.int64,
                                             device=device)], dim=1)
        res[bad] = -1
        res[bad, :exact.shape[1]] = exact
    k = int((res >= 0).sum(dim=1).max())
    res = torch.where(res[:, :k] >= 0, res[:, :k], torch.full_like(res[:, :k], ns))
    out = torch.empty_like(res)
    out[q_perm] = res
    return finish(out)
