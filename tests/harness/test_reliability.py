"""No silent wrong result, no lost data: one test per reproduction of the reliability issue (#10).

Each test runs what the issue ran (on the tiny SynthMatch split) and asserts the correct result or
a one-line error; their numbers in the comments refer to the issue's list.
"""
import dataclasses
import json
import multiprocessing
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch

from harness_utils import QUIET, SPLIT, tiny_config_file
from rgm_scene.checkpoint import CheckpointError, load_checkpoint, load_model, save_checkpoint
from rgm_scene.config import load_config
from rgm_scene.data.gt_files import read_gt_log, write_gt_log
from rgm_scene.data.threedmatch import load_fragment
from rgm_scene.benchmark import BenchmarkRequest, read_rows, run_benchmark
from rgm_scene.outputs import output_lock
from rgm_scene.pipeline import PairOutput, register
from rgm_scene.report import PairRow
from rgm_scene.train import train



def _bench(setup, out, cfg=None, **kw):
    root, ckpt, base = setup
    return run_benchmark(BenchmarkRequest(SPLIT, kw.pop("root", root), out, checkpoint=ckpt, cfg=cfg or base, **QUIET, **kw))


def _with_matching(cfg, **changes):
    return dataclasses.replace(cfg, matching=dataclasses.replace(cfg.matching, **changes))


def _cli(*args, cwd=None):
    return _clis([args], cwd=cwd)[0]


def _clis(calls, cwd=None):
    """Each call's ``python -m rgm_scene.cli ARGS`` as a CompletedProcess, the processes started
    together: most of each one's time is the imports, so two cores run them about twice as fast."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1"}
    procs = [subprocess.Popen([sys.executable, "-m", "rgm_scene.cli", *args], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True, env=env, cwd=cwd) for args in calls]
    done = []
    for args, proc in zip(calls, procs):
        out, err = proc.communicate(timeout=600)
        done.append(subprocess.CompletedProcess(proc.args, proc.returncode, out, err))
    return done


def _one_line_error(proc, code, *words):
    assert proc.returncode == code, (proc.returncode, proc.stderr[-2000:])
    assert "Traceback" not in proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.strip() and "Warning" not in line
             and "warnings.warn" not in line]
    assert len(lines) == 1, proc.stderr
    for w in words:
        assert w in lines[0], lines[0]


# 1. Results reused after a RANSAC setting changes
def test_ransac_change_recomputes_rows(setup, tmp_path):
    root, ckpt, cfg = setup
    one_pass = _with_matching(cfg, test_time_iterations=1)
    first = _bench(setup, tmp_path / "a", one_pass)
    changed = _with_matching(one_pass, ransac_max_iteration=20, ransac_distance=0.02)
    again = _bench(setup, tmp_path / "a", changed)
    fresh = _bench(setup, tmp_path / "b", changed)
    n = first["n_pairs_all"] * len(cfg.matching.num_corr)
    assert again["stats"]["rows_from_jsonl"] == 0 and again["stats"]["pairs_registered"] == n
    assert again["per_num_corr"] == fresh["per_num_corr"]
    assert again["identity"]["matching"]["ransac_distance"] == 0.02
    # with test-time iterations RANSAC also made the cached pre-alignment: that cache is refused
    _bench(setup, tmp_path / "c")
    with pytest.raises(ValueError, match="pre_alignment"):
        _bench(setup, tmp_path / "c", _with_matching(cfg, ransac_distance=0.02))


def test_confidence_rule_change_recomputes_rows(setup, tmp_path, monkeypatch):
    """A row's verdict comes from confidence.RULE: rows written under another rule are stale."""
    from rgm_scene import confidence

    root, ckpt, cfg = setup
    one_pass = _with_matching(cfg, test_time_iterations=1)
    first = _bench(setup, tmp_path / "a", one_pass)
    assert first["identity"]["confidence_rule"] == confidence.RULE
    strict = {**confidence.RULE, "min_inlier_ratio": 1.01}        # no estimate passes it
    monkeypatch.setattr(confidence, "RULE", strict)
    again = _bench(setup, tmp_path / "a", one_pass)
    n = first["n_pairs_all"] * len(cfg.matching.num_corr)
    assert again["stats"]["rows_from_jsonl"] == 0 and again["stats"]["pairs_registered"] == n
    assert again["stats"]["network_calls"] == 0              # the network's cache does not depend on it
    rows = read_rows(tmp_path / "a" / "pairs.jsonl")
    assert len(rows) == n and all(r.confidence == "low" for r in rows.values())


def test_fpfh_rows_follow_their_settings(setup, tmp_path):
    root, _, cfg = setup
    kw = dict(method="fpfh", max_pairs=2, **QUIET)
    run_benchmark(BenchmarkRequest(SPLIT, root, tmp_path, cfg=cfg, **kw))
    res = run_benchmark(BenchmarkRequest(SPLIT, root, tmp_path, cfg=_with_matching(cfg, ransac_max_iteration=50), **kw))
    assert res["stats"]["pairs_registered"] == 2 and res["stats"]["rows_from_jsonl"] == 0
    res = run_benchmark(BenchmarkRequest(SPLIT, root, tmp_path, cfg=_with_matching(cfg, ransac_max_iteration=50), **kw))
    assert res["stats"]["pairs_registered"] == 0 and res["stats"]["rows_from_jsonl"] == 2


# 2. --num-corr 0 or negative; 11. a bad --tau only after inference
@pytest.mark.parametrize("args, word", [(["--num-corr", "0"], "--num-corr"), (["--num-corr=-20"], "--num-corr"),
                                        (["--tau", "1.5"], "--tau"), (["--max-pairs", "0"], "--max-pairs")])
def test_bad_benchmark_arguments_fail_before_work(setup, tmp_path, args, word):
    root, ckpt, _ = setup
    out = tmp_path / "o"
    proc = _cli("benchmark", "--split", SPLIT, "--data-root", str(root), "--checkpoint", str(ckpt),
                "--out", str(out), *args)
    _one_line_error(proc, 2, word)
    assert not out.exists()
    with pytest.raises(ValueError, match="num_corr"):
        run_benchmark(BenchmarkRequest(SPLIT, root, out, checkpoint=ckpt, num_corr=[-20], **QUIET))
    with pytest.raises(ValueError, match="tau"):
        run_benchmark(BenchmarkRequest(SPLIT, root, out, checkpoint=ckpt, tau=1.5, **QUIET))
    assert not out.exists()


# 3. Stale rows after the ground truth changes
def test_changed_ground_truth_recomputes_every_metric(setup, tmp_path):
    root, ckpt, cfg = setup
    data = tmp_path / "data"
    shutil.copytree(root, data)
    first = _bench(setup, tmp_path / "a", root=data)
    log = data / SPLIT / "synth-test-000" / "gt.log"
    entries = read_gt_log(log)
    i, j, n, T = entries[0]
    T = T.copy()
    T[0, 3] += 1.0
    entries[0] = (i, j, n, T)
    write_gt_log(log, entries)
    again = _bench(setup, tmp_path / "a", root=data)
    fresh = _bench(setup, tmp_path / "b", root=data)
    assert again["per_num_corr"] == fresh["per_num_corr"]
    assert again["stats"]["network_calls"] == 0  # the network output does not depend on the gt
    rows = [PairRow.from_json(line) for line in (tmp_path / "a" / "pairs.jsonl").read_text().splitlines()]
    old, new = [[r for r in rows if (r.i, r.j, r.num_corr) == (i, j, cfg.matching.num_corr[0])][k] for k in (0, 1)]
    assert old.identity != new.identity and old.transform == new.transform
    T_est = np.array(new.transform).reshape(4, 4)
    assert new.RTE == pytest.approx(np.linalg.norm(T_est[:3, 3] - T[:3, 3])) and new.RTE != old.RTE
    # only the changed pair's rows were redone
    assert len(rows) == (first["n_pairs_all"] + 1) * len(cfg.matching.num_corr)


# 4. Inputs cast to float32 without a word
def test_far_clouds_are_centred_or_refused(setup, tmp_path):
    root, ckpt, _ = setup
    model, cfg, dev, _ = load_model(ckpt, "cpu")
    src = load_fragment(root / "synth-test-000" / "cloud_bin_1.npy").astype(np.float64)
    tgt = load_fragment(root / "synth-test-000" / "cloud_bin_0.npy").astype(np.float64)
    near = register(model, src, tgt, cfg, dev, tau=0.0)
    # the registration records the Soft2Hard settings it used (num_corr: the config's largest top-k)
    assert (near.tau, near.num_corr) == (0.0, max(cfg.matching.num_corr)) and len(near.correspondences) <= near.num_corr
    off_s, off_t = np.array([1e6, -2e6, 3e5]), np.array([-1e6, 4e5, 1e6])
    far = register(model, src + off_s, tgt + off_t, cfg, dev, tau=0.0)
    A, B = np.eye(4), np.eye(4)
    A[:3, 3], B[:3, 3] = off_t, -off_s
    assert near.transform is not None
    # far-away input gives the near result moved by the offsets: on the clouds' own points the two
    # transforms agree to float64 rounding (a float32 cast would have quantised them to 6 cm)
    moved = (src + off_s) @ far.transform[:3, :3].T + far.transform[:3, 3]
    expect = (A @ near.transform @ B)
    np.testing.assert_allclose(moved, (src + off_s) @ expect[:3, :3].T + expect[:3, 3], atol=1e-4, rtol=0)
    np.testing.assert_allclose(far.correspondences.src - off_s, near.correspondences.src, atol=1e-6)
    path = tmp_path / "far.npy"
    np.save(path, src + 1e6)
    with pytest.raises(ValueError, match="float32"):
        load_fragment(path)
    assert np.allclose(load_fragment(path, dtype=np.float64), src + 1e6)


# 6. rgm-train without --resume overwrites last.pt and appends to the old log
def test_train_refuses_an_earlier_run(setup, tmp_path):
    root, _, _ = setup
    cfg = load_config(tiny_config_file(tmp_path, root, train={"epochs": 1, "max_steps_per_epoch": 1}))
    train(cfg, **QUIET)
    before = (tmp_path / "train" / "last.pt").read_bytes()
    with pytest.raises(ValueError, match="--resume"):
        train(cfg, **QUIET)
    assert (tmp_path / "train" / "last.pt").read_bytes() == before
    train(cfg, overwrite=True, **QUIET)
    assert len((tmp_path / "train" / "train_log.jsonl").read_text().splitlines()) == 1
    proc = _cli("train", "--config", str(tmp_path / "tiny.yaml"))
    _one_line_error(proc, 1, "earlier run")


def _save_many(path, seed, n):
    rng = np.random.default_rng(seed)
    for _ in range(n):
        PairOutput(C=rng.random((30, 40)).astype(np.float32), src_nodes=rng.random((30, 3)).astype(np.float32),
                   tgt_nodes=rng.random((40, 3)).astype(np.float32)).to_npz(path, {"seed": seed})


# 7. Two writers corrupt the cache; a second benchmark on the same --out
def test_concurrent_cache_writers_and_output_lock(setup, tmp_path):
    path = tmp_path / "cache" / "p.npz"
    ctx = multiprocessing.get_context("spawn")
    procs = [ctx.Process(target=_save_many, args=(path, s, 150)) for s in (1, 2)]
    for p in procs:
        p.start()
    reads = 0
    while any(p.is_alive() for p in procs):
        if path.is_file():
            pair, meta = PairOutput.from_npz(path)   # never a mixed or cut file
            assert pair.C.shape == (30, 40) and meta["seed"] in (1, 2)
            reads += 1
    assert all(p.exitcode == 0 for p in procs)
    assert [q.name for q in path.parent.iterdir()] == ["p.npz"]  # no temporary left behind
    with output_lock(tmp_path / "out"):
        with pytest.raises(ValueError, match="another benchmark"):
            _bench(setup, tmp_path / "out")
    assert reads > 0


# 8. A mid-epoch --resume logs the epoch's loss over the batches after the resume only
def test_resumed_epoch_logs_the_whole_epoch(setup, tmp_path):
    root, _, _ = setup
    logs = {}
    for name, cut in (("full", None), ("cut", 3)):
        (tmp_path / name).mkdir()
        cfg = load_config(tiny_config_file(tmp_path / name, root, train={"hard_match_every": 1}))
        if cut:
            train(cfg, max_steps=cut, **QUIET)
            train(cfg, resume=True, **QUIET)
        else:
            train(cfg, **QUIET)
        logs[name] = [json.loads(line) for line in (tmp_path / name / "train" / "train_log.jsonl").read_text().splitlines()]
    for a, b in zip(logs["full"], logs["cut"]):
        for key in ("loss", "feature_loss", "inlier_ratio", "val_loss", "step"):
            assert a[key] == b[key] or (np.isnan(a[key]) and np.isnan(b[key])), key
    assert len(logs["full"]) == len(logs["cut"]) == 2


# 9. A 0-byte checkpoint; 11. orphan temporaries; torch's weights_only advice
def test_checkpoint_edge_cases(tmp_path):
    empty = tmp_path / "empty.pt"
    empty.write_bytes(b"")
    with pytest.raises(CheckpointError, match="empty"):
        load_checkpoint(empty)
    orphan = tmp_path / "last.pt.abc123.tmp"
    orphan.write_bytes(b"partial")
    save_checkpoint(tmp_path / "last.pt", {"model": {}, "config": {}})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty.pt", "last.pt"]

    class Evil:
        def __reduce__(self):
            return (print, ("never",))
    torch.save({"format": "rgm-scene-checkpoint-v1", "model": {}, "config": {}, "x": Evil()}, tmp_path / "e.pt")
    with pytest.raises(CheckpointError) as err:
        load_checkpoint(tmp_path / "e.pt")
    assert "weights_only=False" not in str(err.value) and "\n" not in str(err.value)


# 10. tracebacks for bad configs, missing roots and bad arguments; 11. --max-steps 0, --num-corr 0
def test_commands_fail_in_one_line(setup, tmp_path):
    root, ckpt, _ = setup
    bad = tmp_path / "bad.yaml"
    bad.write_text(tiny_config_file(tmp_path, root).read_text().replace("backbone:", "backbone:\n  nonsense: 1", 1))
    src = root / "synth-test-000" / "cloud_bin_1.npy"
    cases = [(("train", "--config", str(bad)), 1, "nonsense"),
             (("train", "--config", str(tmp_path / "missing.yaml")), 1, "not found"),
             (("train", "--config", str(bad), "--max-steps", "0"), 2, "--max-steps"),
             (("benchmark", "--split", SPLIT, "--data-root", str(root), "--checkpoint", str(ckpt),
               "--config", str(bad), "--out", str(tmp_path / "o")), 1, "nonsense"),
             (("benchmark", "--split", SPLIT, "--data-root", str(tmp_path / "nowhere"),
               "--out", str(tmp_path / "o")), 2, "nowhere"),
             (("register", str(src), str(src), "--checkpoint", str(ckpt), "--out", str(tmp_path / "r"),
               "--num-corr", "0"), 2, "--num-corr")]
    for proc, (_, code, word) in zip(_clis([c[0] for c in cases]), cases):
        _one_line_error(proc, code, word)
    assert not (tmp_path / "o").exists() and not (tmp_path / "r").exists()


def test_register_warns_about_millimetres_and_density(setup):
    from rgm_scene.pipeline import scan_warnings

    root, ckpt, cfg = setup
    src = load_fragment(root / "synth-test-000" / "cloud_bin_1.npy").astype(np.float64)
    assert scan_warnings(src, cfg, "src") == []
    assert "millimetres" in " ".join(scan_warnings(src * 1000, cfg, "src"))
    sparse = src[:: 500]
    assert "sparser" in " ".join(scan_warnings(sparse * 3, cfg, "src"))
