"""Numba CPU kernels for KPConv and max pooling (kpconv.conv and kpconv.blocks call them on CPU).

Why: on CPU the torch formulation materialises large temporaries and walks them several times. At
the paper width a level-0 KPConv gathers an (N, H, C) copy of the features (38k x 38 x 32 floats,
185 MB for one real pair) before contracting it with the influence weights, and its backward
scatters that copy back with index_put; the influence itself costs eight elementwise passes over
(N*H, K). These kernels read the neighbours' feature rows in place, skip the zero influences (about
two thirds of them with the linear influence of the 3DMatch settings), and write each output once.

Conventions: neighbour tables are (Nq, H) int64 with the shadow index Ns = number of supports.
Influences are stored sparse, slot by slot: for slot p = i*H + h (query i, neighbour column h) the
entries t in [slot_offsets[p], slot_offsets[p+1]) give the kernel points closer than sigma,
kernel_index[t] (ascending), and their weights weights[t] (kpconv.conv.kpconv_influence builds it
with influence_kernel). The zeros are never stored nor multiplied, and the loops over
the channels carry no branch, which matters most for the narrow layers of small models (C = 1..16).
Every kernel is deterministic: each output element is summed by one thread in a fixed order (the
backward goes through a reverse table, support -> the slots that read it, instead of racing
scatter-adds).
"""
from __future__ import annotations

import math

import numba as nb
import numpy as np


_CHUNK = 64  # queries per parallel task of the influence kernels


@nb.njit(cache=True)
def _influence_chunk(ch, q_points, s_points, neighbors, kernel_t, sigma, frames, use_frames, radial, fill,
                     slot_offsets, kernel_index, weights):
    """Queries [ch*_CHUNK, (ch+1)*_CHUNK) of influence_kernel. Serial on purpose: its buffer must
    not live inside a prange body, where Numba may hoist or share an allocation between threads."""
    nq, h = neighbors.shape
    ns = s_points.shape[0]
    k = kernel_t.shape[1]
    kx, ky, kz = kernel_t[0], kernel_t[1], kernel_t[2]
    inv = 1.0 / sigma
    sigma_sq = sigma * sigma
    d2 = np.empty(k, np.float64)
    w = np.empty(k, np.float64)
    for i in range(ch * _CHUNK, min(nq, (ch + 1) * _CHUNK)):
        qx, qy, qz = np.float64(q_points[i, 0]), np.float64(q_points[i, 1]), np.float64(q_points[i, 2])
        for j in range(h):
            p = i * h + j
            idx = neighbors[i, j]
            if idx >= ns:
                if not fill:
                    slot_offsets[p + 1] = 0
                continue
            rx = np.float64(s_points[idx, 0]) - qx
            ry = np.float64(s_points[idx, 1]) - qy
            rz = np.float64(s_points[idx, 2]) - qz
            if use_frames:  # the offset in query i's local frame (rows of frames[i])
                rx, ry, rz = (frames[i, 0, 0] * rx + frames[i, 0, 1] * ry + frames[i, 0, 2] * rz,
                              frames[i, 1, 0] * rx + frames[i, 1, 1] * ry + frames[i, 1, 2] * rz,
                              frames[i, 2, 0] * rx + frames[i, 2, 1] * ry + frames[i, 2, 2] * rz)
                if radial:  # cylindrical: distance from the frame's z axis, height along it
                    rx, ry = math.sqrt(rx * rx + ry * ry), 0.0
            for m in range(k):  # contiguous over m: vectorised
                dx = rx - kx[m]
                dy = ry - ky[m]
                dz = rz - kz[m]
                d2[m] = dx * dx + dy * dy + dz * dz
            if not fill:
                n_pos = 0
                for m in range(k):
                    n_pos += d2[m] < sigma_sq
                slot_offsets[p + 1] = n_pos
                continue
            for m in range(k):  # vectorised too
                w[m] = max(0.0, 1.0 - math.sqrt(d2[m]) * inv)
            t = slot_offsets[p]
            end = slot_offsets[p + 1]
            for m in range(k):
                # Branch-free: write every value, advance past the kept ones only (about a third
                # here, so a branch would often be mispredicted); the guard keeps the value after
                # a slot's last kept one from landing in the next slot.
                if t < end:
                    kernel_index[t] = m
                    weights[t] = w[m]
                t += d2[m] < sigma_sq


@nb.njit(parallel=True, cache=True)
def influence_kernel(q_points, s_points, neighbors, kernel_t, sigma, frames, use_frames, radial, fill,
                     slot_offsets, kernel_index, weights):
    """Sparse linear KPConv influence max(0, 1 - ||(s_j - q_i) - k_m|| / sigma), in two calls.

    q_points (Nq, 3), s_points (Ns, 3) metres; kernel_t (3, K) float64 kernel points (transposed);
    neighbors (Nq, H) int64, shadow = Ns. use_frames: the offset is first expressed in query i's
    frame, frames[i] @ (s_j - q_i) with frames (Nq, 3, 3) float64 (kpconv.local_frames); otherwise
    frames is not read (any float64 (1, 3, 3) array). radial (with use_frames): the framed offset
    (x, y, z) is then read as (sqrt(x^2 + y^2), 0, z), so the x and y axes play no part.
    fill=False: slot_offsets[p + 1] = number of kernel points closer than sigma to the neighbour in
    slot p = i*H + h (0 for a shadow); the caller cumulates them into offsets (slot_offsets[0] = 0).
    fill=True: writes, for each slot, its entries t in
    [slot_offsets[p], slot_offsets[p + 1]): kernel point kernel_index[t] (ascending) and weight
    weights[t]. Both calls keep the same kernel points (squared distance < sigma^2, computed alike),
    so the counts match. Distances in float64 from the stored coordinates, rounded to weights'
    dtype at the end (the torch formula expands |a - b|^2 and loses a few float32 digits).
    """
    nchunks = (neighbors.shape[0] + _CHUNK - 1) // _CHUNK
    for ch in nb.prange(nchunks):
        _influence_chunk(ch, q_points, s_points, neighbors, kernel_t, sigma, frames, use_frames, radial, fill,
                         slot_offsets, kernel_index, weights)


@nb.njit(parallel=True, cache=True)
def contract(slot_offsets, kernel_index, weights, neighbors, feats, out):
    """out[i, m, :] = sum_h infl(i, h, m) * feats[neighbors[i, h], :], summed over h in order, with the
    sparse influence of influence_fill. neighbors (Nq, H) int64; feats (Ns, C); out (Nq, K, C)."""
    nq, h = neighbors.shape
    c = feats.shape[1]
    k = out.shape[1]
    for i in nb.prange(nq):
        for m in range(k):
            for ch in range(c):
                out[i, m, ch] = 0.0
        for j in range(h):
            p = i * h + j
            idx = neighbors[i, j]
            for t in range(slot_offsets[p], slot_offsets[p + 1]):
                m = kernel_index[t]
                w = weights[t]
                for ch in range(c):
                    out[i, m, ch] += w * feats[idx, ch]


@nb.njit(cache=True)
def reverse_table(neighbors, ns):
    """Slots p = i*H + h of the real entries of neighbors (Nq, H), grouped by support index.

    -> order (P,) int64 sorted by neighbors.flat[p] (ties by p), offsets (ns + 1,) int64: the
    slots reading support j are order[offsets[j]:offsets[j + 1]]. A counting sort, O(Nq*H).
    """
    flat = neighbors.ravel()
    offsets = np.zeros(ns + 1, np.int64)
    for p in range(flat.shape[0]):
        if flat[p] < ns:
            offsets[flat[p] + 1] += 1
    for j in range(ns):
        offsets[j + 1] += offsets[j]
    fill = offsets[:-1].copy()
    order = np.empty(offsets[ns], np.int64)
    for p in range(flat.shape[0]):
        j = flat[p]
        if j < ns:
            order[fill[j]] = p
            fill[j] += 1
    return order, offsets


@nb.njit(parallel=True, cache=True)
def contract_transpose(slot_offsets, kernel_index, weights, h, order, offsets, grad, out):
    """Gradient of `contract` w.r.t. feats: out[j, :] = sum over the slots p = (i, h) reading support
    j (reverse_table order, p ascending) of sum_m infl(i, h, m) * grad[i, m, :].

    h: the neighbour table's width H; grad (Nq, K, C); out (Ns, C), overwritten.
    """
    ns, c = out.shape
    for j in nb.prange(ns):
        for ch in range(c):
            out[j, ch] = 0.0
        for r in range(offsets[j], offsets[j + 1]):
            p = order[r]
            i = p // h
            for t in range(slot_offsets[p], slot_offsets[p + 1]):
                m = kernel_index[t]
                w = weights[t]
                for ch in range(c):
                    out[j, ch] += w * grad[i, m, ch]


@nb.njit(parallel=True, cache=True)
def densify(slot_offsets, kernel_index, weights, out):
    """The dense (Nq, H, K) influence table of a sparse one (zeros elsewhere); out overwritten."""
    nq, h, k = out.shape
    for i in nb.prange(nq):
        for j in range(h):
            p = i * h + j
            for m in range(k):
                out[i, j, m] = 0.0
            for t in range(slot_offsets[p], slot_offsets[p + 1]):
                out[i, j, kernel_index[t]] = weights[t]


@nb.njit(parallel=True, cache=True)
def max_pool(x, inds, out, arg):
    """out[m, c] = max over the real entries j of inds[m] (shadow = N skipped) of x[j, c]; arg holds
    the row index of the first maximum (a NaN wins, as in torch.max), or -1 with out = 0 when the
    row has no real entry. x (N, C); inds (M, H) int64; out (M, C); arg (M, C) int64."""
    n, c = x.shape
    mrows, h = inds.shape
    for r in nb.prange(mrows):
        for ch in range(c):
            arg[r, ch] = -1
        for j in range(h):
            idx = inds[r, j]
            if idx >= n:
                continue
            for ch in range(c):
                a = arg[r, ch]
                v = x[idx, ch]
                if a < 0 or v > out[r, ch] or (v != v and out[r, ch] == out[r, ch]):
                    out[r, ch] = v
                    arg[r, ch] = idx
        for ch in range(c):
            if arg[r, ch] < 0:
                out[r, ch] = 0.0


@nb.njit(cache=True)
def max_pool_backward(grad, arg, out):
    """out[arg[m, c], c] += grad[m, c] for arg >= 0; out (N, C) zeroed by the caller. Serial: rows
    of different m may hit the same (j, c), and M*C is small next to the forward's M*H*C."""
    mrows, c = grad.shape
    for r in range(mrows):
        for ch in range(c):
            a = arg[r, ch]
            if a >= 0:
                out[a, ch] += grad[r, ch]


@nb.njit(cache=True)
def _sym3_eigen(a, v):
    """Cyclic Jacobi on the symmetric 3x3 a (overwritten: its diagonal ends as the eigenvalues);
    v (3, 3) receives the eigenvectors as columns. Converges to the float64 rounding in a few sweeps."""
    for r in range(3):
        for c in range(3):
            v[r, c] = 1.0 if r == c else 0.0
    for _ in range(32):
        off = a[0, 1] * a[0, 1] + a[0, 2] * a[0, 2] + a[1, 2] * a[1, 2]
        if off <= 1e-32 * (a[0, 0] * a[0, 0] + a[1, 1] * a[1, 1] + a[2, 2] * a[2, 2]):
            return
        for p, q in ((0, 1), (0, 2), (1, 2)):
            if a[p, q] == 0.0:
                continue
            theta = (a[q, q] - a[p, p]) / (2.0 * a[p, q])
            t = 1.0 / (abs(theta) + math.sqrt(theta * theta + 1.0))
            if theta < 0:
                t = -t
            c = 1.0 / math.sqrt(t * t + 1.0)
            s = t * c
            for k in range(3):  # a <- a J (columns p, q), then J^T a (rows p, q); v <- v J
                akp, akq = a[k, p], a[k, q]
                a[k, p], a[k, q] = c * akp - s * akq, s * akp + c * akq
            for k in range(3):
                apk, aqk = a[p, k], a[q, k]
                a[p, k], a[q, k] = c * apk - s * aqk, s * apk + c * aqk
            for k in range(3):
                vkp, vkq = v[k, p], v[k, q]
                v[k, p], v[k, q] = c * vkp - s * vkq, s * vkp + c * vkq


@nb.njit(cache=True)
def _frames_chunk(ch, q_points, s_points, neighbors, refs, frames):
    """Queries [ch*_CHUNK, (ch+1)*_CHUNK) of local_frames_kernel (serial, for its buffers)."""
    nq, h = neighbors.shape
    ns = s_points.shape[0]
    cov = np.empty((3, 3), np.float64)
    vec = np.empty((3, 3), np.float64)
    for i in range(ch * _CHUNK, min(nq, (ch + 1) * _CHUNK)):
        qx, qy, qz = np.float64(q_points[i, 0]), np.float64(q_points[i, 1]), np.float64(q_points[i, 2])
        cov[:, :] = 0.0
        mx = my = mz = 0.0
        n = 0
        nonzero = False
        for j in range(h):
            idx = neighbors[i, j]
            if idx >= ns:
                continue
            rx = np.float64(s_points[idx, 0]) - qx
            ry = np.float64(s_points[idx, 1]) - qy
            rz = np.float64(s_points[idx, 2]) - qz
            nonzero = nonzero or rx != 0.0 or ry != 0.0 or rz != 0.0
            n += 1
            mx += rx
            my += ry
            mz += rz
            cov[0, 0] += rx * rx
            cov[0, 1] += rx * ry
            cov[0, 2] += rx * rz
            cov[1, 1] += ry * ry
            cov[1, 2] += ry * rz
            cov[2, 2] += rz * rz
        for r in range(3):
            for c in range(3):
                frames[i, r, c] = 1.0 if r == c else 0.0
        if not nonzero:
            continue
        cov[1, 0], cov[2, 0], cov[2, 1] = cov[0, 1], cov[0, 2], cov[1, 2]
        for r in range(3):
            for c in range(3):
                cov[r, c] /= n
        _sym3_eigen(cov, vec)
        lo, hi = 0, 0
        for k in range(1, 3):
            if cov[k, k] < cov[lo, lo]:
                lo = k
            if cov[k, k] >= cov[hi, hi]:
                hi = k
        if lo == hi:  # all three equal: any two distinct axes
            hi = (lo + 1) % 3
        zx, zy, zz = vec[0, lo], vec[1, lo], vec[2, lo]
        if (refs[i, 0] - qx) * zx + (refs[i, 1] - qy) * zy + (refs[i, 2] - qz) * zz < 0:
            zx, zy, zz = -zx, -zy, -zz
        xx, xy, xz = vec[0, hi], vec[1, hi], vec[2, hi]
        if mx * xx + my * xy + mz * xz < 0:
            xx, xy, xz = -xx, -xy, -xz
        frames[i, 0, 0], frames[i, 0, 1], frames[i, 0, 2] = xx, xy, xz
        frames[i, 1, 0], frames[i, 1, 1], frames[i, 1, 2] = zy * xz - zz * xy, zz * xx - zx * xz, zx * xy - zy * xx
        frames[i, 2, 0], frames[i, 2, 1], frames[i, 2, 2] = zx, zy, zz


@nb.njit(parallel=True, cache=True)
def local_frames_kernel(q_points, s_points, neighbors, refs, frames):
    """The eigenvector frames of kpconv.local_frames on CPU: frames (Nq, 3, 3) float64 written
    row-wise (x, y, z) from the real neighbours' offsets, z signed towards refs (Nq, 3) float64
    (the queries' reference points), x the axis of most variance signed towards the mean offset."""
    nchunks = (neighbors.shape[0] + _CHUNK - 1) // _CHUNK
    for ch in nb.prange(nchunks):
        _frames_chunk(ch, q_points, s_points, neighbors, refs, frames)
