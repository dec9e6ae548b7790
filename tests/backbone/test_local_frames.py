"""Local reference frames (kpconv.local_frames, KPFCNConfig.local_frames): a hand-worked frame, the
influence in frames against a naive loop on both paths, and the KPFCN's invariance to turning
either cloud of a stacked pair (the pyramid turned as it is, so the voxel grid plays no part)."""
import dataclasses

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from kpconv.config import KPFCNConfig
from kpconv.conv import KPConv, kpconv_influence
from kpconv.fcn import KPFCN
from kpconv.kernel_points import kernel_points
from kpconv.local_frames import local_frames, reference_points
from kpconv.pyramid import build_pyramid

SMALL = dict(first_subsampling_dl=0.05, first_feats_dim=16, final_feats_dim=32, group_norm_groups=8)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _room_corner(rng, n):
    """(M, 3) float32 metres: a floor, two walls, a ball and a box, 4 mm of noise."""
    u = rng.uniform(0, 1, (n, 2))
    parts = [np.c_[u[:, 0] * 3, u[:, 1] * 2.5, np.zeros(n)],
             np.c_[u[:, 0] * 3, np.zeros(n), u[:, 1] * 2.2],
             np.c_[np.zeros(n), u[:, 1] * 2.5, u[:, 0] * 2.2]]
    v = rng.normal(size=(n // 2, 3))
    parts.append(v / np.linalg.norm(v, axis=1, keepdims=True) * 0.3 + [1.5, 1.2, 0.5])
    b = rng.uniform(0, 1, (n // 2, 3))
    b[np.arange(n // 2), rng.integers(0, 3, n // 2)] = rng.integers(0, 2, n // 2)
    parts.append(b * [0.6, 0.4, 0.5] + [2.0, 1.6, 0.0])
    p = np.concatenate(parts)
    return (p + rng.normal(scale=0.004, size=p.shape)).astype(np.float32)


def _turned(pyr, rotations, shifts):
    """The pyramid with cloud b of every level turned by rotations[b] and moved by shifts[b]."""
    points = []
    for x, lengths in zip(pyr.points, pyr.lengths):
        parts = torch.split(x, lengths.tolist())
        points.append(torch.cat([p @ r.T + t for p, r, t in zip(parts, rotations, shifts)]))
    return dataclasses.replace(pyr, points=points)


E_Z = torch.tensor([0.0, 0, 1], dtype=torch.float64)


@pytest.mark.parametrize("cpu_kernels", [True, False])
def test_hand_worked_frames(cpu_kernels):
    """Offsets in the z = 0 plane, spread most along x, mean on the +x side.
    - Reference straight above (or below): z = +e_z (-e_z); no usable tangent, so x is the axis of
      most variance, towards the mean offset (+x).
    - Reference above and off to -y: x follows its tangent direction, -e_y.
    y follows (a rotation every time); a query without a real neighbour still gets a rotation."""
    s = torch.tensor([[0.0, 0, 0], [0.10, 0.01, 0], [0.06, 0.02, 0], [-0.04, -0.01, 0], [0.0, 0.02, 0]])
    q = torch.zeros((2, 3))
    nb = torch.tensor([[0, 1, 2, 3, 4, 5], [5, 5, 5, 5, 5, 5]])
    for ref, z_want, x_want in (([0, 0, 2.0], E_Z, None), ([0, 0, -2.0], -E_Z, None),
                                ([0, -3.0, 2.0], E_Z, torch.tensor([0.0, -1, 0], dtype=torch.float64))):
        f = local_frames(q, s, nb, torch.tensor([ref, ref]), cpu_kernels)
        x, y, z = f[0]
        assert torch.allclose(z, z_want, atol=1e-9)
        if x_want is None:
            assert float(x[0]) > 0.95 and abs(float(x[2])) < 1e-9
        else:
            assert torch.allclose(x, x_want, atol=1e-9)
        assert torch.allclose(y, torch.cross(z, x, dim=0))
        for frame in f:
            assert torch.allclose(frame @ frame.T, torch.eye(3, dtype=torch.float64), atol=1e-9)
            assert abs(float(torch.linalg.det(frame)) - 1.0) < 1e-9
    with pytest.raises(ValueError, match="q_refs must have shape"):
        local_frames(q, s, nb, torch.zeros((3, 3)))


def test_reference_points_hand_worked():
    """Two clouds. sigma None: each cloud's context mean. A small sigma: the nearest context point;
    a large one: the plain mean again; in between, a weighted mean, hand-computed."""
    pts = torch.tensor([[0.0, 0, 0], [10.0, 0, 0], [5.0, 5, 5]])
    ctx = torch.tensor([[0.0, 0, 0], [2.0, 0, 0], [5.0, 5, 6]])
    lengths, ctx_lengths = torch.tensor([2, 1]), torch.tensor([2, 1])
    means = torch.tensor([[1.0, 0, 0], [1.0, 0, 0], [5.0, 5, 6]], dtype=torch.float64)
    assert torch.allclose(reference_points(pts, lengths, ctx, ctx_lengths, None), means)
    near = torch.tensor([[0.0, 0, 0], [2.0, 0, 0], [5.0, 5, 6]], dtype=torch.float64)
    assert torch.allclose(reference_points(pts, lengths, ctx, ctx_lengths, 0.05), near)
    assert torch.allclose(reference_points(pts, lengths, ctx, ctx_lengths, 1e4), means)
    # point 0, sigma 1: weights 1 (d = 0) and exp(-4 / 2) (d = 2)
    w = np.exp(-2.0)
    got = reference_points(pts, lengths, ctx, ctx_lengths, 1.0)[0]
    assert torch.allclose(got, torch.tensor([2.0 * w / (1 + w), 0, 0], dtype=torch.float64))
    with pytest.raises(ValueError, match="no context points"):
        reference_points(pts, lengths, ctx[:2], torch.tensor([2, 0]), 1.0)
    with pytest.raises(ValueError, match="sigma must be > 0"):
        reference_points(pts, lengths, ctx, ctx_lengths, 0.0)


@pytest.mark.parametrize("cpu_kernels", [True, False])
def test_influence_in_frames_matches_naive_loop(cpu_kernels):
    rng = np.random.default_rng(3)
    q = rng.uniform(0, 0.3, (40, 3))
    s = rng.uniform(0, 0.3, (60, 3))
    d = np.linalg.norm(q[:, None] - s[None], axis=2)
    nb = np.argsort(d, 1)[:, :12]
    nb[d[np.arange(40)[:, None], nb] > 0.1] = len(s)                      # shadows beyond 0.1 m
    frames = Rotation.random(40, random_state=4).as_matrix()
    kp = kernel_points(15, 0.1).astype(np.float64)
    ref = np.zeros(nb.shape + (15,))
    for i in range(40):
        for h in range(12):
            if nb[i, h] < len(s):
                rel = frames[i] @ (s[nb[i, h]] - q[i])
                ref[i, h] = np.maximum(0, 1 - np.linalg.norm(rel - kp, axis=1) / 0.08)
    assert 0.05 < (ref > 0).mean() < 0.9
    infl = kpconv_influence(torch.from_numpy(q), torch.from_numpy(s), torch.from_numpy(nb), torch.from_numpy(kp),
                            0.08, torch.float64, cpu_kernels=cpu_kernels, frames=torch.from_numpy(frames))
    np.testing.assert_allclose(infl.weights.numpy(), ref, atol=1e-12)
    with pytest.raises(ValueError, match=r"frames must be a \(40, 3, 3\) tensor"):
        kpconv_influence(torch.from_numpy(q), torch.from_numpy(s), torch.from_numpy(nb), torch.from_numpy(kp),
                         0.08, frames=torch.eye(3))


def _in_plane_turns(frames, angles):
    """frames (N, 3, 3) with x and y turned about their own z by angles (N,) radians (z kept)."""
    c, s = np.cos(angles), np.sin(angles)
    turn = np.zeros((len(angles), 3, 3))
    turn[:, 0, 0], turn[:, 0, 1], turn[:, 1, 0], turn[:, 1, 1], turn[:, 2, 2] = c, s, -s, c, 1.0
    return turn @ frames


@pytest.mark.parametrize("cpu_kernels", [True, False])
def test_radial_influence_matches_naive_loop_and_ignores_the_in_plane_axes(cpu_kernels):
    """frame_axes "normal": the offset read as (distance from the frame's z, 0, height along z), so
    turning each frame about its own z changes no weight, where the xyz reading changes most."""
    rng = np.random.default_rng(5)
    q = rng.uniform(0, 0.3, (40, 3))
    s = rng.uniform(0, 0.3, (60, 3))
    nb = np.argsort(np.linalg.norm(q[:, None] - s[None], axis=2), 1)[:, :12]
    nb[:, -2:] = len(s)                                                    # two shadow slots each
    frames = Rotation.random(40, random_state=6).as_matrix()
    kp = kernel_points(15, 0.1).astype(np.float64)
    ref = np.zeros(nb.shape + (15,))
    for i in range(40):
        for h in range(10):
            x, y, z = frames[i] @ (s[nb[i, h]] - q[i])
            ref[i, h] = np.maximum(0, 1 - np.linalg.norm(np.array([np.hypot(x, y), 0.0, z]) - kp, axis=1) / 0.08)
    assert 0.05 < (ref > 0).mean() < 0.9

    def weights(f, radial):
        return kpconv_influence(torch.from_numpy(q), torch.from_numpy(s), torch.from_numpy(nb), torch.from_numpy(kp),
                                0.08, torch.float64, cpu_kernels=cpu_kernels, frames=torch.from_numpy(f),
                                radial=radial).weights.numpy()
    np.testing.assert_allclose(weights(frames, True), ref, atol=1e-12)
    spun = _in_plane_turns(frames, rng.uniform(0, 2 * np.pi, 40))
    np.testing.assert_allclose(weights(spun, True), ref, atol=1e-12)
    assert np.abs(weights(spun, False) - weights(frames, False)).max() > 0.3
    with pytest.raises(ValueError, match="radial offsets need frames"):
        kpconv_influence(torch.from_numpy(q), torch.from_numpy(s), torch.from_numpy(nb), torch.from_numpy(kp),
                         0.08, radial=True)


def test_frame_axes_is_checked():
    with pytest.raises(ValueError, match="frame_axes must be one of xyz, normal"):
        KPConv(2, 3, 0.1, 0.08, local_frames=True, frame_axes="cylinder")
    with pytest.raises(ValueError, match="KPFCNConfig.frame_axes must be one of"):
        KPFCN(KPFCNConfig(**SMALL, local_frames=True, frame_axes="z"))
    radial = KPFCN(KPFCNConfig(**SMALL, local_frames=True, frame_axes="normal"))
    convs = [m for m in radial.modules() if isinstance(m, KPConv)]
    assert convs and all(m.radial for m in convs)
    # without frames there is no axis to measure from: the setting is not read
    assert not any(m.radial for m in KPFCN(KPFCNConfig(**SMALL, frame_axes="normal")).modules()
                   if isinstance(m, KPConv))


def test_cache_shares_frames_per_table_and_keeps_plain_apart(corner_pyramid):
    """Two convolutions on one table share its frames; the same table without reference points is
    another influence (the plain one); passing frames beside an influence is refused."""
    from kpconv.conv import InfluenceCache, kpconv

    pyr = corner_pyramid
    q, nb = pyr.points[1], pyr.neighbors[1]
    refs = reference_points(q, pyr.lengths[1], pyr.points[3], pyr.lengths[3], 0.5)
    cache = InfluenceCache()
    kp = torch.from_numpy(np.array(kernel_points(15, 0.25)))
    framed = cache.get(q, q, nb, kp, 0.2, torch.float32, True, refs)
    assert cache.frames(q, q, nb, refs) is cache.frames(q, q, nb, refs)
    assert cache.get(q, q, nb, kp, 0.2, torch.float32, True, refs) is framed and cache.computed == 1
    plain = cache.get(q, q, nb, kp, 0.2, torch.float32, True)
    assert plain is not framed and cache.computed == 2
    assert not np.array_equal(plain.weights.numpy(), framed.weights.numpy())
    feats = torch.rand(q.shape[0], 2)
    with pytest.raises(ValueError, match="not both"):
        kpconv(q, q, nb, feats, kp, torch.rand(15, 2, 3), 0.2, influence=framed,
               frames=torch.eye(3).repeat(len(q), 1, 1))


def test_kpconv_with_frames_needs_reference_points():
    conv = KPConv(2, 3, 0.1, 0.08, local_frames=True)
    p = torch.rand(5, 3)
    with pytest.raises(ValueError, match="needs q_refs"):
        conv(p, p, torch.zeros((5, 2), dtype=torch.int64), torch.rand(5, 2))


@pytest.fixture(scope="module")
def corner_pyramid():
    rng = np.random.default_rng(0)
    a, b = _room_corner(rng, 1500), _room_corner(rng, 1200)[::-1]
    return build_pyramid(np.concatenate([a, b]), np.array([len(a), len(b)]), num_layers=4, first_dl=0.05,
                         neighbor_limits=[38, 36, 36, 38])


def _features_after_turn(pyr, local, cpu_kernels=True, share_influence=True, sigma=0.5, frame_axes="xyz"):
    rotations = [torch.from_numpy(Rotation.random(random_state=k).as_matrix()).float() for k in (1, 2)]
    shifts = [torch.tensor([1.0, -2.0, 0.5]), torch.tensor([-3.0, 0.0, 2.0])]
    cfg = KPFCNConfig(**SMALL, local_frames=local, cpu_kernels=cpu_kernels, share_influence=share_influence,
                      frame_context_sigma=sigma, frame_axes=frame_axes)
    torch.manual_seed(0)
    net = KPFCN(cfg).eval()
    with torch.no_grad():
        return net(pyr), net(_turned(pyr, rotations, shifts))


@pytest.mark.parametrize("cpu_kernels,share_influence,sigma,axes", [
    (True, True, 0.5, "xyz"), (False, False, 0.5, "xyz"), (True, True, None, "xyz"),
    (True, True, 0.5, "normal"), (False, False, 0.5, "normal")])
def test_kpfcn_with_frames_is_invariant_to_turning_each_cloud(corner_pyramid, cpu_kernels, share_influence, sigma,
                                                               axes):
    a, b = _features_after_turn(corner_pyramid, True, cpu_kernels, share_influence, sigma, axes)
    cos = torch.nn.functional.cosine_similarity(a, b, dim=1)
    # Exact up to float32 rounding, except downstream of the few queries whose reference point lies
    # almost in their tangent plane (the sign of z is a coin there): a fifth of the outputs, by the
    # receptive field, are a little off (the frames themselves: test_frames_turn_with_each_cloud).
    assert float(cos.median()) > 0.99999 and float(cos.mean()) > 0.98
    # the same network without frames: the features follow the orientation
    a, b = _features_after_turn(corner_pyramid, False, cpu_kernels, share_influence)
    assert float(torch.nn.functional.cosine_similarity(a, b, dim=1).median()) < 0.9


def test_frames_turn_with_each_cloud(corner_pyramid):
    """F -> F R^T on every neighbour and pool table when each cloud of the pyramid is turned and moved."""
    pyr = corner_pyramid
    rotations = [torch.from_numpy(Rotation.random(random_state=k).as_matrix()).float() for k in (1, 2)]
    turned = _turned(pyr, rotations, [torch.tensor([1.0, -2.0, 0.5]), torch.tensor([-3.0, 0.0, 2.0])])
    tables = [(l, l, "neighbors", l) for l in range(4)] + [(l + 1, l, "pools", l) for l in range(3)]
    for q_level, s_level, kind, t in tables:
        frames = []
        for p in (pyr, turned):
            refs = reference_points(p.points[q_level], p.lengths[q_level], p.points[3], p.lengths[3], 0.5)
            frames.append(local_frames(p.points[q_level], p.points[s_level], getattr(p, kind)[t], refs))
        n0 = int(pyr.lengths[q_level][0])
        rot = torch.cat([rotations[0].double().expand(n0, 3, 3),
                         rotations[1].double().expand(frames[0].shape[0] - n0, 3, 3)])
        agree = ((frames[0] @ rot.transpose(1, 2) - frames[1]).abs().amax((1, 2)) < 1e-4).double().mean()
        assert float(agree) > 0.995, (kind, t, float(agree))


def test_kpfcn_with_frames_on_a_real_pair(real_pair):
    src, tgt, _ = real_pair
    pyr = build_pyramid(np.concatenate([src, tgt]), np.array([len(src), len(tgt)]), num_layers=4, first_dl=0.05,
                        neighbor_limits=[38, 36, 36, 38])
    a, b = _features_after_turn(pyr, True)
    cos = torch.nn.functional.cosine_similarity(a, b, dim=1)
    assert float(cos.median()) > 0.9999 and float(cos.quantile(0.01)) > 0.99


def test_jacobi_eigen_matches_numpy():
    from kpconv.cpu_kernels import _sym3_eigen

    rng = np.random.default_rng(5)
    for k in range(200):
        m = rng.normal(size=(3, 3)) * 10.0 ** rng.uniform(-4, 1)
        a = m @ m.T if k % 2 else m + m.T                   # semi-definite and indefinite
        if k % 7 == 0:
            a[2] = a[:, 2] = 0.0                            # rank-deficient
        work, vecs = a.copy(), np.empty((3, 3))
        _sym3_eigen(work, vecs)
        vals = np.diag(work)
        np.testing.assert_allclose(np.sort(vals), np.linalg.eigvalsh(a), atol=1e-12 * max(1.0, np.abs(a).max()))
        np.testing.assert_allclose(vecs.T @ vecs, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(a @ vecs, vecs * vals, atol=1e-10 * max(1.0, np.abs(a).max()))


def test_numba_frames_match_torch_eigh(corner_pyramid):
    """Both paths on every neighbour and pool table of the corner pyramid: the same frames wherever
    the eigenvalues are apart (each axis is only defined up to its eigenspace)."""
    pyr = corner_pyramid
    tables = [(pyr.points[l], pyr.points[l], pyr.neighbors[l], pyr.lengths[l]) for l in range(4)]
    tables += [(pyr.points[l + 1], pyr.points[l], pyr.pools[l], pyr.lengths[l + 1]) for l in range(3)]
    ctx, ctx_lengths = pyr.points[3], pyr.lengths[3]
    for q, s, nb, lengths in tables:
        refs = reference_points(q, lengths, ctx, ctx_lengths, 0.5)
        a = local_frames(q, s, nb, refs, cpu_kernels=True)
        b = local_frames(q, s, nb, refs, cpu_kernels=False)
        assert a.shape == b.shape == (q.shape[0], 3, 3) and a.dtype == b.dtype == torch.float64
        agree = (a - b).abs().amax((1, 2)) < 1e-6
        assert float(agree.float().mean()) > 0.995
        np.testing.assert_allclose(torch.linalg.det(a).numpy(), 1.0, atol=1e-9)
