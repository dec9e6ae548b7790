"""The Numba cell-grid backend of kpconv.neighbors (its result convention is stated there): the
radius search on CPU threads, and the neighbour counts that calibrate the limits.

Per batch element, supports are counting-sorted into cubic cells of side radius. With x
the fastest-varying cell axis, the cells of one (y, z) row that meet the query's ball are one
contiguous run of sorted supports, so a query scans at most 9 runs of 3 cells (rows missing the
ball skipped).
One parallel pass fills rows of a guessed width (the cap, when given; else from counts on a sample
of the queries) and counts neighbours; the few rows that overflow an uncapped guess are searched
again at the final width. The result may be a column view of a wider buffer.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numba as nb
import numpy as np

# Cells have side r: _runs relies on it (a ball meets the 3 x 3 x 3 cells around its centre).
_MAX_RUNS = 9
_DENSE_MIN_CELLS = 1 << 21
_DENSE_CELLS_PER_POINT = 8
_CHUNK = 64  # queries per parallel task: small enough to balance 2 threads on coarse levels
_WIDTH_SAMPLE = 512  # queries counted to guess the row width of an uncapped search
_WIDTH_MARGIN = 1.25


class CellGrid(NamedTuple):
    """The supports of a stacked batch sorted into cubic cells of side ``cell`` (= the radius),
    one block of cells per batch element. Numba takes it as one typed argument."""
    s_starts: np.ndarray    # (B + 1,) int64: first support of each element, then Ns
    cell: float             # cell side, metres
    r2: float               # squared search radius
    lo: np.ndarray          # (B, 3) int64 integer cell origin of each element
    dims: np.ndarray        # (B, 3) int64 cells per axis (0 for an empty element)
    dense: np.ndarray       # (B,) bool: element indexed by a dense cell table (else binary search)
    cell_off: np.ndarray    # (B + 1,) int64 offset of each dense element's table in cell_start
    cell_start: np.ndarray  # (cell_off[-1],) int64 first sorted position of each dense cell
    skeys: np.ndarray       # (Ns,) int64 cell key of each sorted support
    spts: np.ndarray        # (Ns, 3) float64 sorted support coordinates
    perm: np.ndarray        # (Ns,) int64 original index of each sorted support


@nb.njit(cache=True)
def _grid_extent(supports, s_starts, cell):
    """Per element: integer cell origin lo (B, 3) and dims (B, 3); empty elements get dims 0."""
    nb_el = s_starts.shape[0] - 1
    lo = np.zeros((nb_el, 3), np.int64)
    dims = np.zeros((nb_el, 3), np.int64)
    for b in range(nb_el):
        s = s_starts[b]
        e = s_starts[b + 1]
        if e == s:
            continue
        for d in range(3):
            mn = np.int64(np.iinfo(np.int64).max)
            mx = np.int64(np.iinfo(np.int64).min)
            for i in range(s, e):
                c = np.int64(np.floor(np.float64(supports[i, d]) / cell))
                if c < mn:
                    mn = c
                if c > mx:
                    mx = c
            lo[b, d] = mn
            dims[b, d] = mx - mn + 1
    return lo, dims


@nb.njit(parallel=True, cache=True)
def _build_cells(supports, s_starts, cell, lo, dims, dense, cell_off):
    """Sort supports by cell key per element.

    Returns perm (Ns,) original index of each sorted support, skeys (Ns,) their keys, spts (Ns, 3)
    float64 their coordinates, cell_start (cell_off[-1],) first sorted position of each dense cell.
    """
    ns = supports.shape[0]
    nb_el = s_starts.shape[0] - 1
    perm = np.empty(ns, np.int64)
    skeys = np.empty(ns, np.int64)
    spts = np.empty((ns, 3), np.float64)
    cell_start = np.zeros(cell_off[nb_el], np.int64)
    for b in nb.prange(nb_el):
        s = s_starts[b]
        e = s_starts[b + 1]
        if e == s:
            continue
        nx = dims[b, 0]
        ny = dims[b, 1]
        keys = np.empty(e - s, np.int64)
        for i in range(s, e):
            a = np.int64(np.floor(np.float64(supports[i, 0]) / cell)) - lo[b, 0]
            bb = np.int64(np.floor(np.float64(supports[i, 1]) / cell)) - lo[b, 1]
            c = np.int64(np.floor(np.float64(supports[i, 2]) / cell)) - lo[b, 2]
            keys[i - s] = a + nx * (bb + ny * c)
        if dense[b]:
            off = cell_off[b]
            ncells = cell_off[b + 1] - off - 1
            for t in range(e - s):
                cell_start[off + keys[t] + 1] += 1
            for c in range(ncells):
                cell_start[off + c + 1] += cell_start[off + c]
            fill = cell_start[off:off + ncells].copy()
            for t in range(e - s):
                pos = s + fill[keys[t]]
                fill[keys[t]] += 1
                perm[pos] = s + t
            # cell_start holds positions relative to the element; make them global
            for c in range(ncells + 1):
                cell_start[off + c] += s
        else:
            order = np.argsort(keys, kind="mergesort")
            for t in range(e - s):
                perm[s + t] = s + order[t]
        for t in range(s, e):
            j = perm[t]
            skeys[t] = keys[j - s]
            for d in range(3):
                spts[t, d] = supports[j, d]
    return perm, skeys, spts, cell_start


@nb.njit(cache=True)
def _lower_bound(a, lo, hi, v):
    while lo < hi:
        m = (lo + hi) >> 1
        if a[m] < v:
            lo = m + 1
        else:
            hi = m
    return lo


@nb.njit(cache=True)
def _runs(qx, qy, qz, b, g, runs):
    """Sorted-support runs [start, end) of CellGrid g that can hold neighbours of query (qx, qy, qz)
    in element b.

    Cells have side r, so the ball meets at most the 3 x 3 rows of cells (along x) around the
    query's cell, each 3 cells long. A row whose (y, z) box is farther than r is skipped (with a
    relative margin of 1e-6, so rounding never drops a neighbour); membership is decided later by
    the exact d2 < r2 test. Per-row x trimming (a sqrt and two floors per row) measured 3x slower
    than scanning the ~10 % extra candidates. Returns the number of runs written to runs (R, 2).
    """
    s_starts, lo, dims, cell = g.s_starts, g.lo, g.dims, g.cell
    if s_starts[b + 1] == s_starts[b]:
        return 0
    nx = dims[b, 0]
    ny = dims[b, 1]
    nz = dims[b, 2]
    # the query's cell, as the supports' cells are computed, and its offset inside it (cell units)
    fx = qx / cell
    fy = qy / cell
    fz = qz / cell
    # math.floor: np.floor on a scalar measured several times slower inside this hot function
    cx = math.floor(fx) - lo[b, 0]
    cy = math.floor(fy) - lo[b, 1]
    cz = math.floor(fz) - lo[b, 2]
    oy = fy - math.floor(fy)
    oz = fz - math.floor(fz)
    x0 = max(cx - 1, 0)
    x1 = min(cx + 1, nx - 1)
    if x0 > x1:
        return 0
    skip = g.r2 / (cell * cell) * (1.0 + 1e-6)
    is_dense = g.dense[b]
    off = g.cell_off[b]
    cell_start, skeys = g.cell_start, g.skeys
    s0 = s_starts[b]
    s1 = s_starts[b + 1]
    n = 0
    for dzc in range(-1, 2):
        z = cz + dzc
        if z < 0 or z >= nz:
            continue
        dz = 0.0 if dzc == 0 else (oz if dzc < 0 else 1.0 - oz)
        for dyc in range(-1, 2):
            y = cy + dyc
            if y < 0 or y >= ny:
                continue
            dy = 0.0 if dyc == 0 else (oy if dyc < 0 else 1.0 - oy)
            if dy * dy + dz * dz >= skip:
                continue
            row = nx * (y + ny * z)
            # inline, not through _run: the tuple-returning helper measured 3x slower here
            if is_dense:
                st = cell_start[off + row + x0]
                en = cell_start[off + row + x1 + 1]
            else:
                st = _lower_bound(skeys, s0, s1, row + x0)
                en = _lower_bound(skeys, st, s1, row + x1 + 1)
            if en > st:
                runs[n, 0] = st
                runs[n, 1] = en
                n += 1
    return n


@nb.njit(parallel=True, cache=True)
def _count_kernel(queries, q_elem, g):
    """Neighbour count of each query (Nq,) int64."""
    nq = queries.shape[0]
    r2, spts = g.r2, g.spts
    counts = np.zeros(nq, np.int64)
    nchunks = (nq + _CHUNK - 1) // _CHUNK
    for ch in nb.prange(nchunks):
        runs = np.empty((_MAX_RUNS, 2), np.int64)
        for i in range(ch * _CHUNK, min(nq, (ch + 1) * _CHUNK)):
            qx = np.float64(queries[i, 0])
            qy = np.float64(queries[i, 1])
            qz = np.float64(queries[i, 2])
            nr = _runs(qx, qy, qz, q_elem[i], g, runs)
            c = 0
            for k in range(nr):
                for t in range(runs[k, 0], runs[k, 1]):
                    dx = spts[t, 0] - qx
                    dy = spts[t, 1] - qy
                    dz = spts[t, 2] - qz
                    c += dx * dx + dy * dy + dz * dz < r2
            counts[i] = c
    return counts


@nb.njit(cache=True)
def _bucket_sort(d2, idx, c, m, r2, d2s, idxs, bins, hist):
    """Sorted (d2, idx) pairs into d2s, idxs; the first m positions are exact, the rest bucket order.

    Distances are bucketed on d2 / r2 into c buckets (about one candidate each), then a final
    insertion sort fixes the order inside buckets: far fewer mispredicted branches than a quicksort.
    """
    nbins = c
    scale = nbins / r2
    for j in range(nbins + 1):
        hist[j] = 0
    for j in range(c):
        bj = min(np.int64(d2[j] * scale), nbins - 1)
        bins[j] = bj
        hist[bj + 1] += 1
    for j in range(nbins):
        hist[j + 1] += hist[j]
    for j in range(c):
        pos = hist[bins[j]]
        hist[bins[j]] += 1
        d2s[pos] = d2[j]
        idxs[pos] = idx[j]
    # hist[b] is now the end of bucket b: only the buckets up to position m - 1 need sorting
    end = hist[min(np.int64(d2s[m - 1] * scale), nbins - 1)]
    for a in range(1, end):
        dv = d2s[a]
        iv = idxs[a]
        k = a - 1
        while k >= 0 and (d2s[k] > dv or (d2s[k] == dv and idxs[k] > iv)):
            d2s[k + 1] = d2s[k]
            idxs[k + 1] = idxs[k]
            k -= 1
        d2s[k + 1] = dv
        idxs[k + 1] = iv


@nb.njit(cache=True)
def _scan(runs, nr, spts, perm, qx, qy, qz, r2, d2, idx):
    """Candidates of runs[:nr] strictly within r: (d2, original index) appended to d2, idx (each at
    least the total run length long); returns their number. Its own function so that the buffers
    are plain arguments here: reassigned in the caller's loop, their loads measured 1.7x slower."""
    c = 0
    for k in range(nr):
        # branch-free append: write every candidate, advance only for those inside
        for u in range(runs[k, 0], runs[k, 1]):
            dx = spts[u, 0] - qx
            dy = spts[u, 1] - qy
            dz = spts[u, 2] - qz
            dd = dx * dx + dy * dy + dz * dz
            d2[c] = dd
            idx[c] = perm[u]
            c += dd < r2
    return c


@nb.njit(cache=True)
def _search_chunk(ch, queries, q_elem, g, qidx, width, shadow, out, counts):
    """Queries qidx[ch*_CHUNK : (ch+1)*_CHUNK]. Serial on purpose: buffers that grow must not live
    inside a prange body, where Numba may hoist or share their allocation between threads."""
    nq = qidx.shape[0]
    r2, spts, perm = g.r2, g.spts, g.perm
    runs = np.empty((_MAX_RUNS, 2), np.int64)
    cap = 256
    d2 = np.empty(cap, np.float64)
    idx = np.empty(cap, np.int64)
    d2s = np.empty(cap, np.float64)
    idxs = np.empty(cap, np.int64)
    bins = np.empty(cap, np.int64)
    hist = np.empty(cap + 1, np.int64)
    for t in range(ch * _CHUNK, min(nq, (ch + 1) * _CHUNK)):
        i = qidx[t]
        qx = np.float64(queries[i, 0])
        qy = np.float64(queries[i, 1])
        qz = np.float64(queries[i, 2])
        nr = _runs(qx, qy, qz, q_elem[i], g, runs)
        total = 0
        for k in range(nr):
            total += runs[k, 1] - runs[k, 0]
        if total > cap:
            cap = max(2 * cap, total)
            d2 = np.empty(cap, np.float64)
            idx = np.empty(cap, np.int64)
            d2s = np.empty(cap, np.float64)
            idxs = np.empty(cap, np.int64)
            bins = np.empty(cap, np.int64)
            hist = np.empty(cap + 1, np.int64)
        c = _scan(runs, nr, spts, perm, qx, qy, qz, r2, d2, idx)
        counts[i] = c
        m = min(c, width)
        if c == 1:
            out[i, 0] = idx[0]
        elif c > 1:
            _bucket_sort(d2, idx, c, m, r2, d2s, idxs, bins, hist)
            for j in range(m):
                out[i, j] = idxs[j]
        for j in range(m, width):
            out[i, j] = shadow


@nb.njit(parallel=True, cache=True)
def _search_kernel(queries, q_elem, g, qidx, width, shadow, out, counts):
    """One pass: for each query qidx[t], the `width` nearest within r into out[qidx[t]], count in counts.

    Candidate buffers are per chunk of queries and grow on demand, so no count pass is needed.
    """
    nq = qidx.shape[0]
    nchunks = (nq + _CHUNK - 1) // _CHUNK
    for ch in nb.prange(nchunks):
        _search_chunk(ch, queries, q_elem, g, qidx, width, shadow, out, counts)


def _numba_grid(queries, supports, ql, sl, r):
    """(contiguous queries (Nq, 3), element of each query (Nq,) int64, CellGrid of the supports)."""
    q = np.ascontiguousarray(queries)
    s = np.ascontiguousarray(supports)
    s_starts = np.zeros(sl.shape[0] + 1, np.int64)
    np.cumsum(sl, out=s_starts[1:])
    q_elem = np.repeat(np.arange(ql.shape[0], dtype=np.int64), ql)
    cell = r
    lo, dims = _grid_extent(s, s_starts, cell)
    ncells_f = dims.astype(np.float64).prod(axis=1)
    if (ncells_f >= 4.0e18).any():
        bad = int(np.flatnonzero(ncells_f >= 4.0e18)[0])
        raise ValueError(f"radius {r} is too small for the extent of batch element {bad} "
                         "(the cell grid would overflow 64-bit keys)")
    ncells = dims.prod(axis=1)
    dense = ncells <= np.maximum(_DENSE_MIN_CELLS, _DENSE_CELLS_PER_POINT * sl)
    cell_off = np.zeros(sl.shape[0] + 1, np.int64)
    np.cumsum(np.where(dense, ncells + 1, 0), out=cell_off[1:])
    perm, skeys, spts, cell_start = _build_cells(s, s_starts, cell, lo, dims, dense, cell_off)
    grid = CellGrid(s_starts=s_starts, cell=float(cell), r2=float(r * r), lo=lo, dims=dims, dense=dense,
                    cell_off=cell_off, cell_start=cell_start, skeys=skeys, spts=spts, perm=perm)
    return q, q_elem, grid


def _query_order(queries, supports, ql, sl, perm):
    """Process queries in cell order when they are the supports (cache locality), else as given."""
    same = queries is supports or (queries.shape == supports.shape and queries.strides == supports.strides
                                   and queries.ctypes.data == supports.ctypes.data)
    if same and np.array_equal(ql, sl):
        return perm
    return np.arange(queries.shape[0], dtype=np.int64)


def _width_guess(q, q_elem, grid):
    """Row width for an uncapped search: the largest count over a strided sample of the queries,
    with a margin. A guess that is too small only costs a re-search of the rows beyond it."""
    step = max(1, -(-q.shape[0] // _WIDTH_SAMPLE))
    counts = _count_kernel(np.ascontiguousarray(q[::step]), np.ascontiguousarray(q_elem[::step]), grid)
    k = int(counts.max()) if counts.shape[0] else 0
    return max(1, int(np.ceil(k * _WIDTH_MARGIN)) + 8)


@nb.njit(parallel=True, cache=True)
def _widen(out, k, shadow):
    """Copy (Nq, w) rows into a new (Nq, k) array, k > w, shadow-padded (parallel: for a large
    result numpy's copy costs as much as the search)."""
    nq, w = out.shape
    wide = np.empty((nq, k), np.int64)
    for i in nb.prange(nq):
        for j in range(w):
            wide[i, j] = out[i, j]
        for j in range(w, k):
            wide[i, j] = shadow
    return wide


def radius_neighbors_numba(queries, supports, ql, sl, r, limit):
    """Returns (Nq, K) int64; it may be a column view of a wider buffer (a copy to trim it would
    cost a large share of the search)."""
    q, q_elem, grid = _numba_grid(queries, supports, ql, sl, r)
    nq, ns = queries.shape[0], supports.shape[0]
    qidx = _query_order(queries, supports, ql, sl, grid.perm)
    width = limit if limit is not None else _width_guess(q, q_elem, grid)
    out = np.empty((nq, width), np.int64)
    counts = np.zeros(nq, np.int64)
    _search_kernel(q, q_elem, grid, qidx, width, ns, out, counts)
    k = int(counts.max()) if nq else 0
    if limit is not None or k <= width:
        return out[:, :min(k, width)]
    # uncapped and some neighbourhoods overflowed the guess: redo only those rows
    over = np.flatnonzero(counts > width).astype(np.int64)
    wide = _widen(out, k, ns)
    _search_kernel(q, q_elem, grid, over, k, ns, wide, counts)
    return wide


def count_neighbors_numba(queries, supports, ql, sl, r):
    """(Nq,) int64 numpy: supports strictly within r of each query, same element (numpy inputs,
    lengths and radius already checked)."""
    q, q_elem, grid = _numba_grid(queries, supports, ql, sl, r)
    return _count_kernel(q, q_elem, grid)
