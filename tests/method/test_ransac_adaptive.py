"""Adaptive termination of the torch RANSAC (matching.ransac_confidence): the bound against hand-worked
values, confidence 1 as the fixed run, early stops on clean data, the cap on hard data."""
import math
from pathlib import Path

import numpy as np
import pytest

from rgm_scene import estimators
from rgm_scene.config import Config, ConfigError, MatchingConfig, from_dict
from rgm_scene.estimators import FIRST_BATCH, adaptive_hypotheses, ransac
from rgm_scene.synthetic import correspondence_problem, transform_errors


def test_bound_matches_hand_worked_values():
    # log(1 - 0.99) / log(1 - 0.5^3) = ln 0.01 / ln 0.875 = 34.4875...
    assert adaptive_hypotheses(50, 100, 0.99) == pytest.approx(math.log(0.01) / math.log(0.875), rel=1e-12)
    assert adaptive_hypotheses(50, 100, 0.99) == pytest.approx(34.4875, abs=1e-4)
    # 10% inliers, 0.999: ln 0.001 / ln(1 - 1e-3) = 6904.3
    assert adaptive_hypotheses(10, 100, 0.999) == pytest.approx(6904.3, abs=0.1)
    assert adaptive_hypotheses(100, 100, 0.999) == 0.0
    assert adaptive_hypotheses(0, 100, 0.999) == math.inf
    assert adaptive_hypotheses(-1, 100, 0.999) == math.inf      # only degenerate samples so far
    assert adaptive_hypotheses(50, 100, 1.0) == math.inf        # off


@pytest.fixture
def scored(monkeypatch):
    """The sizes of the hypothesis batches the torch RANSAC scores (one entry per batch)."""
    sizes = []
    real = estimators._kabsch_samples

    def counting(xs, ys):
        sizes.append(xs.shape[0])
        return real(xs, ys)

    monkeypatch.setattr(estimators, "_kabsch_samples", counting)
    return sizes


def test_confidence_one_scores_every_hypothesis_in_todays_chunks(scored):
    X, Y, _ = correspondence_problem(400, 0.8, 21)
    fixed = ransac(X, Y, max_iteration=5000, seed=3)
    chunks = list(scored)
    scored.clear()
    off = ransac(X, Y, max_iteration=5000, seed=3, torch_confidence=1.0)
    np.testing.assert_array_equal(off, fixed)
    assert scored == chunks and sum(chunks) == 5000
    # 400 correspondences: chunk = min(8192, 2^23 / 400) capped at max_iteration, one batch each
    assert chunks == [5000]


def test_clean_data_stops_after_the_first_batch(scored):
    # 90% inliers: the bound at 0.999 is ln(0.001) / ln(1 - 0.9^3) ~ 5.3 hypotheses
    X, Y, T = correspondence_problem(300, 0.1, 22)
    adaptive = ransac(X, Y, max_iteration=50000, seed=5, torch_confidence=0.999)
    assert scored == [FIRST_BATCH]
    rre, rte = transform_errors(adaptive, T)
    assert rre < 1.0 and rte < 0.02
    # the refit converges to the fixed run's inlier set, hence its transform
    np.testing.assert_allclose(adaptive, ransac(X, Y, max_iteration=50000, seed=5), atol=1e-9)


def test_batches_double_and_stop_at_the_bound(scored):
    # 20% inliers: the bound at 0.999 is ln(0.001) / ln(1 - 0.2^3) ~ 860 at the true ratio (more
    # while the best count is below it): batches of 256, 512, 1024, then a stop well before 50k
    X, Y, T = correspondence_problem(500, 0.8, 23)
    T_est = ransac(X, Y, max_iteration=50000, seed=1, torch_confidence=0.999)
    assert len(scored) >= 3 and scored[0] == FIRST_BATCH
    assert all(b == 2 * a for a, b in zip(scored, scored[1:]))
    assert sum(scored) < 50000
    rre, rte = transform_errors(T_est, T)
    assert rre < 1.0 and rte < 0.02
    inl = int(np.count_nonzero(np.linalg.norm(X @ T_est[:3, :3].T + T_est[:3, 3] - Y, axis=1) < 0.05))
    # the best minimal hypothesis has at most the refit's inliers, so its bound is at least this one
    assert sum(scored) >= adaptive_hypotheses(inl, 500, 0.999)


def test_hard_data_runs_to_the_cap_with_the_fixed_hypotheses(scored):
    # 5% inliers: the bound (~55k at 0.999) is above the 3000 cap, so every hypothesis is scored,
    # the same ones as the fixed run, which finds the same winner
    X, Y, _ = correspondence_problem(200, 0.95, 24)
    adaptive = ransac(X, Y, max_iteration=3000, seed=2, torch_confidence=0.999)
    assert sum(scored) == 3000
    np.testing.assert_allclose(adaptive, ransac(X, Y, max_iteration=3000, seed=2), atol=1e-9)


def test_config_key_default_validation_and_old_configs():
    assert MatchingConfig().ransac_confidence == 1.0
    with pytest.raises(ConfigError, match="ransac_confidence"):
        Config(matching=MatchingConfig(ransac_confidence=0.0)).validate()
    with pytest.raises(ConfigError, match="ransac_confidence"):
        Config(matching=MatchingConfig(ransac_confidence=1.5)).validate()
    with pytest.raises(ValueError, match="torch_confidence"):
        ransac(*correspondence_problem(10, 0.0, 1)[:2], torch_confidence=0.0)
    # a stored config written before the key existed loads with the fixed run
    assert from_dict(Config, {"matching": {"ransac_max_iteration": 100}}).matching.ransac_confidence == 1.0


def test_legacy_checkpoint_loads_with_fixed_iterations():
    from rgm_scene.checkpoint import load_model

    path = Path(__file__).resolve().parents[1] / "data" / "legacy_synthmatch_v1.pt"
    _, cfg, _, _ = load_model(path, "cpu")
    assert cfg.matching.ransac_confidence == 1.0
