"""KPFCN: architecture validation, widths from DESIGN.md section 6, forward on a real pair, training."""
import dataclasses

import numpy as np
import pytest
import torch

from kpconv.config import KPFCNConfig
from kpconv.fcn import KPFCN, superpoint_level

SMALL = dict(first_feats_dim=16, final_feats_dim=128)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _pyramid(src, tgt, dl=0.025, limits=(38, 36, 36, 38)):
    from kpconv.grid import grid_subsample
    from kpconv.pyramid import build_pyramid
    pts, lengths = grid_subsample(np.concatenate([src, tgt]), np.array([len(src), len(tgt)]), dl)
    return build_pyramid(pts, lengths, num_layers=4, first_dl=dl, neighbor_limits=list(limits))


@pytest.fixture(scope="module")
def real_pyramid(real_pair):
    src, tgt, _ = real_pair
    return _pyramid(src, tgt)


def test_default_widths_and_radii():
    net = KPFCN(KPFCNConfig())
    assert superpoint_level(KPFCNConfig()) == 2 and net.output_level == 2
    b = net.blocks
    # simple 1 -> 64, resnetb 64 -> 128 (bottleneck 32) at level 0: r = 2.5 * 0.025, sigma = 2.0 * 0.025.
    assert tuple(b[0].conv.weight.shape) == (15, 1, 64)
    assert b[0].conv.radius == pytest.approx(0.0625) and b[0].conv.sigma == pytest.approx(0.05)
    assert tuple(b[1].conv.weight.shape) == (15, 32, 32) and b[1].unary2.linear.out_features == 128
    # Each strided stage doubles: 256, 512, 1024; the strided conv reads the finer level (its radius).
    outs = [blk.unary2.linear.out_features for blk in b[2:11]]
    assert outs == [256] * 3 + [512] * 3 + [1024] * 3
    assert b[8].strided and b[8].conv.radius == pytest.approx(2.5 * 0.1)
    assert b[10].conv.radius == pytest.approx(2.5 * 0.2) and b[10].conv.sigma == pytest.approx(0.4)
    # Kernel points scaled by the radius: centre + shell at 0.66 r.
    kp = b[10].conv.kernel_points.numpy()
    np.testing.assert_allclose(np.linalg.norm(kp[1:], axis=1), 0.66 * 0.5, rtol=1e-5)
    # Decoder: upsample 1024 to level 2, concat the 512 skip -> plain Linear 1536 -> 528.
    last = b[12].linear
    assert (last.in_features, last.out_features) == (1536, 528) and last.bias is not None
    assert b[12].norm.kind is None


def test_widths_scale_with_first_feats_dim():
    net = KPFCN(KPFCNConfig(**SMALL))
    assert tuple(net.blocks[0].conv.weight.shape) == (15, 1, 16)
    assert net.blocks[10].unary2.linear.out_features == 256
    assert (net.blocks[12].linear.in_features, net.blocks[12].linear.out_features) == (256 + 128, 128)


@pytest.mark.parametrize("arch,msg", [
    (["simple", "resnetb", "bogus_block", "unary"], "bogus_block"),
    (["simple", "resnetb_strided", "unary"], "strided blocks"),
    (["simple"] + ["resnetb_strided"] * 3 + ["nearest_upsample"], "end with 'unary'"),
    (["simple"] + ["resnetb_strided"] * 3 + ["nearest_upsample", "resnetb", "unary"], "may follow an upsample"),
    ([], "empty"),
])
def test_bad_architecture(arch, msg):
    with pytest.raises(ValueError, match=msg):
        KPFCN(KPFCNConfig(architecture=arch))


def test_bad_config_values():
    with pytest.raises(ValueError, match="norm"):
        KPFCN(KPFCNConfig(norm="layer"))
    with pytest.raises(ValueError, match="first_feats_dim"):
        KPFCN(KPFCNConfig(first_feats_dim=0))


def test_forward_real_pair_full_width(real_pyramid):
    torch.manual_seed(0)
    net = KPFCN(KPFCNConfig()).eval()
    with torch.no_grad():
        out = net(real_pyramid)
    n2 = real_pyramid.points[2].shape[0]
    assert 1000 < n2 < 4000  # about 1-1.6k superpoints per real fragment
    assert out.shape == (n2, 528) and out.dtype == torch.float32
    assert torch.isfinite(out).all()
    assert out.std(0).mean() > 1e-3  # not a constant map


def _crop(p, lo=(-0.6, -0.6, 1.2), size=1.2):
    lo = np.asarray(lo, np.float32)
    return p[np.all((p > lo) & (p < lo + size), axis=1)]


def test_src_features_do_not_depend_on_tgt(real_pair):
    """Per-element instance norm: the src rows are the same whether tgt is in the batch or not."""
    src, tgt, _ = real_pair
    src, tgt = _crop(src), _crop(tgt)
    torch.manual_seed(0)
    net = KPFCN(KPFCNConfig(first_feats_dim=8, final_feats_dim=32)).eval()
    with torch.no_grad():
        pair = _pyramid(src, tgt)
        both = net(pair)
        alone = net(_pyramid(src, src[:0]))
    n_src = int(pair.lengths[2][0])
    assert alone.shape[0] == n_src and both.shape[0] > n_src
    np.testing.assert_allclose(both[:n_src].numpy(), alone.numpy(), atol=1e-4)
    # Batch norm mixes the two (the reason instance norm is per element): the rows differ.
    bn = KPFCN(KPFCNConfig(first_feats_dim=8, final_feats_dim=32, norm="batch")).train()
    with torch.no_grad():
        assert not torch.allclose(bn(pair)[:n_src], bn(_pyramid(src, src[:0])), atol=1e-4)


def test_bad_pyramid_and_features(real_pyramid):
    net = KPFCN(KPFCNConfig(first_feats_dim=8, final_feats_dim=16))
    n0 = real_pyramid.points[0].shape[0]
    with pytest.raises(ValueError, match="shape"):
        net(real_pyramid, torch.ones(n0, 2))
    with pytest.raises(ValueError, match="NaN"):
        net(real_pyramid, torch.full((n0, 1), float("nan")))
    with pytest.raises(ValueError, match="voxel size"):
        KPFCN(KPFCNConfig(first_subsampling_dl=0.03, first_feats_dim=8, final_feats_dim=16))(real_pyramid)
    short = dataclasses.replace(real_pyramid, points=real_pyramid.points[:2])
    with pytest.raises(ValueError, match="levels"):
        net(short)


@pytest.mark.parametrize("norm", ["instance", "group", "batch"])
def test_small_variant_trains(real_pair, norm):
    """A few Adam steps on a crop of the real pair reduce a regression loss (a fixed random target)."""
    src, tgt, _ = real_pair
    pyr = _pyramid(_crop(src), _crop(tgt))
    torch.manual_seed(0)
    net = KPFCN(KPFCNConfig(first_feats_dim=8, final_feats_dim=16, norm=norm, group_norm_groups=4))
    target = torch.randn(pyr.points[2].shape[0], 16, generator=torch.Generator().manual_seed(1))
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    losses = []
    for _ in range(6):
        opt.zero_grad()
        loss = torch.nn.functional.mse_loss(net(pyr), target)
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert all(np.isfinite(losses))
    assert losses[-1] < 0.8 * losses[0], losses


# ----------------------------------------------------------------------------- speed switches
SWITCHES = ("share_influence", "cpu_kernels", "two_pass_norm")
TINY = dict(first_subsampling_dl=0.05, first_feats_dim=4, final_feats_dim=8, group_norm_groups=2)


def _random_pyramid(seed=0, sizes=(700, 500)):
    rng = np.random.default_rng(seed)
    clouds = [rng.uniform(0, 1.2, (n, 3)).astype(np.float32) for n in sizes]
    return _pyramid(*clouds, dl=0.05)


def _forward_backward(cfg, pyr, seed=0):
    """float64 output and gradients (input features, then every parameter) of one forward/backward."""
    torch.manual_seed(seed)
    net = KPFCN(cfg).double()
    feats = torch.from_numpy(np.random.default_rng(seed).uniform(0.5, 1.5, (pyr.points[0].shape[0], 1)))
    feats.requires_grad_()
    out = net(pyr, feats)
    target = torch.from_numpy(np.random.default_rng(seed + 1).standard_normal(out.shape))
    (out * target).sum().backward()
    return [out.detach(), feats.grad] + [p.grad for p in net.parameters()]


def _count_influences(monkeypatch):
    import kpconv.conv as conv_mod
    calls = []
    original = conv_mod.kpconv_influence
    monkeypatch.setattr(conv_mod, "kpconv_influence", lambda *a, **k: calls.append(1) or original(*a, **k))
    return calls


@pytest.mark.parametrize("cpu_kernels", [True, False])
@pytest.mark.parametrize("source", ["random", "real"])
def test_shared_influence_is_identical(request, monkeypatch, cpu_kernels, source):
    """Influence computed once per neighbour table: the same output and gradients, bit for bit, as
    computing it in every convolution; 7 tables (4 levels + 3 pools) serve the 11 convolutions."""
    if source == "real":
        src, tgt, _ = request.getfixturevalue("real_pair")
        pyr = _pyramid(_crop(src), _crop(tgt), dl=0.05)
    else:
        pyr = _random_pyramid()
    cfg = KPFCNConfig(**TINY, cpu_kernels=cpu_kernels)
    calls = _count_influences(monkeypatch)
    shared = _forward_backward(dataclasses.replace(cfg, share_influence=True), pyr)
    n_shared = len(calls)
    unshared = _forward_backward(dataclasses.replace(cfg, share_influence=False), pyr)
    assert (n_shared, len(calls) - n_shared) == (7, 11)
    assert len(shared) == len(unshared) > 30
    for a, b in zip(shared, unshared):
        assert a is not None and torch.equal(a, b)
    assert shared[1].abs().max() > 0  # the input gradient went through every level


def test_speed_switches_agree_with_the_original():
    """Every combination of the switches against all off (the original implementation), float64:
    the same values up to rounding (the Numba kernels and the two-pass norm reorder sums)."""
    pyr = _random_pyramid(seed=1)
    ref = _forward_backward(KPFCNConfig(**TINY, **{k: False for k in SWITCHES}), pyr)
    for mask in range(1, 2 ** len(SWITCHES)):
        on = {k: bool(mask >> i & 1) for i, k in enumerate(SWITCHES)}
        got = _forward_backward(KPFCNConfig(**TINY, **on), pyr)
        for a, b in zip(got, ref):
            np.testing.assert_allclose(a.numpy(), b.numpy(), rtol=1e-9, atol=1e-9 * float(b.abs().max()),
                                       err_msg=str(on))
