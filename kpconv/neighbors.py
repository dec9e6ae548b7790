"""Radius neighbours of a stacked batch: Numba cell-grid search on CPU; pykeops or brute-force
torch beside a CUDA model.

Result convention (every backend): an (Nq, K) int64 array of support indices, nearest first (ties by
lower index), only supports at distance strictly < radius and in the query's own batch element;
rows are padded with the shadow index Ns = len(supports). K is the largest neighbour count, or
min(that, limit) when a cap is given, in which case each row holds the `limit` nearest.
Distances are compared in float64, computed as (dx^2 + dy^2) + dz^2 by every backend with
separately rounded multiplies and adds (torch runs each as its own kernel, on CUDA too; pykeops'
own distances only choose candidates, which are then recomputed that way), so the backends give
identical arrays, ties and the strict radius included. benchmarks/perf_gpu.py checks that on a GPU.

Backends (radius_neighbors(backend=...); resolve_backend states what "auto" takes):
  numba  kpconv.neighbors_numba: a cell grid on CPU threads (tensors on another device are copied to
         CPU and back);
  keops  kpconv.neighbors_keops (block-sparse pykeops reductions, CPU or CUDA);
  torch  a chunked brute force on the inputs' device.
"""
from __future__ import annotations

from .checks import check_limit, check_radius_query
from .config import NEIGHBOR_BACKENDS
from .neighbors_numba import count_neighbors_numba, radius_neighbors_numba

try:
    import torch
except ImportError:  # pragma: no cover
    torch = None


def _radius_neighbors_torch(queries, supports, q_lengths, s_lengths, radius, limit=None, chunk_elems=1 << 24):
    """Brute-force chunked torch search on the inputs' device, same convention as the Numba path.

    queries (Nq, 3), supports (Ns, 3) float32 tensors (metres) on one device; lengths (B,) int;
    radius metres. Ties at equal distance are ordered by index, at the cap too.
    """
    device = queries.device
    ql = [int(v) for v in q_lengths.tolist()] if torch.is_tensor(q_lengths) else [int(v) for v in q_lengths]
    sl = [int(v) for v in s_lengths.tolist()] if torch.is_tensor(s_lengths) else [int(v) for v in s_lengths]
    r2 = float(radius) ** 2
    ns = supports.shape[0]
    q64 = queries.to(torch.float64)
    s64 = supports.to(torch.float64)
    rows = []  # (index tensor (n, k_chunk)) per chunk, padded later to the global K
    qo = so = 0
    for nqb, nsb in zip(ql, sl):
        qb = q64[qo:qo + nqb]
        sb = s64[so:so + nsb]
        step = max(1, chunk_elems // max(nsb, 1))
        for a in range(0, nqb, step):
            qc = qb[a:a + step]
            if nsb == 0:
                rows.append(torch.empty((qc.shape[0], 0), dtype=torch.int64, device=device))
                continue
            d = qc[:, None, :] - sb[None, :, :]
            d2 = d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1] + d[..., 2] * d[..., 2]
            inside = d2 < r2
            kc = int(inside.sum(dim=1).max()) if qc.shape[0] else 0
            if limit is not None:
                kc = min(kc, limit)
            if kc == 0:
                rows.append(torch.empty((qc.shape[0], 0), dtype=torch.int64, device=device))
                continue
            d2 = torch.where(inside, d2, torch.full_like(d2, float("inf")))
            # one candidate beyond the cut shows the rows where a tie straddles it: topk's choice
            # among equal distances is arbitrary there, a stable sort of the row (supports are in
            # index order) keeps the lower indices, as the Numba kernel does
            kk = min(kc + 1, nsb)
            vals, idx = torch.topk(d2, kk, dim=1, largest=False, sorted=True)
            if kk > kc:
                straddle = torch.nonzero((vals[:, kc] == vals[:, kc - 1]) & torch.isfinite(vals[:, kc])).flatten()
                vals, idx = vals[:, :kc].clone(), idx[:, :kc].clone()
                if straddle.shape[0]:
                    sv, si = torch.sort(d2[straddle], dim=1, stable=True)
                    vals[straddle], idx[straddle] = sv[:, :kc], si[:, :kc]
            # re-sort the kept set by (distance, index): sort by index, then stable sort by distance
            idx, o = torch.sort(idx, dim=1)
            vals = torch.gather(vals, 1, o)
            vals, o = torch.sort(vals, dim=1, stable=True)
            idx = torch.gather(idx, 1, o) + so
            idx = torch.where(torch.isinf(vals), torch.full_like(idx, ns), idx)
            rows.append(idx)
        qo += nqb
        so += nsb
    k = max((t.shape[1] for t in rows), default=0)
    out = torch.full((queries.shape[0], k), ns, dtype=torch.int64, device=device)
    o = 0
    for t in rows:
        out[o:o + t.shape[0], :t.shape[1]] = t
        o += t.shape[0]
    return out


def check_backend(backend: str) -> None:
    """ValueError naming the choices unless ``backend`` is one of NEIGHBOR_BACKENDS."""
    if backend not in NEIGHBOR_BACKENDS:
        raise ValueError(f"backend must be one of {', '.join(map(repr, NEIGHBOR_BACKENDS))}, got {backend!r}")


def resolve_backend(backend: str, device="cpu") -> str:
    """The backend ("numba", "keops" or "torch") that radius_neighbors takes for inputs on
    ``device`` (a torch.device or its name; numpy arrays are "cpu").

    The rule for "auto": Numba on CPU (the fastest there); on CUDA, pykeops when it imports and
    compiles on that device (kpconv.neighbors_keops.keops_available, checked once per device),
    else the torch brute force; torch on any other device. An explicit backend is returned as is,
    except "keops" where pykeops does not work: a RuntimeError giving the reason.
    """
    check_backend(backend)
    dev = torch.device(device) if torch is not None else None
    if backend in ("keops", "auto") and dev is not None and (backend == "keops" or dev.type == "cuda"):
        from . import neighbors_keops  # lazy: pykeops is an optional extra

        ok, why = neighbors_keops.keops_available(dev)
        if ok:
            return "keops"
        if backend == "keops":
            raise RuntimeError(f"neighbour backend 'keops' asked for, but pykeops does not work on {dev}: {why}")
        return "torch"
    if backend == "auto":
        return "numba" if dev is None or dev.type == "cpu" else "torch"
    return backend


def radius_neighbors(queries, supports, q_lengths, s_lengths, radius, limit=None, *, backend="auto"):
    """Indices of the supports within `radius` of each query, per batch element.

    queries (Nq, 3), supports (Ns, 3) float32 metres, both numpy or both torch; q_lengths, s_lengths
    (B,) int; radius metres > 0; limit None or int >= 1. Returns (Nq, K) int64, nearest first,
    shadow-padded with Ns (numpy in -> numpy out; torch in -> torch out on the same device).
    backend: "auto" (resolve_backend: Numba for numpy arrays and CPU tensors, pykeops for CUDA
    tensors when it works there, else torch), "numba", "torch" or "keops". All give the same array.
    """
    limit = check_limit(limit)
    check_backend(backend)
    q_t = torch is not None and torch.is_tensor(queries)
    s_t = torch is not None and torch.is_tensor(supports)
    if q_t != s_t:
        raise ValueError("queries and supports must both be numpy arrays or both torch tensors")
    ql, sl, r = check_radius_query(queries, supports, q_lengths, s_lengths, radius)
    if q_t and queries.device != supports.device:
        raise ValueError(f"queries are on {queries.device} but supports on {supports.device}")
    backend = resolve_backend(backend, queries.device if q_t else "cpu")
    if backend == "keops":
        from .neighbors_keops import radius_neighbors_keops

        return radius_neighbors_keops(queries, supports, ql, sl, r, limit)
    if not q_t:
        if backend == "torch":
            return _radius_neighbors_torch(torch.from_numpy(queries), torch.from_numpy(supports), ql, sl, r,
                                           limit).numpy()
        return radius_neighbors_numba(queries, supports, ql, sl, r, limit)
    if backend == "torch":
        return _radius_neighbors_torch(queries, supports, ql, sl, r, limit)
    out = radius_neighbors_numba(queries.detach().cpu().numpy(), supports.detach().cpu().numpy(), ql, sl, r,
                                  limit)
    return torch.from_numpy(out).to(queries.device)


def count_radius_neighbors(queries, supports, q_lengths, s_lengths, radius):
    """Number of supports strictly within `radius` of each query, same element: (Nq,) int64 numpy.

    Inputs as radius_neighbors (numpy or CPU-convertible torch); used to calibrate neighbour limits.
    """
    ql, sl, r = check_radius_query(queries, supports, q_lengths, s_lengths, radius)
    if torch is not None and torch.is_tensor(queries):
        queries = queries.detach().cpu().numpy()
    if torch is not None and torch.is_tensor(supports):
        supports = supports.detach().cpu().numpy()
    return count_neighbors_numba(queries, supports, ql, sl, r)
