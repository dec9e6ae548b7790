"""SC2-PCR (rgm_scene.sc2): its matrices against brute force, planted problems against RANSAC,
determinism, chunking, and degenerate inputs."""
import itertools

import numpy as np
import pytest
import torch

from rgm_scene.estimators import ransac
from rgm_scene.sc2 import (SC2Params, _compatibility, _local_maxima, _rank_desc, _sc2_row_sums, _sc2_rows, sc2,
                           sc2_pcr)
from rgm_scene.synthetic import correspondence_problem, random_transform, transform_errors
from test_estimators import apply


def _brute_sc2(X, Y, d_thr):
    """First- and second-order compatibility by loops over pairs and triples (the definitions)."""
    K = len(X)
    C = np.zeros((K, K), dtype=int)
    for i, j in itertools.product(range(K), range(K)):
        if i != j:
            C[i, j] = abs(np.linalg.norm(X[i] - X[j]) - np.linalg.norm(Y[i] - Y[j])) < d_thr
    S = np.zeros((K, K), dtype=int)
    for i, j in itertools.product(range(K), range(K)):
        if C[i, j]:
            S[i, j] = sum(C[i, k] and C[k, j] for k in range(K))
    return C, S


def test_compatibility_and_second_order_match_brute_force_in_any_block_size():
    X, Y, _ = correspondence_problem(40, 0.5, seed=0, extent=0.4)
    C_ref, S_ref = _brute_sc2(X.astype(np.float64), Y.astype(np.float64), 0.1)
    assert 0 < C_ref.sum() < C_ref.size and S_ref.max() > 0     # neither all nor nothing compatible
    Xt, Yt = torch.from_numpy(X), torch.from_numpy(Y)
    for block in (7, 40, 1024):
        C = _compatibility(Xt, Yt, 0.1, block)
        np.testing.assert_array_equal(C.numpy(), C_ref.astype(bool))
        assert torch.equal(C, C.T)         # symmetric by construction, whatever the row blocks
        rows = torch.tensor([0, 5, 39, 17])
        np.testing.assert_array_equal(_sc2_rows(C, rows, block).numpy(), S_ref[rows.numpy()])
    for block in (7, 10, 13, 64, 1024):    # the row-sum blocks are at least 64 rows: K = 40 is one
        np.testing.assert_array_equal(_sc2_row_sums(C, block).numpy(), S_ref.sum(1))
    X, Y, _ = correspondence_problem(300, 0.5, seed=1, extent=0.6)
    C = _compatibility(torch.from_numpy(X), torch.from_numpy(Y), 0.1, 1024)
    full = _sc2_rows(C, torch.arange(300), 1024).sum(1)
    for block in (64, 75, 100, 1024):      # 5, 4, 3 and 4 (K / 4) row blocks
        np.testing.assert_array_equal(_sc2_row_sums(C, block).numpy(), full.numpy())


def test_rank_desc_is_a_stable_descending_order():
    v = torch.tensor([[3.0, 1.0, 3.0, 0.0, 2.0, 3.0], [0.0, 0.0, 0.0, 0.0, 1.0, 0.0]])
    ref = torch.sort(v, dim=1, descending=True, stable=True).indices[:, :4]
    assert torch.equal(_rank_desc(v, 4), ref)
    assert _rank_desc(v, 4)[0].tolist() == [0, 2, 5, 4]


def test_non_maximum_suppression_matches_brute_force():
    rng = np.random.default_rng(1)
    X = rng.uniform(0, 1, (60, 3)).astype(np.float32)
    score = rng.integers(0, 5, 60).astype(np.float32)              # ties on purpose
    ref = [all(score[i] >= score[j] for j in range(60) if np.linalg.norm(X[i] - X[j]) < 0.3)
           for i in range(60)]
    for block in (8, 1024):
        got = _local_maxima(torch.from_numpy(X), torch.from_numpy(score), 0.3, block)
        np.testing.assert_array_equal(got.numpy(), ref)


@pytest.mark.parametrize("inlier_ratio,seed", [(0.02, 0), (0.03, 1), (0.04, 2)])
def test_planted_problem_solved_where_ransac_fails(inlier_ratio, seed):
    """1,000 correspondences with 2-4 % inliers among uniform outliers. SC2 scores 200 hypotheses;
    RANSAC gets 2,000 (with 20-40 inliers a minimal sample is clean with probability 8e-6 to 6e-5
    per draw). In SC2's wall time RANSAC scored 4.7k-6.5k hypotheses at one thread on the dev
    machine, and failed at 2 and 5 % inliers (benchmarks/perf_estimators.py measures that budget;
    a timed budget has no place in a test)."""
    X, Y, T = correspondence_problem(1000, 1.0 - inlier_ratio, seed)
    res = sc2_pcr(X, Y)
    rot, trans = transform_errors(res.transform, T)
    assert rot < 0.5 and trans < 0.01, (rot, trans)
    assert res.inliers >= round(inlier_ratio * 1000) * 0.9
    rot_r, trans_r = transform_errors(ransac(X, Y, distance=0.1, max_iteration=2000, seed=seed), T)
    assert rot_r > 5.0 or trans_r > 0.1, (rot_r, trans_r)


def test_exact_on_noiseless_inliers_and_identical_for_the_same_input():
    rng = np.random.default_rng(3)
    T = random_transform(rng)
    X = rng.uniform(-1, 1, (300, 3))
    Y = apply(T, X)
    Y[150:] = rng.uniform(-1, 1, (150, 3))
    a = sc2_pcr(X, Y)
    np.testing.assert_allclose(a.transform, T, atol=1e-9)
    assert a.inliers >= 150
    b = sc2_pcr(X, Y)
    assert np.array_equal(a.transform, b.transform) and a.best_seed == b.best_seed
    # torch input, and smaller blocks of SC2 and of seeds: the same seeds and sets, the same result
    c = sc2_pcr(torch.from_numpy(X), torch.from_numpy(Y), block=37, seed_block=5)
    np.testing.assert_allclose(c.transform, a.transform, atol=1e-12)
    assert c.best_seed == a.best_seed and c.inliers == a.inliers


def test_input_order_does_not_matter_beyond_ties():
    X, Y, T = correspondence_problem(500, 0.9, seed=4)
    perm = np.random.default_rng(0).permutation(500)
    a, b = sc2(X, Y), sc2(X[perm], Y[perm])
    assert max(transform_errors(a, T)[0], transform_errors(b, T)[0]) < 0.5
    assert np.abs(a - b).max() < 1e-3


@pytest.mark.parametrize("K", [0, 1, 2])
def test_fewer_than_three_correspondences_is_an_error(K):
    with pytest.raises(ValueError, match="at least 3 correspondences"):
        sc2(np.zeros((K, 3)), np.zeros((K, 3)))


@pytest.mark.parametrize("kind", ["identical", "collinear"])
def test_degenerate_correspondences_are_an_error_not_nan(kind):
    rng = np.random.default_rng(5)
    if kind == "identical":
        X = np.tile([[0.3, -0.2, 1.0]], (50, 1))
    else:
        X = np.outer(rng.uniform(-1, 1, 50), [1.0, 2.0, -0.5]) + [0.1, 0.2, 0.3]
    Y = apply(random_transform(rng), X)
    with pytest.raises(ValueError, match="collinear or coincident"):
        sc2(X, Y)


def test_bad_inputs_and_params_are_one_line_errors():
    X = np.zeros((10, 3))
    with pytest.raises(ValueError, match="NaN"):
        sc2(np.full((10, 3), np.nan), X)
    with pytest.raises(ValueError, match="same number"):
        sc2(X, np.zeros((9, 3)))
    for bad, msg in ((dict(d_thr=0.0), "d_thr"), (dict(k1=10, k2=20), "k1"), (dict(k2=2), "k2"),
                     (dict(seed_ratio=0.0), "seed_ratio"), (dict(refine_iterations=-1), "refine_iterations")):
        with pytest.raises(ValueError, match=msg):
            sc2(X, X, SC2Params(**bad))


@pytest.mark.parametrize("K", [3, 4, 7])
def test_smallest_determined_inputs_are_exact(K):
    """Fewer correspondences than k1, k2 and 1 / seed_ratio: the sets shrink to K, one seed."""
    rng = np.random.default_rng(K)
    T = random_transform(rng)
    X = rng.uniform(-1, 1, (K, 3))
    np.testing.assert_allclose(sc2(X, apply(T, X)), T, atol=1e-12)
