"""Weighted SVD (against scipy's Rotation.align_vectors and exact data) and RANSAC (both backends)."""
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from rgm_scene.estimators import (_hypothesis_coeffs, _kabsch_samples, _residual_features,
                                  _sample_distinct, ransac, weighted_svd, weighted_svd_torch)
from rgm_scene.synthetic import correspondence_problem, random_transform, transform_errors


def apply(T, X):
    return X @ T[:3, :3].T + T[:3, 3]


# ---------------------------------------------------------------------------------- weighted SVD
def test_weighted_svd_exact_on_noiseless_data():
    rng = np.random.default_rng(0)
    for _ in range(5):
        T = random_transform(rng)
        X = rng.normal(size=(50, 3))
        T_est = weighted_svd(X, apply(T, X), rng.uniform(0.1, 2.0, 50))
        np.testing.assert_allclose(T_est, T, atol=1e-9)
        assert T_est.dtype == np.float64 and T_est.shape == (4, 4)


def test_weighted_svd_matches_scipy_align_vectors_on_noisy_data():
    rng = np.random.default_rng(1)
    T = random_transform(rng)
    X = rng.normal(size=(40, 3))
    Y = apply(T, X) + rng.normal(0, 0.3, (40, 3))
    w = rng.uniform(0.0, 1.0, 40)
    T_est = weighted_svd(X, Y, w)
    cx, cy = w @ X / w.sum(), w @ Y / w.sum()
    # align_vectors(a, b) minimises sum w ||a - R b||^2; on weighted-centred data that is Kabsch.
    R_ref = Rotation.align_vectors(Y - cy, X - cx, weights=w)[0].as_matrix()
    np.testing.assert_allclose(T_est[:3, :3], R_ref, atol=1e-9)
    np.testing.assert_allclose(T_est[:3, 3], cy - R_ref @ cx, atol=1e-9)


def test_weighted_svd_corrects_reflections():
    # A mirrored target: the unconstrained orthogonal fit is a reflection (det -1).
    rng = np.random.default_rng(2)
    X = rng.normal(size=(30, 3))
    Y = X * np.array([1.0, 1.0, -1.0])
    T_est = weighted_svd(X, Y)
    assert np.linalg.det(T_est[:3, :3]) == pytest.approx(1.0, abs=1e-9)
    R_ref = Rotation.align_vectors(Y - Y.mean(0), X - X.mean(0))[0].as_matrix()
    np.testing.assert_allclose(T_est[:3, :3], R_ref, atol=1e-9)


def test_weighted_svd_ignores_zero_weight_pairs():
    rng = np.random.default_rng(3)
    T = random_transform(rng)
    X = rng.normal(size=(30, 3))
    Y = apply(T, X) + rng.normal(0, 0.01, (30, 3))
    w = rng.uniform(0.5, 1.0, 30)
    w[::3] = 0.0
    T_clean = weighted_svd(X, Y, w)
    Xc, Yc = X.copy(), Y.copy()
    Xc[::3] = rng.normal(size=(10, 3)) * 100
    Yc[::3] = rng.normal(size=(10, 3)) * 100
    np.testing.assert_allclose(weighted_svd(Xc, Yc, w), T_clean, atol=1e-12)
    np.testing.assert_allclose(T_clean, weighted_svd(X[w > 0], Y[w > 0], w[w > 0]), atol=1e-12)


@pytest.mark.parametrize("args,msg", [
    ((np.zeros((5, 2)), np.zeros((5, 2))), r"\(K, 3\)"),
    ((np.zeros((5, 3)), np.zeros((4, 3))), "same number"),
    ((np.zeros((2, 3)), np.zeros((2, 3))), "at least 3"),
    ((np.full((5, 3), np.nan), np.zeros((5, 3))), "NaN"),
    ((np.ones((5, 3)), np.ones((5, 3)), -np.ones(5)), "non-negative"),
    ((np.ones((5, 3)), np.ones((5, 3)), np.ones(4)), "weights"),
    ((np.ones((5, 3)), np.ones((5, 3)), np.array([1.0, 1, 0, 0, 0])), "3 positive"),
])
def test_weighted_svd_bad_input(args, msg):
    with pytest.raises(ValueError, match=msg):
        weighted_svd(*args)


def test_weighted_svd_torch_matches_numpy_per_batch():
    rng = np.random.default_rng(4)
    B, K = 4, 20
    X = rng.normal(size=(B, K, 3))
    Y = np.stack([apply(random_transform(rng), X[b]) for b in range(B)]) + rng.normal(0, 0.05, (B, K, 3))
    W = rng.uniform(0, 1, (B, K))
    got = weighted_svd_torch(torch.from_numpy(X), torch.from_numpy(Y), torch.from_numpy(W))
    assert got.shape == (B, 4, 4) and got.dtype == torch.float64
    for b in range(B):
        np.testing.assert_allclose(got[b].numpy(), weighted_svd(X[b], Y[b], W[b]), atol=1e-9)


def test_weighted_svd_torch_gradcheck():
    rng = np.random.default_rng(5)
    T = random_transform(rng)
    X = rng.normal(size=(2, 8, 3))
    Y = apply(T, X) + rng.normal(0, 0.1, X.shape)
    src = torch.tensor(X, requires_grad=True)
    tgt = torch.tensor(Y, requires_grad=True)
    w = torch.tensor(rng.uniform(0.2, 1.0, (2, 8)), requires_grad=True)
    assert torch.autograd.gradcheck(weighted_svd_torch, (src, tgt, w), eps=1e-6, atol=1e-5)


def test_weighted_svd_torch_bad_shapes():
    with pytest.raises(ValueError, match="B, K, 3"):
        weighted_svd_torch(torch.zeros(5, 3), torch.zeros(5, 3))
    with pytest.raises(ValueError, match="weights"):
        weighted_svd_torch(torch.zeros(1, 5, 3), torch.zeros(1, 5, 3), torch.ones(1, 4))


# ---------------------------------------------------------------------------------- torch RANSAC parts
def test_sample_distinct_is_distinct_uniform_and_seeded():
    K, B = 7, 70000
    g = torch.Generator().manual_seed(0)
    idx = _sample_distinct(K, B, 3, g, "cpu")
    s = idx.sort(1).values
    assert (s[:, 1:] > s[:, :-1]).all() and idx.min() >= 0 and idx.max() < K
    # every position is uniform over [0, K): chi-square with K - 1 = 6 dof, 99.99 % quantile ~ 27.9
    for j in range(3):
        counts = torch.bincount(idx[:, j], minlength=K).double()
        chi2 = ((counts - B / K) ** 2 / (B / K)).sum().item()
        assert chi2 < 27.9
    # every 3-subset is equally likely: C(7, 3) = 35 subsets, 34 dof, 99.99 % quantile ~ 72
    code = (s[:, 0] * K + s[:, 1]) * K + s[:, 2]
    counts = torch.unique(code, return_counts=True)[1].double()
    assert counts.numel() == 35
    chi2 = ((counts - B / 35) ** 2 / (B / 35)).sum().item()
    assert chi2 < 72
    assert torch.equal(idx, _sample_distinct(K, B, 3, torch.Generator().manual_seed(0), "cpu"))


def test_expanded_residual_count_matches_direct():
    rng = np.random.default_rng(6)
    K, B, d = 400, 64, 0.3
    X = torch.tensor(rng.normal(size=(K, 3)), dtype=torch.float32)
    R = torch.tensor(Rotation.random(B, random_state=1).as_matrix(), dtype=torch.float32)
    t = torch.tensor(rng.normal(0, 0.1, (B, 3)), dtype=torch.float32)
    Y = X @ R[0].T + t[0] + torch.tensor(rng.normal(0, 0.2, (K, 3)), dtype=torch.float32)
    phi, thr = _residual_features(X, Y, d)
    fast = (_hypothesis_coeffs(R, t) @ phi) < thr
    direct_sq = ((torch.einsum("bij,kj->bki", R.double(), X.double()) + t.double()[:, None] - Y.double()) ** 2).sum(-1)
    direct = direct_sq < d ** 2
    borderline = (direct_sq - d ** 2).abs() < 1e-4
    assert direct[0].sum() > 50                      # the first hypothesis has many inliers
    assert torch.equal(fast[~borderline], direct[~borderline])


def _svd_kabsch(x, y):
    """Reference Kabsch in float64 numpy (the textbook SVD with the determinant fix): R, t."""
    mx, my = x.mean(0), y.mean(0)
    U, _, Vt = np.linalg.svd((x - mx).T @ (y - my))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return R, my - R @ mx


def test_triplet_kabsch_matches_the_svd():
    """The closed-form 3-point solver against numpy's SVD Kabsch on 2000 samples: noisy true
    motions, unrelated triangles and mirrored ones (the rotation must flip the plane over). The rotations agree wherever the optimum is unique (the cross-covariance's
    second singular value clear of 0), and the solver's least-squares cost never exceeds the SVD's."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(3)
    B = 2000
    xs = rng.normal(size=(B, 3, 3))
    Rg = Rotation.random(B, random_state=4).as_matrix()
    ys = np.einsum("bij,bkj->bki", Rg, xs) + rng.normal(scale=0.05, size=(B, 3, 3)) + rng.normal(size=(B, 1, 3))
    ys[B // 3: 2 * B // 3] = rng.normal(size=(2 * B // 3 - B // 3, 3, 3))   # unrelated triangles
    ys[2 * B // 3:] = ys[2 * B // 3:] * np.array([1.0, 1.0, -1.0])        # mirrored triangles
    R, t, ok = _kabsch_samples(torch.tensor(xs, dtype=torch.float64), torch.tensor(ys, dtype=torch.float64))
    assert bool(ok.all())
    R, t = R.numpy(), t.numpy()
    assert np.allclose(np.linalg.det(R), 1.0) and np.allclose(R @ R.transpose(0, 2, 1), np.eye(3), atol=1e-9)
    for b in range(B):
        R_ref, t_ref = _svd_kabsch(xs[b], ys[b])
        cost = ((xs[b] @ R[b].T + t[b] - ys[b]) ** 2).sum()
        cost_ref = ((xs[b] @ R_ref.T + t_ref - ys[b]) ** 2).sum()
        assert cost <= cost_ref + 1e-9, b
        s = np.linalg.svd((xs[b] - xs[b].mean(0)).T @ (ys[b] - ys[b].mean(0)), compute_uv=False)
        if s[1] > 1e-3:
            np.testing.assert_allclose(R[b], R_ref, atol=1e-6)


def test_degenerate_samples_flagged_not_nan():
    xs = torch.tensor([[[0.0, 0, 0], [1, 1, 1], [2, 2, 2]],        # collinear
                       [[1.0, 2, 3], [1, 2, 3], [1, 2, 3]],        # coincident
                       [[0.0, 0, 0], [1, 0, 0], [0, 1, 0]]])       # fine
    R, t, ok = _kabsch_samples(xs, xs.clone())
    assert ok.tolist() == [False, False, True]
    assert torch.isfinite(R).all() and torch.isfinite(t).all()
    torch.testing.assert_close(R[2], torch.eye(3), atol=1e-5, rtol=0)


# ---------------------------------------------------------------------------------- RANSAC
@pytest.mark.parametrize("backend", ["torch", "open3d"])
def test_ransac_recovers_transform_with_70_percent_outliers(backend):
    for seed in range(3):
        X, Y, T = correspondence_problem(500, 0.7, seed)
        T_est = ransac(X, Y, distance=0.05, max_iteration=3000, seed=seed, backend=backend)
        assert T_est.shape == (4, 4) and T_est.dtype == np.float64
        rre, rte = transform_errors(T_est, T)
        assert rre < 1.0 and rte < 0.02, (backend, seed, rre, rte)


def test_ransac_torch_is_repeatable_and_accepts_tensors():
    X, Y, T = correspondence_problem(300, 0.8, 11)
    a = ransac(X, Y, max_iteration=1500, seed=7)
    b = ransac(X, Y, max_iteration=1500, seed=7)
    np.testing.assert_array_equal(a, b)
    c = ransac(torch.from_numpy(X), torch.from_numpy(Y), max_iteration=1500, seed=7, device="cpu")
    np.testing.assert_allclose(c, a, atol=1e-12)
    rre, rte = transform_errors(a, T)
    assert rre < 1.0 and rte < 0.02


def test_ransac_torch_result_is_refitted_on_its_inliers():
    # The returned transform is the least-squares fit to its own inlier set (refinement converged),
    # not the noisy minimal-sample hypothesis.
    X, Y, T = correspondence_problem(400, 0.5, 12, noise=0.01)
    T_est = ransac(X, Y, max_iteration=2000, seed=0)
    resid = np.linalg.norm(apply(T_est, X.astype(np.float64)) - Y, axis=1)
    inl = resid < 0.05
    np.testing.assert_allclose(T_est, weighted_svd(X[inl], Y[inl]), atol=1e-6)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_ransac_torch_cuda_matches_accuracy():
    X, Y, T = correspondence_problem(1000, 0.9, 3)
    dev = torch.device("cuda")
    T_est = ransac(torch.from_numpy(X).to(dev), torch.from_numpy(Y).to(dev), max_iteration=20000)
    rre, rte = transform_errors(T_est, T)
    assert rre < 1.0 and rte < 0.02


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_ransac_torch_draws_the_same_hypotheses_on_cuda():
    # the samples come from a CPU generator for every device: same seed, same winner; only the
    # float rounding of the scores and the refit differ
    X, Y, _ = correspondence_problem(800, 0.8, 4)
    on_cpu = ransac(X, Y, max_iteration=5000, seed=3, device="cpu")
    np.testing.assert_allclose(ransac(X, Y, max_iteration=5000, seed=3, device="cuda"), on_cpu, atol=1e-6)


def test_estimate_scores_on_the_given_device(monkeypatch):
    from rgm_scene import pipeline
    from rgm_scene.config import MatchingConfig

    X, Y, T = correspondence_problem(100, 0.3, 5)
    corr = pipeline.Correspondences(X, Y, np.ones(100), np.arange(100), np.arange(100))
    cfg = MatchingConfig(ransac_max_iteration=500)
    default = pipeline.estimate(corr, cfg, seed=1)
    np.testing.assert_array_equal(pipeline.estimate(corr, cfg, seed=1, device="cpu"), default)
    np.testing.assert_array_equal(pipeline.estimate(corr, cfg, seed=1, device=torch.device("cpu")), default)
    seen = []
    monkeypatch.setattr(pipeline, "ransac", lambda *a, **k: seen.append(k["device"]) or np.eye(4))
    pipeline.estimate(corr, cfg, seed=1, device="cuda:1")
    assert seen == ["cuda:1"]


def test_ransac_collinear_data_raises():
    X = np.zeros((20, 3), np.float32)
    X[:, 0] = np.arange(20)
    with pytest.raises(ValueError, match="degenerate"):
        ransac(X, X + 1, max_iteration=100)


def test_ransac_with_duplicate_points_is_finite():
    X, Y, T = correspondence_problem(200, 0.5, 13)
    X[:60], Y[:60] = X[0], Y[0]                 # many coincident correspondences
    T_est = ransac(X, Y, max_iteration=2000)
    assert np.isfinite(T_est).all()
    rre, rte = transform_errors(T_est, T)
    assert rre < 1.0 and rte < 0.02


@pytest.mark.parametrize("kwargs,msg", [
    (dict(src_pts=np.zeros((2, 3)), tgt_pts=np.zeros((2, 3))), "at least 3 correspondences"),
    (dict(src_pts=np.full((5, 3), np.nan), tgt_pts=np.zeros((5, 3))), "NaN"),
    (dict(src_pts=np.zeros((5, 3)), tgt_pts=np.zeros((6, 3))), "same number"),
    (dict(src_pts=np.zeros((5, 4)), tgt_pts=np.zeros((5, 4))), r"\(K, 3\)"),
    (dict(src_pts=np.zeros((5, 3)), tgt_pts=np.zeros((5, 3)), backend="cv2"), "backend"),
    (dict(src_pts=np.zeros((5, 3)), tgt_pts=np.zeros((5, 3)), distance=0.0), "distance"),
    (dict(src_pts=np.zeros((5, 3)), tgt_pts=np.zeros((5, 3)), max_iteration=0), "max_iteration"),
    (dict(src_pts=np.zeros((5, 3)), tgt_pts=np.zeros((5, 3)), confidence=1.5), "confidence"),
    (dict(src_pts=np.zeros((5, 3)), tgt_pts=np.zeros((5, 3)), ransac_n=2), "ransac_n"),
])
def test_ransac_bad_input(kwargs, msg):
    with pytest.raises(ValueError, match=msg):
        ransac(**kwargs)
