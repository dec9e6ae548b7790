"""RGM head: shapes and marginals, padding equivalence, gradients, bad input, and end to end on a
real 3DMatch pair (head + Soft2Hard + RANSAC recovers the ground-truth transform)."""
from dataclasses import replace

import numpy as np
import pytest
import torch

from rgm_scene.config import HeadConfig
from rgm_scene.geometry import rotation_error_deg
from rgm_scene.loss import gt_node_correspondences
from rgm_scene.model.edge_generator import soft_adjacency
from rgm_scene.model.rgm import RGMHead, pad_nodes

SMALL = HeadConfig(in_dim=16, hidden_dim=32, num_heads=4, ff_dim=64, num_blocks=2, sinkhorn_iterations=20)


def _head(cfg=SMALL, seed=0):
    torch.manual_seed(seed)
    return RGMHead(cfg).eval()


@pytest.mark.parametrize("slack", ["rpm", "ot"])
def test_output_shapes_and_marginals(slack):
    g = torch.Generator().manual_seed(0)
    head = _head(replace(SMALL, sinkhorn_slack=slack))
    fx, fy = torch.randn(2, 30, 16, generator=g), torch.randn(2, 25, 16, generator=g)
    with torch.no_grad():
        out = head(fx, fy)
    assert len(out["log_C"]) == SMALL.num_blocks
    assert all(lc.shape == (2, 31, 26) for lc in out["log_C"])
    C = out["C"].double()
    assert torch.allclose(C, out["log_C"][-1].exp().double())
    assert (C[:, :30, :].sum(2) - 1).abs().max() < 1e-3
    assert (C[:, :, :25].sum(1) - 1).abs().max() < 1e-3


@pytest.mark.parametrize("slack", ["rpm", "ot"])
def test_padded_batch_equals_pairs_alone(slack):
    g = torch.Generator().manual_seed(1)
    head = _head(replace(SMALL, sinkhorn_slack=slack))
    pairs = [(torch.randn(30, 16, generator=g), torch.randn(20, 16, generator=g)),
             (torch.randn(24, 16, generator=g), torch.randn(37, 16, generator=g))]
    X, mx = pad_nodes([p[0] for p in pairs])
    Y, my = pad_nodes([p[1] for p in pairs])
    assert X.shape == (2, 30, 16) and mx.sum(1).tolist() == [30, 24]
    X[1, 24:] = 5.0        # whatever sits in the padding must not matter
    with torch.no_grad():
        batched = head(X, Y, mx, my)
        for b, (fx, fy) in enumerate(pairs):
            n, m = len(fx), len(fy)
            for blk in range(SMALL.num_blocks):
                alone = head(fx[None], fy[None])["log_C"][blk][0].exp()
                full = batched["log_C"][blk][b].exp()
                rows = list(range(n)) + [X.shape[1]]
                cols = list(range(m)) + [Y.shape[1]]
                assert torch.allclose(full[rows][:, cols], alone, atol=1e-5)
            C = batched["C"][b]
            assert torch.all(C[n:X.shape[1]] == 0) and torch.all(C[:, m:Y.shape[1]] == 0)


def test_unpadded_inference_skips_the_mask_with_the_same_result(monkeypatch):
    """One pair at inference passes no key-padding mask (torch's fused attention path): the soft
    matrices equal the masked path's to float rounding; with gradients the mask stays."""
    from rgm_scene.model import edge_generator

    g = torch.Generator().manual_seed(2)
    head = _head()
    fx, fy = torch.randn(1, 40, 16, generator=g), torch.randn(1, 33, 16, generator=g)
    full = torch.ones(1, 40, dtype=torch.bool)
    with torch.no_grad():
        assert edge_generator._padding(full) is None
        fused = head(fx, fy)["log_C"]
        monkeypatch.setattr(edge_generator, "_padding", lambda mask: ~mask)
        masked = head(fx, fy)["log_C"]
    for a, b in zip(fused, masked):
        assert torch.allclose(a.exp(), b.exp(), atol=1e-5)
    monkeypatch.undo()
    assert torch.equal(edge_generator._padding(full), ~full)            # gradients on: the mask is kept
    with torch.no_grad():
        part = full.clone()
        part[0, -3:] = False
        assert torch.equal(edge_generator._padding(part), ~part)        # padding present: the mask is kept


def test_gradients_reach_weights_and_features():
    g = torch.Generator().manual_seed(2)
    head = _head()
    head.train()
    fx = torch.randn(1, 12, 16, generator=g, requires_grad=True)
    fy = torch.randn(1, 14, 16, generator=g, requires_grad=True)
    out = head(fx, fy)
    target = torch.rand(out["C"].shape, generator=g)
    ((out["C"][:, :12, :14] - target[:, :12, :14]) ** 2).sum().backward()
    for aff in head.affinity:
        assert aff.weight.grad is not None and aff.weight.grad.abs().sum() > 0
    assert head.input_proj.weight.grad.abs().sum() > 0
    assert head.edge[0].encoder.self_attn.in_proj_weight.grad.abs().sum() > 0
    assert fx.grad.abs().sum() > 0 and fy.grad.abs().sum() > 0
    assert all(torch.isfinite(p.grad).all() for p in head.parameters() if p.grad is not None)


def test_soft_adjacency_rows_over_real_nodes_only():
    g = torch.Generator().manual_seed(3)
    t = torch.randn(1, 6, 8, generator=g)
    mask = torch.tensor([[True, True, True, True, False, False]])
    e = soft_adjacency(t, mask)
    ref = torch.softmax(t[0, :4] @ t[0, :4].T / np.sqrt(8), dim=1)
    assert torch.allclose(e[0, :4, :4], ref, atol=1e-6)
    assert torch.all(e[0, 4:] == 0) and torch.all(e[0, :, 4:] == 0)


def test_bad_input_raises():
    head = _head()
    with pytest.raises(ValueError, match="feats_src"):
        head(torch.randn(1, 5, 8), torch.randn(1, 5, 16))
    with pytest.raises(ValueError, match="NaN"):
        head(torch.full((1, 5, 16), float("nan")), torch.randn(1, 5, 16))
    with pytest.raises(ValueError, match="no real node"):
        head(torch.randn(1, 5, 16), torch.randn(1, 5, 16), mask_src=torch.zeros(1, 5, dtype=torch.bool))
    with pytest.raises(ValueError, match="batch sizes"):
        head(torch.randn(1, 5, 16), torch.randn(2, 5, 16))
    with pytest.raises(ValueError, match="sinkhorn_slack"):
        RGMHead(replace(SMALL, sinkhorn_slack="dustbin"))
    with pytest.raises(ValueError, match="no nodes"):
        pad_nodes([torch.randn(3, 4), torch.randn(0, 4)])
    with pytest.raises(ValueError, match="feature size"):
        pad_nodes([torch.randn(3, 4), torch.randn(3, 5)])


def superpoints(points: np.ndarray) -> np.ndarray:
    """Cascaded grid subsampling 0.025 -> 0.05 -> 0.1 m, as the backbone's level 2."""
    from kpconv.grid import grid_subsample
    lengths = np.array([len(points)])
    for voxel in (0.025, 0.05, 0.1):
        points, lengths = grid_subsample(points, lengths, voxel)
    return points


def test_end_to_end_real_pair_recovers_transform(real_pair):
    from rgm_scene.estimators import ransac
    from rgm_scene.matching import soft2hard

    src, tgt, T = real_pair
    ps, pt = superpoints(src), superpoints(tgt)
    corr = gt_node_correspondences(ps, pt, T, radius=0.15)
    assert len(corr) > 100
    # Features that encode the true correspondence: shared for matched nodes, independent otherwise.
    rng = np.random.default_rng(0)
    dim = 64
    fs = rng.standard_normal((len(ps), dim)).astype(np.float32)
    ft = rng.standard_normal((len(pt), dim)).astype(np.float32)
    ft[corr[:, 1]] = fs[corr[:, 0]]
    # Untrained head with default initialisation, seeded so the run is repeatable.
    head = _head(HeadConfig(in_dim=dim, hidden_dim=64, num_heads=4, ff_dim=128, num_blocks=2), seed=0)
    with torch.no_grad():
        C = head(torch.from_numpy(fs)[None], torch.from_numpy(ft)[None])["C"][0, :len(ps), :len(pt)]
    si, ti, scores = soft2hard(C, tau=0.7)
    assert len(si) >= 30
    truth = set(map(tuple, corr.tolist()))
    inlier_ratio = np.mean([(a, b) in truth for a, b in zip(si, ti)])
    assert inlier_ratio > 0.1
    T_est = ransac(ps[si], pt[ti], distance=0.05, max_iteration=50000, seed=0, backend="torch")
    assert rotation_error_deg(T_est[:3, :3], T[:3, :3]) < 5.0
    assert np.linalg.norm(T_est[:3, 3] - T[:3, 3]) < 0.10
