"""rgm-benchmark --rotate: the turned problem on a tiny hand-made 3DMatch-layout root.

The official criterion must be the original's for every estimate error (checked against a
brute-force correspondence RMSE and a direct evaluation of the gt.info quadratic form from the
points), the rotations uniform over SO(3) and the same for a pair in every run, and a cache of
one orientation never reused for another.
"""
import json

import numpy as np
import pytest
from scipy import stats
from scipy.spatial.transform import Rotation

from harness_utils import RADIUS, gt_correspondences as _gt_correspondences, make_3dmatch_root as make_root
from rgm_scene.cli import benchmark_main
from rgm_scene.data.threedmatch import load_benchmark
from rgm_scene.geometry import apply_transform, inverse_transform, rotation_angle
from rgm_scene.benchmark import BenchmarkRequest, load_pair, run_benchmark
from rgm_scene.metrics import correspondence_rmse, official_rmse
from rgm_scene.rotation import pair_rotation, rotated_records, target_motions


def _error(rng, deg, metres):
    """A rigid error E (4, 4) in the source frame: rotation up to ``deg`` about a random axis."""
    E = np.eye(4)
    E[:3, :3] = Rotation.from_rotvec(np.radians(deg) * rng.uniform(0, 1) * Rotation.random(random_state=rng).apply(
        [1.0, 0.0, 0.0])).as_matrix()
    E[:3, 3] = rng.normal(0, metres, 3)
    return E


def test_turned_problem_keeps_the_official_criterion(tmp_path):
    make_root(tmp_path)
    records = load_benchmark(tmp_path, "3DMatch")
    motions = target_motions(7, tmp_path, records)
    turned = rotated_records(records, motions)
    rng = np.random.default_rng(0)
    for rec, rot in zip(records, turned):
        M = motions[(rec.scene, rec.i, rec.j)]
        src, tgt = load_pair(tmp_path, rec)
        src2, tgt2 = load_pair(tmp_path, rot, motions)
        assert np.array_equal(src, src2) and np.allclose(rot.information, rec.information)
        # the target really turned, by a large angle, about its own centroid
        assert np.degrees(rotation_angle(M[:3, :3])) > 10
        np.testing.assert_allclose(tgt2.mean(0), tgt.mean(0), atol=1e-5)
        # T_gt' maps the source onto the turned target: the same ground-truth correspondences
        s1, t1 = _gt_correspondences(src, tgt, rec.transform)
        s2, t2 = _gt_correspondences(src2, tgt2, rot.transform)
        assert len(s1) > 100 and np.array_equal(s1, s2) and np.array_equal(t1, t2)
        # and the unturned ground truth does not: the negative control of every check below
        assert len(_gt_correspondences(src2, tgt2, rec.transform)[0]) < len(s1) // 2
        x = src[s1].astype(np.float64)
        for deg, metres in ((0, 0.05), (3, 0.02), (10, 0.1), (30, 0.3)):
            E = _error(rng, deg, metres)
            T_est, T_est2 = rec.transform @ E, M @ rec.transform @ E    # the same alignment, both problems
            off, off2 = official_rmse(T_est, rec.transform, rec.information), official_rmse(
                T_est2, rot.transform, rot.information)
            assert off2 == pytest.approx(off, rel=1e-9, abs=1e-12)
            bf = correspondence_rmse(src, tgt, T_est, rec.transform, RADIUS)
            bf2 = correspondence_rmse(src2, tgt2, T_est2, rot.transform, RADIUS)
            assert bf2 == pytest.approx(bf, rel=1e-5, abs=1e-6)
            # the official RMSE is the gt.info quadratic form of the correspondences: sqrt(mean
            # ||t + q_xyz x p||^2) with dT = inv(T_gt') T_est' in the source frame
            dT = inverse_transform(rot.transform) @ T_est2
            q = Rotation.from_matrix(dT[:3, :3]).as_quat()
            q = -q if q[3] < 0 else q
            direct = np.sqrt(np.mean(np.sum((dT[:3, 3] + np.cross(q[:3], x)) ** 2, axis=1)))
            assert off2 == pytest.approx(direct, rel=1e-6)
            if deg == 0:
                # a pure translation: the official RMSE is the RMSE of the source points' error
                # itself, and the nearest-neighbour RMSE differs by the sampling gaps only
                point = np.sqrt(np.mean(np.sum((apply_transform(x, T_est2) - apply_transform(x, rot.transform)) ** 2, 1)))
                assert off2 == pytest.approx(point, rel=1e-9)
                assert bf2 == pytest.approx(off2, abs=0.005)
            # the unturned ground truth would judge the turned estimate a failure
            assert official_rmse(T_est2, rec.transform, rec.information) > 0.2


def test_rotations_uniform_over_so3_and_fixed_per_pair():
    R = np.stack([pair_rotation(0, "s", 0, j) for j in range(3000)])
    assert np.allclose(np.einsum("kij,kil->kjl", R, R), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(R), 1.0)
    # Haar measure: E[R] = 0, and the angle has CDF (theta - sin theta) / pi
    assert np.abs(R.mean(0)).max() < 0.05
    angles = np.array([rotation_angle(r) for r in R])
    assert stats.kstest(angles, lambda t: (t - np.sin(t)) / np.pi).pvalue > 1e-3
    assert np.array_equal(pair_rotation(0, "s", 0, 5), R[5])               # the same in every run
    assert not np.allclose(pair_rotation(1, "s", 0, 5), R[5])               # the seed matters
    assert not np.allclose(pair_rotation(0, "t", 0, 5), R[5])               # and the pair
    with pytest.raises(ValueError, match="rotate"):
        pair_rotation(-1, "s", 0, 1)


def test_heading_rotations_turn_about_y_uniformly_and_fixed_per_pair():
    R = np.stack([pair_rotation(0, "s", 0, j, "heading") for j in range(2000)])
    assert np.allclose(np.einsum("kij,kil->kjl", R, R), np.eye(3), atol=1e-12)
    assert np.allclose(R[:, :, 1], [0.0, 1.0, 0.0]) and np.allclose(R[:, 1, :], [0.0, 1.0, 0.0])   # y stays put
    heading = np.mod(np.arctan2(R[:, 0, 2], R[:, 0, 0]), 2 * np.pi)   # R = Ry(a): R[0, 2] = sin a, R[0, 0] = cos a
    assert stats.kstest(heading, stats.uniform(0, 2 * np.pi).cdf).pvalue > 1e-3
    assert np.array_equal(pair_rotation(0, "s", 0, 5, "heading"), R[5])
    assert not np.allclose(pair_rotation(1, "s", 0, 5, "heading"), R[5])
    assert not np.allclose(pair_rotation(0, "s", 0, 5), R[5])               # not the SO(3) draw
    for bad in ("yaw", None):
        with pytest.raises(ValueError, match="rotate_about"):
            pair_rotation(0, "s", 0, 1, bad)


def test_heading_motion_keeps_the_target_heights_and_the_criterion(tmp_path):
    make_root(tmp_path)
    records = load_benchmark(tmp_path, "3DMatch")
    motions = target_motions(7, tmp_path, records, about="heading")
    for rec, rot in zip(records, rotated_records(records, motions)):
        M = motions[(rec.scene, rec.i, rec.j)]
        src, tgt = load_pair(tmp_path, rec)
        tgt2 = load_pair(tmp_path, rot, motions)[1]
        np.testing.assert_allclose(tgt2[:, 1], tgt[:, 1], atol=1e-5)   # about y: heights kept
        assert np.abs(tgt2 - tgt).max() > 0.1                         # and yet turned
        s1, t1 = _gt_correspondences(src, tgt, rec.transform)
        s2, t2 = _gt_correspondences(src, tgt2, rot.transform)
        assert len(s1) > 100 and np.array_equal(s1, s2) and np.array_equal(t1, t2)
        E = _error(np.random.default_rng(rec.j), 3.0, 0.05)
        assert official_rmse(M @ rec.transform @ E, rot.transform, rot.information) == pytest.approx(
            official_rmse(rec.transform @ E, rec.transform, rec.information), abs=1e-9)


@pytest.fixture(scope="module")
def tiny(tiny_setup):
    return tiny_setup


def test_rotated_benchmark_run_and_cache_identity(tiny, tmp_path):
    _, ckpt, cfg = tiny
    root = tmp_path / "root"
    make_root(root)

    def run(out, rotate, **kw):
        return run_benchmark(BenchmarkRequest("3DMatch", root, out, checkpoint=ckpt, cfg=cfg, progress=False,
                                              log=lambda *_: None, rotate=rotate, **kw))

    plain = run(tmp_path / "a", None)
    assert plain["rotate"] is None and "rotate" not in plain["identity"]
    turned = run(tmp_path / "b", 3)
    assert turned["rotate"] == 3 and turned["identity"]["rotate"] == 3
    assert json.loads((tmp_path / "b" / "cache" / "identity.json").read_text())["rotate"] == 3
    # its ground truth is written beside its estimates, and is the turned one
    gt = load_benchmark(tmp_path / "b" / "rotated_benchmark", "3DMatch")
    expect = rotated_records(load_benchmark(root, "3DMatch"), target_motions(3, root, load_benchmark(root, "3DMatch")))
    assert [np.allclose(a.transform, b.transform, atol=1e-9) for a, b in zip(gt, expect)] == [True] * len(expect)
    # the rerun of the same rotation reuses its cache; another orientation in that folder is refused
    again = run(tmp_path / "b", 3)
    assert again["stats"]["network_calls"] == 0 and again["per_num_corr"] == turned["per_num_corr"]
    # (the message names the differing key; tmp_path's own name holds "rotate", so match the phrase)
    for out, rotate in ((tmp_path / "a", 3), (tmp_path / "b", None), (tmp_path / "b", 4)):
        with pytest.raises(ValueError, match="a different rotate;"):
            run(out, rotate)
    with pytest.raises(ValueError, match="a different rotate_about;"):   # the same seed, a heading turn
        run(tmp_path / "b", 3, rotate_about="heading")
    # FPFH rows (no cache): a rotated run's rows are its own, never the unrotated ones
    f1 = run(tmp_path / "f", None, method="fpfh")
    f2 = run(tmp_path / "f", 3, method="fpfh")
    assert f2["stats"]["rows_from_jsonl"] == 0 and f2["stats"]["pairs_registered"] == f1["n_pairs_all"]
    # a heading turn of the same seed is another problem: its own identity, its own rows
    f3 = run(tmp_path / "f", 3, method="fpfh", rotate_about="heading")
    assert f3["stats"]["rows_from_jsonl"] == 0 and f3["rotate_about"] == "heading"
    assert f3["identity"]["rotate_about"] == "heading" and "rotate_about" not in f2["identity"]
    with pytest.raises(ValueError, match="rotate_about"):
        run(tmp_path / "g", None, method="fpfh", rotate_about="heading")


def test_cli_rotate_flag(tiny, tmp_path, capsys):
    _, ckpt, _ = tiny
    root = tmp_path / "root"
    make_root(root)
    with pytest.raises(SystemExit) as exc:
        benchmark_main(["--split", "3DMatch", "--data-root", str(root), "--out", str(tmp_path / "o"),
                        "--checkpoint", str(ckpt), "--rotate", "-1"])
    assert exc.value.code == 2 and "--rotate" in capsys.readouterr().err
    benchmark_main(["--split", "3DMatch", "--data-root", str(root), "--out", str(tmp_path / "o"), "--method",
                    "fpfh", "--rotate", "5", "--no-progress", "-q"])
    out = capsys.readouterr().out
    assert "--rotate 5" in out and json.loads((tmp_path / "o" / "results.json").read_text())["rotate"] == 5
    with pytest.raises(SystemExit) as exc:
        benchmark_main(["--split", "3DMatch", "--data-root", str(root), "--out", str(tmp_path / "h"),
                        "--method", "fpfh", "--rotate-about", "heading"])
    assert exc.value.code == 2 and "--rotate-about: only with --rotate" in capsys.readouterr().err
    assert not (tmp_path / "h").exists()
    benchmark_main(["--split", "3DMatch", "--data-root", str(root), "--out", str(tmp_path / "h"), "--method",
                    "fpfh", "--rotate", "5", "--rotate-about", "heading", "--no-progress", "-q"])
    assert "--rotate 5 --rotate-about heading" in capsys.readouterr().out
