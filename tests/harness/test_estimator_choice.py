"""matching.estimator / --estimator: sc2 rows and files apart from RANSAC's, one inference cache
for both, the RANSAC identity and outputs as before, the Python API, and one-line errors."""
import dataclasses
import json

import numpy as np
import pytest

from harness_utils import QUIET, SPLIT, pair_rows
from rgm_scene.cli import benchmark_main, register_main
from rgm_scene.config import Config, ConfigError, from_dict, to_dict, upgrade_legacy
from rgm_scene.data.threedmatch import load_benchmark
from rgm_scene.benchmark import BenchmarkRequest, cache_path, run_benchmark
from rgm_scene.benchmark.run import cache_identity, run_identity
from rgm_scene.pipeline import Correspondences, PairOutput, estimate, match
from rgm_scene.sc2 import sc2



def test_sc2_rows_share_the_cache_and_leave_ransac_outputs_alone(setup, tmp_path):
    root, ckpt, cfg = setup
    kw = dict(checkpoint=ckpt, cfg=cfg, tau=0.0, max_pairs=2, **QUIET)
    plain = run_benchmark(BenchmarkRequest(SPLIT, root, tmp_path, **kw))
    before = {n: (tmp_path / n).read_bytes() for n in ("results.json", "results.csv", "results.md")}
    other = run_benchmark(BenchmarkRequest(SPLIT, root, tmp_path, estimator="sc2", **kw))
    assert plain["stats"]["network_calls"] > 0 and other["stats"]["network_calls"] == 0
    assert plain["method"] == "rgm" and "estimator" not in plain
    assert other["method"] == "rgm-sc2" and other["estimator"]["method"] == "sc2"
    assert other["estimator"]["k1"] == cfg.matching.sc2.k1
    assert {n: (tmp_path / n).read_bytes() for n in before} == before
    assert json.loads((tmp_path / "rgm-sc2" / "results.json").read_text())["method"] == "rgm-sc2"
    assert "RGM-SC2" in (tmp_path / "rgm-sc2" / "results.md").read_text()
    assert "sc2" in other["timing_s_per_pair"] and "ransac" not in other["timing_s_per_pair"]
    rows = pair_rows(tmp_path)
    by = {m: {(r.i, r.j, r.num_corr): r for r in rows if r.method == m} for m in ("rgm", "rgm-sc2")}
    assert len(by["rgm"]) == len(by["rgm-sc2"]) == 4 and len(rows) == 8
    # the same correspondences; the sc2 transform is sc2() of the cached pair's top-k matches
    rec = load_benchmark(root, SPLIT)[0]
    pair, _ = PairOutput.from_npz(cache_path(tmp_path, rec))
    k = cfg.matching.num_corr[0]
    corr = match(pair, cfg.matching, tau=0.0).top(k)
    r, s = by["rgm"][(rec.i, rec.j, k)], by["rgm-sc2"][(rec.i, rec.j, k)]
    assert s.IR == r.IR and s.n_corr == r.n_corr
    np.testing.assert_allclose(np.reshape(s.transform, (4, 4)), sc2(corr.src, corr.tgt, cfg.matching.sc2_params()),
                               atol=1e-12)
    # a rerun with the same estimator reuses its rows
    again = run_benchmark(BenchmarkRequest(SPLIT, root, tmp_path, method="rgm-sc2", **kw))
    assert again["stats"]["pairs_registered"] == 0 and again["stats"]["rows_from_jsonl"] == 4


def test_ransac_identity_and_cache_do_not_depend_on_the_sc2_settings(setup):
    _, _, cfg = setup
    changed = dataclasses.replace(cfg, matching=dataclasses.replace(
        cfg.matching, estimator="sc2", sc2=dataclasses.replace(cfg.matching.sc2, k1=40)))
    assert run_identity("rgm", cfg, "x") == run_identity("rgm", changed, "x")
    assert "estimator" not in json.dumps(run_identity("rgm", cfg, "x"))
    assert cache_identity("x", cfg) == cache_identity("x", changed)
    assert run_identity("rgm-sc2", cfg, "x") != run_identity("rgm-sc2", changed, "x")
    assert run_identity("rgm-sc2", cfg, "x") != run_identity("rgm", cfg, "x")


def test_fpfh_sc2_rows(setup, tmp_path):
    root, _, cfg = setup
    res = run_benchmark(BenchmarkRequest(SPLIT, root, tmp_path, method="fpfh", estimator="sc2", cfg=cfg, max_pairs=1, **QUIET))
    assert res["method"] == "fpfh-sc2" and (tmp_path / "fpfh-sc2" / "results.json").is_file()
    (row,) = pair_rows(tmp_path)
    assert row.method == "fpfh-sc2" and "fpfh_sc2" in row.seconds and row.transform is not None


def test_cli_flags_and_errors(setup, tmp_path, capsys):
    root, ckpt, cfg = setup
    out = tmp_path / "b"
    benchmark_main(["--split", SPLIT, "--data-root", str(root), "--checkpoint", str(ckpt), "--out", str(out),
                    "--max-pairs", "1", "--tau", "0.0", "--estimator", "sc2", "--device", "cpu", "--no-progress"])
    assert "RGM-SC2" in capsys.readouterr().out and (out / "rgm-sc2" / "results.json").is_file()
    with pytest.raises(SystemExit) as stop:
        benchmark_main(["--split", SPLIT, "--data-root", str(root), "--out", str(out), "--estimator", "magsac"])
    assert stop.value.code == 2 and "--estimator" in capsys.readouterr().err
    with pytest.raises(ValueError, match="names the estimator sc2"):
        run_benchmark(BenchmarkRequest(SPLIT, root, tmp_path / "c", method="rgm-sc2", estimator="ransac", checkpoint=ckpt,
                                       cfg=cfg, **QUIET))
    assert not (tmp_path / "c").exists()      # refused before any work
    src, tgt = (root / "synth-test-000" / f"cloud_bin_{k}.npy" for k in (1, 0))
    register_main([str(src), str(tgt), "--checkpoint", str(ckpt), "--out", str(tmp_path / "r"), "--tau", "0.0",
                   "--device", "cpu", "--estimator", "sc2", "--no-refine"])
    summary = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert summary["estimator"] == "sc2" and "SC2-PCR only" in capsys.readouterr().out


def test_config_key_and_python_api():
    assert Config().matching.estimator == "ransac"
    stored = to_dict(Config())
    del stored["matching"]["estimator"], stored["matching"]["sc2"]      # a checkpoint from before the key
    assert from_dict(Config, upgrade_legacy(stored)).validate().matching.estimator == "ransac"
    with pytest.raises(ConfigError, match="matching.estimator"):
        from_dict(Config, {"matching": {"estimator": "magsac"}}).validate()
    with pytest.raises(ConfigError, match="k1"):
        from_dict(Config, {"matching": {"sc2": {"k1": 5}}}).validate()
    m = Config().matching
    rng = np.random.default_rng(0)
    X = rng.uniform(-1, 1, (100, 3)).astype(np.float32)
    T = np.eye(4)
    T[:3, 3] = [0.3, -0.1, 0.2]
    corr = Correspondences(X, X + T[:3, 3].astype(np.float32), np.ones(100), np.arange(100), np.arange(100))
    np.testing.assert_allclose(estimate(corr, m, 0, estimator="sc2"), T, atol=1e-6)
    assert estimate(corr.top(2), m, 0, estimator="sc2") is None
    with pytest.raises(ValueError, match="unknown estimator"):
        estimate(corr, m, 0, estimator="magsac")


def test_soft_top_k_script(setup, tmp_path, capsys):
    from benchmark_scripts import load_script

    mod = load_script("sc2_soft_topk")
    C = np.array([[0.1, 0.0, 0.5], [0.5, 0.2, 0.0]], np.float32)
    pair = PairOutput(C=C, src_nodes=np.arange(6, dtype=np.float32).reshape(2, 3),
                      tgt_nodes=np.arange(9, dtype=np.float32).reshape(3, 3))
    src, tgt = mod.soft_top_k(pair, 4)      # 0.5 (0, 2), 0.5 (1, 0), 0.2 (1, 1), 0.1 (0, 0); no zeros
    np.testing.assert_array_equal(src, pair.src_nodes[[0, 1, 1, 0]])
    np.testing.assert_array_equal(tgt, pair.tgt_nodes[[2, 0, 1, 0]])
    assert len(mod.soft_top_k(pair, 10)[0]) == 4
    root, ckpt, _ = setup
    assert mod.main(["--split", SPLIT, "--data-root", str(root), "--checkpoint", str(ckpt), "--out",
                     str(tmp_path), "--num-corr", "50", "--max-pairs", "2", "--device", "cpu",
                     "--json", str(tmp_path / "s.json")]) == 0
    arms = json.loads((tmp_path / "s.json").read_text())["arms"]
    assert [(x["arm"], x["k"]) for x in arms] == [("hard", 50), ("soft", 50)]
    assert all(0.0 <= x["RR"] <= 1.0 for x in arms)
