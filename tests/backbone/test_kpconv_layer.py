"""KPConv layer against a naive per-point loop; shadow padding; permutation invariance; gradcheck;
the Numba CPU kernels against the torch ops; the influence cache."""
import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from kpconv.conv import InfluenceCache, KPConv, kpconv, kpconv_influence
from kpconv.kernel_points import kernel_points


def _neighbors(queries, supports, radius, limit=None):
    """Reference neighbour table by scipy: (Nq, H) int64, nearest first, shadow = len(supports)."""
    tree = cKDTree(supports)
    lists = []
    for q in queries:
        idx = np.array(tree.query_ball_point(q, radius), dtype=np.int64)
        d = np.linalg.norm(supports[idx] - q, axis=1) if len(idx) else np.zeros(0)
        idx = idx[np.argsort(d, kind="stable")]
        lists.append(idx[:limit] if limit else idx)
    h = max(1, max(len(l) for l in lists))
    out = np.full((len(queries), h), len(supports), np.int64)
    for i, l in enumerate(lists):
        out[i, :len(l)] = l
    return out


def _naive(q, s, nb, f, kp, w, sigma, average=True):
    """Per-point Python loop in float64: the operator as written in the paper."""
    out = np.zeros((len(q), w.shape[2]))
    for i in range(len(q)):
        n_real = 0
        for j in nb[i]:
            if j == len(s):
                continue
            n_real += 1
            for k in range(len(kp)):
                infl = max(0.0, 1.0 - np.linalg.norm((s[j] - q[i]) - kp[k]) / sigma)
                out[i] += infl * (f[j] @ w[k])
        if average:
            out[i] /= max(n_real, 1)
    return out


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture
def cloud():
    rng = np.random.default_rng(3)
    s = rng.uniform(0, 0.3, (120, 3))
    q = s[rng.choice(120, 40, replace=False)] + rng.normal(0, 0.01, (40, 3))
    return q, s, rng


@pytest.mark.parametrize("cpu_kernels", [True, False])
@pytest.mark.parametrize("average", [True, False])
def test_matches_naive_loop(cloud, average, cpu_kernels):
    q, s, rng = cloud
    dl = 0.04
    radius, sigma = 2.5 * dl, 2.0 * dl
    nb = _neighbors(q, s, radius)
    assert (nb == len(s)).any() and (nb < len(s)).sum(1).min() >= 1  # both real and shadow entries
    f = rng.standard_normal((len(s), 5))
    kp = kernel_points(15, radius).astype(np.float64)
    w = rng.standard_normal((15, 5, 7))
    ref = _naive(q, s, nb, f, kp, w, sigma, average)
    got = kpconv(torch.from_numpy(q), torch.from_numpy(s), torch.from_numpy(nb), torch.from_numpy(f),
                 torch.from_numpy(kp), torch.from_numpy(w), sigma, average=average, cpu_kernels=cpu_kernels)
    assert got.dtype == torch.float64
    np.testing.assert_allclose(got.numpy(), ref, atol=1e-6, rtol=1e-6)
    assert np.abs(ref).max() > 0.1  # the comparison is not between zeros


def test_layer_float32_and_chunking(cloud, monkeypatch):
    q, s, rng = cloud
    radius, sigma = 0.1, 0.08
    nb = _neighbors(q, s, radius)
    torch.manual_seed(0)
    layer = KPConv(4, 6, radius, sigma)
    f = rng.standard_normal((len(s), 4)).astype(np.float32)
    args = (torch.from_numpy(q.astype(np.float32)), torch.from_numpy(s.astype(np.float32)),
            torch.from_numpy(nb), torch.from_numpy(f))
    out = layer(*args)
    assert out.shape == (len(q), 6) and out.dtype == torch.float32
    ref = _naive(q, s, nb, f.astype(np.float64), layer.kernel_points.double().numpy(),
                 layer.weight.detach().double().numpy(), sigma)
    np.testing.assert_allclose(out.detach().numpy(), ref, atol=1e-5)
    # The torch ops (what a GPU runs) agree, and tiny chunks give the same result as one chunk.
    layer.cpu_kernels = False
    torch_ops = layer(*args).detach().numpy()
    np.testing.assert_allclose(torch_ops, ref, atol=1e-5)
    import kpconv.conv as conv_mod
    monkeypatch.setattr(conv_mod, "_CHUNK_ELEMENTS", 50)
    np.testing.assert_allclose(layer(*args).detach().numpy(), torch_ops, atol=1e-6)


def test_shadow_neighbors_contribute_nothing(cloud):
    q, s, rng = cloud
    nb = _neighbors(q, s, 0.1)
    f = torch.from_numpy(rng.standard_normal((len(s), 3)))
    kp = torch.from_numpy(kernel_points(15, 0.1).astype(np.float64))
    w = torch.from_numpy(rng.standard_normal((15, 3, 4)))
    args = (torch.from_numpy(q), torch.from_numpy(s))
    base = kpconv(*args, torch.from_numpy(nb), f, kp, w, 0.08)
    # Extra shadow columns change nothing (neither the sums nor the neighbour counts).
    padded = np.hstack([nb, np.full((len(q), 9), len(s))])
    np.testing.assert_allclose(kpconv(*args, torch.from_numpy(padded), f, kp, w, 0.08).numpy(), base.numpy(),
                               atol=1e-12)
    # A row of shadows only gives exactly zero.
    nb0 = nb.copy()
    nb0[0] = len(s)
    out0 = kpconv(*args, torch.from_numpy(nb0), f, kp, w, 0.08)
    assert torch.all(out0[0] == 0)
    # A support point located at the query itself but listed as shadow is ignored too.
    s_on_q = np.vstack([s, q[:1]])
    nb_s = np.where(nb == len(s), len(s) + 1, nb)
    f_s = torch.cat([f, torch.full((1, 3), 1e3, dtype=torch.float64)])
    got = kpconv(args[0], torch.from_numpy(s_on_q), torch.from_numpy(nb_s), f_s, kp, w, 0.08)
    np.testing.assert_allclose(got.numpy(), base.numpy(), atol=1e-12)


def test_permutation_of_supports(cloud):
    q, s, rng = cloud
    nb = _neighbors(q, s, 0.1)
    f = rng.standard_normal((len(s), 3))
    kp = torch.from_numpy(kernel_points(15, 0.1).astype(np.float64))
    w = torch.from_numpy(rng.standard_normal((15, 3, 4)))
    base = kpconv(torch.from_numpy(q), torch.from_numpy(s), torch.from_numpy(nb), torch.from_numpy(f), kp, w, 0.08)
    perm = rng.permutation(len(s))
    inv = np.empty_like(perm)
    inv[perm] = np.arange(len(s))
    remap = np.append(inv, len(s))  # shadow stays shadow
    nb_p = remap[nb]
    # Also shuffle the order of each row's neighbours: the sum does not depend on it.
    nb_p = np.take_along_axis(nb_p, rng.permuted(np.tile(np.arange(nb.shape[1]), (len(q), 1)), axis=1), 1)
    got = kpconv(torch.from_numpy(q), torch.from_numpy(s[perm]), torch.from_numpy(nb_p),
                 torch.from_numpy(f[perm]), kp, w, 0.08)
    np.testing.assert_allclose(got.numpy(), base.numpy(), atol=1e-10)


@pytest.mark.parametrize("cpu_kernels", [True, False])
def test_gradcheck_float64(cpu_kernels):
    rng = np.random.default_rng(5)
    s = rng.uniform(0, 0.1, (12, 3))
    q = s[:5].copy()
    nb = torch.from_numpy(_neighbors(q, s, 0.07))
    kp = torch.from_numpy(kernel_points(15, 0.07).astype(np.float64))
    f = torch.from_numpy(rng.standard_normal((12, 2))).requires_grad_()
    w = torch.from_numpy(rng.standard_normal((15, 2, 3))).requires_grad_()
    fn = lambda f_, w_: kpconv(torch.from_numpy(q), torch.from_numpy(s), nb, f_, kp, w_, 0.05, cpu_kernels=cpu_kernels)
    assert torch.autograd.gradcheck(fn, (f, w), eps=1e-6, atol=1e-6)


def test_bad_inputs(cloud):
    q, s, rng = cloud
    nb = torch.from_numpy(_neighbors(q, s, 0.1))
    layer = KPConv(3, 4, 0.1, 0.08).double()
    qt, st = torch.from_numpy(q), torch.from_numpy(s)
    f = torch.zeros(len(s), 3, dtype=torch.float64)
    with pytest.raises(ValueError, match="channels"):
        layer(qt, st, nb, torch.zeros(len(s), 5, dtype=torch.float64))
    with pytest.raises(ValueError, match="int64"):
        layer(qt, st, nb.int(), f)
    with pytest.raises(ValueError, match="neighbor indices"):
        layer(qt, st, nb + 1, f)
    with pytest.raises(ValueError, match="rows"):
        layer(qt, st, nb[:3], f)
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        layer(qt[:, :2], st, nb, f)
    with pytest.raises(ValueError, match="sigma"):
        KPConv(3, 4, 0.1, 0.0)
    with pytest.raises(ValueError, match="in_channels"):
        KPConv(0, 4, 0.1, 0.08)


def _naive_influence(q, s, nb, kp, sigma):
    """(Nq, H, K) float64 influence table by the formula, shadow slots 0."""
    out = np.zeros(nb.shape + (len(kp),))
    for i, row in enumerate(nb):
        for h, j in enumerate(row):
            if j < len(s):
                out[i, h] = np.maximum(0.0, 1.0 - np.linalg.norm((s[j] - q[i]) - kp, axis=1) / sigma)
    return out


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_influence_both_paths_match_formula(cloud, dtype):
    q, s, rng = cloud
    nb = _neighbors(q, s, 0.1)
    kp = kernel_points(15, 0.1).astype(np.float64)
    ref = _naive_influence(q, s, nb, kp, 0.08)
    assert 0.1 < (ref > 0).mean() < 0.9  # a mix of zero and positive influences
    args = (torch.from_numpy(q), torch.from_numpy(s), torch.from_numpy(nb), torch.from_numpy(kp), 0.08, dtype)
    sparse = kpconv_influence(*args, cpu_kernels=True)
    dense = kpconv_influence(*args, cpu_kernels=False)
    assert sparse.sparse is not None and dense.sparse is None
    # The sparse form stores exactly the positive weights (and perhaps an exact zero at the boundary).
    assert abs(len(sparse.sparse[2]) - int((ref > 0).sum())) <= 2
    tol = 1e-12 if dtype == torch.float64 else 2e-6
    for infl in (sparse, dense):
        assert infl.weights.shape == nb.shape + (15,) and infl.weights.dtype == dtype
        np.testing.assert_allclose(infl.weights.double().numpy(), ref, atol=tol)
        np.testing.assert_array_equal(infl.counts[:, 0].numpy(), np.maximum(1, (nb < len(s)).sum(1)))


def test_cpu_kernels_match_torch_ops_with_gradients():
    """Forward and gradients (features, weights) of the Numba path against the torch ops in float64,
    with rows of different lengths, a row of shadows only and repeated supports."""
    rng = np.random.default_rng(11)
    s = rng.uniform(0, 0.3, (90, 3))
    q = np.vstack([s[:30] + rng.normal(0, 0.01, (30, 3)), [[5.0, 5.0, 5.0]]])  # last query: no neighbour
    nb = _neighbors(q, s, 0.1, limit=12)
    assert (nb[-1] == len(s)).all() and (nb == len(s)).any(axis=1).sum() > 1
    kp = torch.from_numpy(kernel_points(15, 0.1).astype(np.float64))
    f_np, w_np = rng.standard_normal((len(s), 6)), rng.standard_normal((15, 6, 5))
    g = torch.from_numpy(rng.standard_normal((len(q), 5)))
    results = []
    for cpu_kernels in (True, False):
        f, w = torch.from_numpy(f_np).requires_grad_(), torch.from_numpy(w_np).requires_grad_()
        out = kpconv(torch.from_numpy(q), torch.from_numpy(s), torch.from_numpy(nb), f, kp, w, 0.08,
                     cpu_kernels=cpu_kernels)
        out.backward(g)
        results.append((out.detach(), f.grad, w.grad))
    assert torch.all(results[0][0][-1] == 0)
    for a, b in zip(*results):
        assert b.abs().max() > 0.1
        np.testing.assert_allclose(a.numpy(), b.numpy(), atol=1e-12, rtol=1e-12)


def test_influence_cache_shares_and_separates(cloud):
    q, s, rng = cloud
    qt, st = torch.from_numpy(q), torch.from_numpy(s)
    nb1, nb2 = torch.from_numpy(_neighbors(q, s, 0.1)), torch.from_numpy(_neighbors(q, s, 0.1))
    kp = torch.from_numpy(kernel_points(15, 0.1).astype(np.float64))
    cache = InfluenceCache()
    a = cache.get(qt, st, nb1, kp, 0.08, torch.float64)
    assert cache.get(qt, st, nb1, kp.clone(), 0.08, torch.float64) is a   # same table, equal kernel
    assert cache.computed == 1
    # Another table object (even with equal values), sigma, kernel, dtype or path: its own entry.
    others = [cache.get(qt, st, nb2, kp, 0.08, torch.float64), cache.get(qt, st, nb1, kp, 0.07, torch.float64),
              cache.get(qt, st, nb1, kp * 1.1, 0.08, torch.float64), cache.get(qt, st, nb1, kp, 0.08, torch.float32),
              cache.get(qt, st, nb1, kp, 0.08, torch.float64, cpu_kernels=False)]
    assert cache.computed == 6 and all(o is not a for o in others)
    # A layer given the cache returns what it returns without one.
    layer = KPConv(3, 4, 0.1, 0.08).double()
    f = torch.from_numpy(rng.standard_normal((len(s), 3)))
    fresh = InfluenceCache()
    np.testing.assert_array_equal(layer(qt, st, nb1, f, fresh).detach().numpy(), layer(qt, st, nb1, f).detach().numpy())
    np.testing.assert_array_equal(layer(qt, st, nb1, f, fresh).detach().numpy(), layer(qt, st, nb1, f).detach().numpy())
    assert fresh.computed == 1
    with pytest.raises(ValueError, match="influence of shape"):
        kpconv(qt, st, nb1[:, :3], f, layer.kernel_points, layer.weight, 0.08, influence=a)


# ----------------------------------------------------------------------------- blocks
from types import SimpleNamespace

import torch.nn.functional as F

from kpconv.blocks import (Norm, NearestUpsampleBlock, ResnetBottleneckBlock, SimpleBlock, UnaryBlock, max_pool,
                           segment_group_norm)


def _two_level_pyramid(seed=0, n=(70, 50), dl=0.04):
    """Hand-made 2-level stacked pyramid (cKDTree per batch element): level 1 = random subset."""
    rng = np.random.default_rng(seed)
    p0 = [rng.uniform(0, 0.3, (m, 3)) + 5.0 * b for b, m in enumerate(n)]  # elements far apart
    p1 = [p[rng.choice(len(p), len(p) // 3, replace=False)] + rng.normal(0, 0.005, (len(p) // 3, 3)) for p in p0]

    def stacked(qs, ss, radius):
        off, rows = 0, []
        total = sum(len(s) for s in ss)
        for q, s in zip(qs, ss):
            nb = _neighbors(q, s, radius)
            rows.append(np.where(nb == len(s), total, nb + off))
            off += len(s)
        h = max(r.shape[1] for r in rows)
        return np.vstack([np.pad(r, ((0, 0), (0, h - r.shape[1])), constant_values=total) for r in rows])

    def nearest(qs, ss):
        off, rows = 0, []
        for q, s in zip(qs, ss):
            rows.append(cKDTree(s).query(q)[1][:, None] + off)
            off += len(s)
        return np.vstack(rows)

    t = lambda a: torch.from_numpy(np.ascontiguousarray(a))
    return SimpleNamespace(
        points=[t(np.vstack(p0)), t(np.vstack(p1))],
        lengths=[torch.tensor([len(p) for p in p0]), torch.tensor([len(p) for p in p1])],
        neighbors=[t(stacked(p0, p0, 2.5 * dl)), t(stacked(p1, p1, 5 * dl))],
        pools=[t(stacked(p1, p0, 2.5 * dl))],
        upsamples=[t(nearest(p0, p1))],
        voxel_sizes=[dl, 2 * dl])


def _np_norm(x, lengths, groups, eps=1e-5):
    out, off = np.zeros_like(x), 0
    for n in lengths:
        if n == 0:
            continue
        seg = x[off:off + n].reshape(n, groups, -1)
        mu = seg.mean(axis=(0, 2), keepdims=True)
        var = seg.var(axis=(0, 2), keepdims=True)
        out[off:off + n] = ((seg - mu) / np.sqrt(var + eps)).reshape(n, -1)
        off += n
    return out


def test_instance_and_group_norm_per_element():
    rng = np.random.default_rng(1)
    lengths = [13, 0, 29]
    x = torch.from_numpy(rng.standard_normal((42, 8)) * 3 + 1)
    lt = torch.tensor(lengths)
    # Reference: torch's own instance/group norm applied to each element alone, (1, C, N_b).
    for kind, groups in (("instance", 8), ("group", 4)):
        got = segment_group_norm(x, lt, groups)
        parts = [F.group_norm(p.T[None], groups)[0].T for p in torch.split(x, lengths) if len(p)]
        np.testing.assert_allclose(got.numpy(), torch.cat(parts).numpy(), atol=1e-10)
        np.testing.assert_allclose(got.numpy(), _np_norm(x.numpy(), lengths, groups), atol=1e-10)
    # Elements do not share statistics: changing the last element leaves the first unchanged.
    norm = Norm("instance", 8).double()
    x2 = x.clone()
    x2[13:] = x2[13:] * 10 + 4
    np.testing.assert_allclose(norm(x2, lt)[:13].detach().numpy(), norm(x, lt)[:13].detach().numpy(), atol=1e-12)
    # The two-pass statistics with the affine folded in equal torch.var_mean's up to rounding.
    w, b = torch.from_numpy(rng.uniform(0.5, 1.5, 8)), torch.from_numpy(rng.uniform(-1, 1, 8))
    for groups in (8, 4, 1):
        ref = torch.cat([F.group_norm(p.T[None], groups, w, b)[0].T for p in torch.split(x, lengths) if len(p)])
        for two_pass in (True, False):
            got = segment_group_norm(x, lt, groups, weight=w, bias=b, two_pass=two_pass)
            np.testing.assert_allclose(got.numpy(), ref.numpy(), atol=1e-12)
    # groups = gcd(group_norm_groups, channels) for narrow layers.
    assert Norm("group", 24, groups=32).groups == 8
    with pytest.raises(ValueError, match="lengths sum"):
        segment_group_norm(x, torch.tensor([10, 10]), 8)
    with pytest.raises(ValueError, match="unknown norm"):
        Norm("layer", 8)


@pytest.mark.parametrize("groups", [6, 2])
def test_segment_norm_gradcheck(groups):
    """The hand-written backward of the two-pass norm with its affine (and an empty element)."""
    rng = np.random.default_rng(7)
    x = torch.from_numpy(rng.standard_normal((17, 6)) * 2 + 1).requires_grad_()
    w = torch.from_numpy(rng.uniform(0.5, 1.5, 6)).requires_grad_()
    b = torch.from_numpy(rng.uniform(-1, 1, 6)).requires_grad_()
    lengths = torch.tensor([9, 0, 8])
    fn = lambda x_, w_, b_: segment_group_norm(x_, lengths, groups, weight=w_, bias=b_)
    assert torch.autograd.gradcheck(fn, (x, w, b), eps=1e-6, atol=1e-7)


@pytest.mark.parametrize("cpu_kernels", [True, False])
def test_max_pool_against_loop(cpu_kernels):
    rng = np.random.default_rng(2)
    x = rng.standard_normal((20, 4)) - 3.0  # all negative: zero padding would leak into the max
    inds = rng.integers(0, 21, (9, 5))
    inds[3] = 20
    xt = torch.from_numpy(x).requires_grad_()
    out = max_pool(xt, torch.from_numpy(inds), cpu_kernels)
    g = rng.standard_normal(out.shape)
    out.backward(torch.from_numpy(g))
    got = out.detach().numpy()
    grad = np.zeros_like(x)  # each output's gradient goes to the row holding its maximum
    for i, row in enumerate(inds):
        real = [j for j in row if j < 20]
        np.testing.assert_allclose(got[i], x[real].max(0) if real else np.zeros(4))
        if real:
            for c in range(4):
                grad[real[int(np.argmax(x[real, c]))], c] += g[i, c]
    assert np.abs(grad).max() > 0.1
    np.testing.assert_allclose(xt.grad.numpy(), grad, atol=1e-12)


def test_nearest_upsample_matches_kdtree():
    pyr = _two_level_pyramid()
    x1 = torch.randn(len(pyr.points[1]), 6, dtype=torch.float64)
    up = NearestUpsampleBlock(0)(x1, pyr)
    p0, p1 = pyr.points[0].numpy(), pyr.points[1].numpy()
    n0 = pyr.lengths[0].tolist()
    n1 = pyr.lengths[1].tolist()
    # Brute force: nearest coarse point of the same element by full distance matrix.
    ref, o0, o1 = [], 0, 0
    for a, b in zip(n0, n1):
        d = np.linalg.norm(p0[o0:o0 + a, None] - p1[None, o1:o1 + b], axis=-1)
        ref.append(x1.numpy()[o1 + d.argmin(1)])
        o0, o1 = o0 + a, o1 + b
    np.testing.assert_allclose(up.numpy(), np.vstack(ref))


def _np_resnet(block, x, pyr, strided):
    """The bottleneck block re-computed in numpy float64 from its own weights (naive KPConv loop)."""
    lrelu = lambda v: np.where(v > 0, v, 0.1 * v)
    lv = block.level
    q_pts = pyr.points[lv + 1 if strided else lv].numpy()
    s_pts = pyr.points[lv].numpy()
    nb = (pyr.pools[lv] if strided else pyr.neighbors[lv]).numpy()
    l_in = pyr.lengths[lv].tolist()
    l_out = pyr.lengths[lv + 1 if strided else lv].tolist()

    def unary(u, v, lens):
        y = v @ u.linear.weight.detach().numpy().T
        y = _np_norm(y, lens, u.norm.groups) * u.norm.weight.detach().numpy() + u.norm.bias.detach().numpy()
        return lrelu(y) if isinstance(u.act, torch.nn.LeakyReLU) else y

    y = unary(block.unary1, x, l_in)
    y = _naive(q_pts, s_pts, nb, y, block.conv.kernel_points.numpy(), block.conv.weight.detach().numpy(),
               block.conv.sigma)
    y = lrelu(_np_norm(y, l_out, block.conv_norm.groups) * block.conv_norm.weight.detach().numpy()
              + block.conv_norm.bias.detach().numpy())
    y = unary(block.unary2, y, l_out)
    if strided:
        sc = np.stack([x[[j for j in row if j < len(x)]].max(0) for row in nb])
    else:
        sc = x
    if block.shortcut is not None:
        sc = unary(block.shortcut, sc, l_out)
    return lrelu(y + sc)


@pytest.mark.parametrize("strided,in_dim,out_dim", [(True, 6, 8), (False, 8, 8), (False, 4, 8)])
def test_resnet_block_against_numpy(strided, in_dim, out_dim):
    pyr = _two_level_pyramid()
    torch.manual_seed(0)
    block = ResnetBottleneckBlock(in_dim, out_dim, 0, radius=0.1, sigma=0.08, norm="instance",
                                  strided=strided).double()
    with torch.no_grad():  # non-trivial affine parameters
        for m in block.modules():
            if isinstance(m, Norm):
                m.weight.uniform_(0.5, 1.5)
                m.bias.uniform_(-0.3, 0.3)
    x = np.random.default_rng(4).standard_normal((len(pyr.points[0]), in_dim))
    got = block(torch.from_numpy(x), pyr)
    n_out = len(pyr.points[1 if strided else 0])
    assert got.shape == (n_out, out_dim)
    assert (block.shortcut is None) == (in_dim == out_dim)
    np.testing.assert_allclose(got.detach().numpy(), _np_resnet(block, x, pyr, strided), atol=1e-8)


def test_block_gradcheck_float64():
    pyr = _two_level_pyramid(n=(14, 10))
    torch.manual_seed(0)
    block = ResnetBottleneckBlock(3, 4, 0, radius=0.15, sigma=0.12, norm="group", groups=2, strided=True).double()
    x = torch.randn(len(pyr.points[0]), 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda v: block(v, pyr), (x,), eps=1e-6, atol=1e-5)


def test_simple_and_unary_blocks():
    pyr = _two_level_pyramid()
    torch.manual_seed(0)
    x = torch.randn(len(pyr.points[0]), 3, dtype=torch.float64)
    simple = SimpleBlock(3, 5, 0, radius=0.1, sigma=0.08, norm=None, strided=True).double()
    ref = _naive(pyr.points[1].numpy(), pyr.points[0].numpy(), pyr.pools[0].numpy(), x.numpy(),
                 simple.conv.kernel_points.numpy(), simple.conv.weight.detach().numpy(), 0.08)
    np.testing.assert_allclose(simple(x, pyr).detach().numpy(), np.where(ref > 0, ref, 0.1 * ref), atol=1e-10)
    plain = UnaryBlock(3, 2, 0, norm=None, activation=False).double()
    ref = x.numpy() @ plain.linear.weight.detach().numpy().T + plain.linear.bias.detach().numpy()
    np.testing.assert_allclose(plain(x, pyr).detach().numpy(), ref, atol=1e-12)
