"""matching.rotation_hypotheses: the rotation groups (against a dense sample of SO(3) and their
group laws) and pass 1's choice among them in pipeline.infer (a hand-made network that matches
only roughly aligned orientations), plus the shipped checkpoint on a real pair turned far."""
import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from rgm_scene import pipeline
from rgm_scene.benchmark.run import cache_identity, run_identity
from rgm_scene.config import Config, ConfigError
from rgm_scene.geometry import about_point, apply_transform, rotation_angle, rotation_error_deg
from rgm_scene.pipeline import PairOutput, infer
from rgm_scene.rotation_groups import GROUP_ORDERS, covering_radius_deg, rotation_group

N = 30
RNG = np.random.default_rng(1)
SRC = RNG.uniform(-1.0, 1.0, (N, 3)).astype(np.float32)
T_FAR = np.eye(4)
T_FAR[:3, :3] = Rotation.from_rotvec(np.deg2rad(150) * np.array([0.6, -0.64, 0.48])).as_matrix()
T_FAR[:3, 3] = [0.5, 0.1, -0.3]
CAPTURE_DEG = 65.0   # the hand-made network matches src right within this angle of the truth


@pytest.mark.parametrize("order", GROUP_ORDERS)
def test_groups_are_closed_rotation_groups_identity_first(order):
    g = rotation_group(order)
    assert g.shape == (order, 3, 3) and np.array_equal(g[0], np.eye(3))
    assert np.allclose(np.einsum("kji,kjl->kil", g, g), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(g), 1.0)
    # closed under products, no element twice
    flat = g.reshape(order, 9)
    for a in g:
        prods = np.einsum("ij,kjl->kil", a, g).reshape(order, 9)
        d = np.abs(prods[:, None, :] - flat[None, :, :]).max(-1)
        assert (d.min(1) < 1e-9).all()
    assert (np.abs(flat[:, None] - flat[None]).max(-1) + np.eye(order) * 9 > 1e-6).all()


def test_covering_radii_shrink_with_the_order():
    # the octahedral and icosahedral groups' covering radii are 62.8 and 44.5 deg: a sample's
    # largest distance comes close from below
    samples = Rotation.random(20000, random_state=0).as_matrix()
    radii = {k: covering_radius_deg(rotation_group(k), samples) for k in GROUP_ORDERS}
    assert radii[1] > 170 and 80 < radii[12] < 98.5 and 58 < radii[24] < 62.9 and 41 < radii[60] < 44.6


def test_unknown_order_is_refused():
    with pytest.raises(ValueError, match="order 7"):
        rotation_group(7)
    cfg = Config()
    bad = dataclasses.replace(cfg, matching=dataclasses.replace(cfg.matching, rotation_hypotheses=8))
    with pytest.raises(ConfigError, match="matching.rotation_hypotheses"):
        bad.validate()


def _cfg(order, iterations=2):
    cfg = Config()
    return dataclasses.replace(cfg, matching=dataclasses.replace(
        cfg.matching, ransac_max_iteration=2000, test_time_iterations=iterations, rotation_hypotheses=order))


class _Model:
    def eval(self):
        return self


@pytest.fixture
def network(monkeypatch):
    """Replace the network: every node matched to its true partner when the src it is given lies
    within CAPTURE_DEG of tgt's orientation, else each to a wrong one; records every src given."""
    seen = []

    def fake(model, src, tgt, cfg, device, batch=None, tgt_side=None):
        seen.append(np.asarray(src, np.float64).copy())
        # the rotation that takes the given src onto tgt (the nodes correspond one to one here)
        R = Rotation.align_vectors(tgt - tgt.mean(0), src - src.mean(0))[0].as_matrix()
        right = np.degrees(rotation_angle(R)) < CAPTURE_DEG
        C = np.zeros((N, N), np.float32)
        C[np.arange(N), np.arange(N) if right else np.roll(np.arange(N), 7)] = 0.9
        return PairOutput(C=C, src_nodes=np.asarray(src, np.float32), tgt_nodes=np.asarray(tgt, np.float32),
                          t_network=0.01, tgt_side=("t", "t"))
    monkeypatch.setattr(pipeline, "network_pass", fake)
    return seen


def test_far_turned_pair_needs_the_search(network):
    tgt = apply_transform(SRC, T_FAR).astype(np.float32)
    plain = infer(_Model(), SRC, tgt, _cfg(1, iterations=1), "cpu")
    assert not np.array_equal(plain.C.argmax(1), np.arange(N))   # src as given: matched wrong
    network.clear()
    out = infer(_Model(), SRC, tgt, _cfg(24), "cpu")
    # 24 hypotheses about src's centroid, the identity first, then pass 2 from each of the 8 best
    # and from the identity (one of them or a ninth)
    centre = SRC.astype(np.float64).mean(0)
    for h, R in enumerate(rotation_group(24)):
        assert np.allclose(network[h], apply_transform(SRC, about_point(R, centre)), atol=1e-5)
    assert len(network) in (24 + 8, 24 + 9) and out.passes == 2
    assert rotation_error_deg(out.estimate.transform[:3, :3], T_FAR[:3, :3]) < 1e-3
    assert np.allclose(out.src_nodes, SRC, atol=1e-4)          # nodes back in the original frame
    # the kept pass ran on an estimate or a hypothesis within the capture angle
    assert np.degrees(rotation_angle(T_FAR[:3, :3] @ out.T_init[:3, :3].T)) < CAPTURE_DEG


def _decoy_network(monkeypatch, T_true, n_near, n_decoy, n_right=N):
    """A hand-made network on tgt = [src under T_true (N nodes), a wrong rigid copy of src's first
    n_decoy nodes]: within 10 deg of the truth it matches n_right nodes right, within CAPTURE_DEG
    n_near, and from the 24-element group's hypothesis farthest from the truth it matches n_decoy
    nodes to the copy. Returns tgt."""
    W = np.eye(4)
    W[:3, :3] = Rotation.from_rotvec([0.0, 0.0, np.pi]).as_matrix() @ T_true[:3, :3]
    tgt = np.concatenate([apply_transform(SRC, T_true), apply_transform(SRC[:n_decoy], W)]).astype(np.float32)
    # about src's centroid or not, a hypothesis's rotation part is R: its angle to the truth's
    angles = [np.degrees(rotation_angle(T_true[:3, :3] @ R.T)) for R in rotation_group(24)]
    decoy_deg = max(angles) - 1e-6

    def fake(model, src, tgt, cfg, device, batch=None, tgt_side=None):
        R = Rotation.align_vectors(tgt[:N] - tgt[:N].mean(0), src - src.mean(0))[0].as_matrix()
        ang = np.degrees(rotation_angle(R))
        C = np.zeros((N, N + n_decoy), np.float32)
        if ang < 10:
            C[np.arange(n_right), np.arange(n_right)] = 0.9
        elif ang < CAPTURE_DEG:
            C[np.arange(n_near), np.arange(n_near)] = 0.9
        elif ang > decoy_deg:
            C[np.arange(n_decoy), N + np.arange(n_decoy)] = 0.9
        return PairOutput(C=C, src_nodes=np.asarray(src, np.float32), tgt_nodes=np.asarray(tgt, np.float32),
                          t_network=0.01, tgt_side=("t", "t"))
    monkeypatch.setattr(pipeline, "network_pass", fake)
    return tgt


def _with(cfg, **kw):
    return dataclasses.replace(cfg, matching=dataclasses.replace(cfg.matching, **kw))


def test_the_beam_follows_more_than_the_top_hypothesis(monkeypatch):
    """The decoy matches 12 nodes, hypotheses near the truth only 8, a pass from the right pose all
    30. Pass 1 alone prefers the decoy; a beam of 2 also follows the runner-up, whose pass 2 scores
    30 and stands."""
    tgt = _decoy_network(monkeypatch, T_FAR, n_near=8, n_decoy=12)
    errors = {}
    for beam in (1, 2):
        out = infer(_Model(), SRC, tgt, _with(_cfg(24), rotation_beam=beam), "cpu")
        errors[beam] = rotation_error_deg(out.estimate.transform[:3, :3], T_FAR[:3, :3])
    assert errors[1] > 90 and errors[2] < 1e-3, errors


def test_the_margin_keeps_src_as_given_unless_clearly_beaten(monkeypatch):
    """An aligned pair whose identity matches 20 nodes right and a decoy 25: at margin 1 the decoy
    wins, at 1.5 (25 < 30) the identity stands; a decoy of 40 beats the margin too."""
    T = np.eye(4)
    T[:3, 3] = [0.2, 0.0, 0.1]
    kept = {}
    for n_decoy, margin in ((25, 1.0), (25, 1.5), (N, 1.5)):
        n_right = 20 if n_decoy == 25 else 12
        tgt = _decoy_network(monkeypatch, T, n_near=n_right, n_decoy=n_decoy, n_right=n_right)
        out = infer(_Model(), SRC, tgt, _with(_cfg(24), rotation_margin=margin), "cpu")
        kept[(n_decoy, margin)] = rotation_error_deg(out.estimate.transform[:3, :3], T[:3, :3]) < 1e-3
    assert kept == {(25, 1.0): False, (25, 1.5): True, (N, 1.5): False}, kept


def test_ties_keep_the_identity(network):
    """An aligned pair: every hypothesis near the identity scores the same; the identity stands."""
    T = np.eye(4)
    T[:3, 3] = [0.2, 0.0, 0.1]
    tgt = apply_transform(SRC, T).astype(np.float32)
    out = infer(_Model(), SRC, tgt, _cfg(60, iterations=1), "cpu")
    assert len(network) == 60 and out.passes == 1
    assert np.allclose(out.T_init, np.eye(4))


def test_one_hypothesis_is_the_plain_pipeline(network):
    tgt = apply_transform(SRC, T_FAR).astype(np.float32)
    out = infer(_Model(), SRC, tgt, _cfg(1, iterations=1), "cpu")
    assert len(network) == 1 and out.estimate is None and out.t_prealign == 0.0
    assert np.array_equal(network[0], SRC)


def test_identities_name_the_search_only_when_it_runs():
    off, on = Config(), _cfg(24)
    assert "rotation_hypotheses" not in cache_identity("x", off)
    assert "rotation_hypotheses" not in str(run_identity("rgm", off, "x"))
    assert cache_identity("x", on)["rotation_hypotheses"] == 24
    assert run_identity("rgm", on, "x") != run_identity("rgm", dataclasses.replace(
        on, matching=dataclasses.replace(on.matching, rotation_hypotheses=1)), "x")


def test_shipped_checkpoint_registers_a_real_pair_turned_far(real_pair):
    """The shipped model (15 deg augmentation) on a real pair with src turned 150 deg: lost without
    the search, found with the octahedral group's 24 hypotheses."""
    from rgm_scene.checkpoint import load_model
    from rgm_scene.paths import default_checkpoint

    src, tgt, T_gt = real_pair
    model, cfg, dev, _ = load_model(default_checkpoint(), "cpu")
    turn = about_point(T_FAR[:3, :3], src.astype(np.float64).mean(0))
    src_turned = apply_transform(src, turn).astype(np.float32)
    truth = T_gt @ np.linalg.inv(turn)
    errors = {}
    for order in (1, 24):
        c = dataclasses.replace(cfg, matching=dataclasses.replace(
            cfg.matching, rotation_hypotheses=order, ransac_max_iteration=5000))
        reg = pipeline.register(model, src_turned, tgt, c, dev, refine="none")
        errors[order] = rotation_error_deg(reg.transform[:3, :3], truth[:3, :3])
    assert errors[1] > 15 and errors[24] < 5, errors


def test_bad_requests_are_refused_before_work(tmp_path):
    from rgm_scene.benchmark import BenchmarkRequest
    from rgm_scene.cli import benchmark_parser
    from rgm_scene.register import register_files

    with pytest.raises(ValueError, match="rotation_hypotheses must be one of"):
        BenchmarkRequest("Synth3DMatch", tmp_path, tmp_path / "o", rotation_hypotheses=5).validate()
    with pytest.raises(ValueError, match="method fpfh runs no network"):
        BenchmarkRequest("Synth3DMatch", tmp_path, tmp_path / "o", method="fpfh", rotation_hypotheses=24).validate()
    with pytest.raises(SystemExit):
        benchmark_parser().parse_args(["--split", "Synth3DMatch", "--out", "o", "--rotation-hypotheses", "7"])
    with pytest.raises(ValueError, match="--rotation-hypotheses must be one of"):
        register_files("a.npy", "b.npy", "c.pt", tmp_path / "r", rotation_hypotheses=3)
    assert not (tmp_path / "o").exists() and not (tmp_path / "r").exists()


def test_ablation_script_scores_rules_like_infer():
    """benchmarks/ablate_rotation_search.py's offline rules on hand-made records: the identity's
    chain (10, right) against a turn's (14, wrong): margin 1 takes the turn, 1.5 keeps the identity;
    a rejected pass 2 leaves pass 1's score and verdict."""
    from benchmark_scripts import load_script

    mod = load_script("ablate_rotation_search")
    r = {"s1": [8, 14, 3], "ok1": [False, False, False], "s2": [10, 9, None], "ok2": [True, True, None],
         "counted": True}
    assert mod.chain(r, 0) == (10, True) and mod.chain(r, 1) == (14, False)   # pass 2 rejected: 9 < 14
    assert mod.rule_success(r, 1, 1.0) is False and mod.rule_success(r, 1, 1.5) is True
    assert "| 1 | 0.0 | 0.0 | 100.0 | 100.0 | 100.0 |" in mod.table([r])
