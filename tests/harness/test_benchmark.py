"""The benchmark harness on a tiny SynthMatch split: outputs, cache reuse, resume, errors."""
import json

import numpy as np
import pytest
import torch

from harness_utils import tiny_config_file
from rgm_scene.benchmark import cache as bench_cache
from rgm_scene.checkpoint import CheckpointError
from rgm_scene.cli import benchmark_main, register_main
from rgm_scene.benchmark import BenchmarkRequest, run_benchmark

SPLIT = "Synth3DMatch"


def _run(setup, out, **kw):
    root, ckpt, cfg = setup
    return run_benchmark(BenchmarkRequest(SPLIT, root, out, checkpoint=ckpt, cfg=cfg, progress=False,
                                          log=lambda *_: None, **kw))


def test_outputs_and_cache_reuse(setup, tmp_path):
    res = _run(setup, tmp_path)
    n = res["n_pairs_all"]
    assert n >= 2
    for name in ("results.json", "results.csv", "results.md", "pairs.jsonl"):
        assert (tmp_path / name).is_file(), name
    stored = json.loads((tmp_path / "results.json").read_text())
    assert stored["split"] == SPLIT and stored["method"] == "rgm" and stored["tau"] == 0.7
    for k in ("50", "100"):
        entry = stored["per_num_corr"][k]
        for key in ("FMR", "IR", "RR", "RR_pair_averaged"):
            assert 0.0 <= entry[key] <= 1.0
        assert entry["n_pairs"] <= n and set(entry["per_scene"]) == {"synth-test-000"}
        # one scene: no interval over scenes, said so in the table
        assert entry["FMR_ci"] is None and entry["RR_ci"] is None and entry["bootstrap"]["n_scenes"] == 1
    assert stored["summary_version"] == 3
    assert "bootstrap interval over the 1 scenes" in (tmp_path / "results.md").read_text()
    # Two test-time iterations: two network passes per pair, then none when only tau changes.
    assert res["stats"]["network_calls"] == 2 * n
    assert len((tmp_path / "pairs.jsonl").read_text().splitlines()) == 2 * n
    res2 = _run(setup, tmp_path, tau=0.3)
    assert res2["stats"]["network_calls"] == 0 and res2["stats"]["pairs_inferred"] == 0
    assert res2["tau"] == 0.3
    assert len((tmp_path / "pairs.jsonl").read_text().splitlines()) == 4 * n
    assert set(stored["timing_s_per_pair"]) >= {"data", "network", "soft2hard", "ransac"}


def test_interrupted_run_resumes_to_the_same_results(setup, tmp_path, monkeypatch):
    _run(setup, tmp_path / "ref")
    real = bench_cache.infer
    calls = {"n": 0}

    def flaky(*a, **k):
        if calls["n"] == 1:
            raise KeyboardInterrupt("simulated kill after one pair")
        calls["n"] += 1
        return real(*a, **k)

    monkeypatch.setattr(bench_cache, "infer", flaky)
    with pytest.raises(KeyboardInterrupt):
        _run(setup, tmp_path / "cut")
    monkeypatch.setattr(bench_cache, "infer", real)
    # A half-written line, as a kill during the registration stage would leave.
    with open(tmp_path / "cut" / "pairs.jsonl", "a") as fh:
        fh.write('{"scene": "synth-te')
    res = _run(setup, tmp_path / "cut")
    assert res["stats"]["pairs_from_cache"] == 1
    a = json.loads((tmp_path / "ref" / "results.json").read_text())
    b = json.loads((tmp_path / "cut" / "results.json").read_text())
    assert a["per_num_corr"] == b["per_num_corr"]


def test_bad_inputs(setup, tmp_path, capsys):
    root, ckpt, cfg = setup
    with pytest.raises(FileNotFoundError, match="data root not found"):
        run_benchmark(BenchmarkRequest(SPLIT, tmp_path / "nowhere", tmp_path / "o", checkpoint=ckpt))
    with pytest.raises(ValueError, match="unknown split"):
        run_benchmark(BenchmarkRequest("ETH", root, tmp_path / "o", checkpoint=ckpt))
    with pytest.raises(ValueError, match="unknown method"):
        run_benchmark(BenchmarkRequest(SPLIT, root, tmp_path / "o", method="magic", checkpoint=ckpt))
    bad = tmp_path / "bad.pt"
    bad.write_bytes(ckpt.read_bytes()[:1000])
    with pytest.raises(CheckpointError, match="corrupt"):
        run_benchmark(BenchmarkRequest(SPLIT, root, tmp_path / "o2", checkpoint=bad))
    # A checkpoint whose weights do not fit its own stated architecture.
    state = torch.load(ckpt, weights_only=True)
    state["config"]["head"]["hidden_dim"] = 64
    torch.save(state, tmp_path / "mismatch.pt")
    with pytest.raises(CheckpointError, match="does not match the model"):
        run_benchmark(BenchmarkRequest(SPLIT, root, tmp_path / "o3", checkpoint=tmp_path / "mismatch.pt"))
    with pytest.raises(SystemExit) as stop:
        benchmark_main(["--split", "3DMatch", "--out", str(tmp_path / "o4")])
    assert stop.value.code == 2 and "is required for the real split" in capsys.readouterr().err
    with pytest.raises(SystemExit) as stop:
        benchmark_main(["--split", SPLIT, "--data-root", str(root), "--out", str(tmp_path / "o5"),
                        "--num-workers", "-1"])
    assert stop.value.code == 2 and "--num-workers" in capsys.readouterr().err


def test_register_one_pair(setup, tmp_path):
    root, ckpt, _ = setup
    src = root / "synth-test-000" / "cloud_bin_1.npy"
    tgt = root / "synth-test-000" / "cloud_bin_0.npy"
    register_main([str(src), str(tgt), "--checkpoint", str(ckpt), "--out", str(tmp_path), "--tau", "0.0",
                   "--device", "cpu"])
    T = np.loadtxt(tmp_path / "transform.txt")
    assert T.shape == (4, 4) and np.allclose(T[3], [0, 0, 0, 1])
    assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6)
    for name in ("aligned_src.ply", "correspondences.csv", "alignment.png", "summary.json"):
        assert (tmp_path / name).stat().st_size > 0, name
    assert (tmp_path / "alignment.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("cloud, message", [
    (np.zeros((0, 3), np.float32), "empty"),
    (np.full((500, 3), np.nan, np.float32), "NaN"),
    (np.random.default_rng(0).random((40, 3)).astype(np.float32), "too small"),
])
def test_register_rejects_bad_clouds(setup, tmp_path, capsys, cloud, message):
    root, ckpt, _ = setup
    bad = tmp_path / "bad.npy"
    np.save(bad, cloud)
    tgt = root / "synth-test-000" / "cloud_bin_0.npy"
    with pytest.raises(SystemExit) as stop:
        register_main([str(bad), str(tgt), "--checkpoint", str(ckpt), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert stop.value.code == 1 and message in err and len(err.strip().splitlines()) == 1


def test_torchrun_sharded_inference_matches_one_process(setup, tmp_path):
    import os
    import socket
    import subprocess
    import sys


    root, ckpt, cfg = setup
    ref = _run(setup, tmp_path / "one")
    cfg_path = tiny_config_file(tmp_path, root)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2",
           "--master_addr", "127.0.0.1", "--master_port", str(port), "-m", "rgm_scene.cli", "benchmark",
           "--split", SPLIT, "--data-root", str(root), "--checkpoint", str(ckpt), "--config", str(cfg_path),
           "--device", "cpu", "--out", str(tmp_path / "two"), "--no-progress"]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    two = json.loads((tmp_path / "two" / "results.json").read_text())
    # Rank 0 inferred its share and found the other rank's share in the merged cache.
    assert two["stats"]["pairs_inferred"] == (ref["n_pairs_all"] + 1) // 2
    assert len(list((tmp_path / "two" / "cache").rglob("*.npz"))) == ref["n_pairs_all"]
    assert two["per_num_corr"] == json.loads((tmp_path / "one" / "results.json").read_text())["per_num_corr"]


def test_worker_count_does_not_change_the_cache(setup, tmp_path):
    """Pairs loaded, voxelised and collated by a spawned loader worker give the cache of in-process
    loading, array for array (timings aside), and the same results."""
    runs = {n: _run(setup, tmp_path / str(n), num_workers=n, max_pairs=3) for n in (0, 1)}
    assert runs[0]["stats"]["pairs_inferred"] == runs[1]["stats"]["pairs_inferred"] == 3
    files = sorted(p.relative_to(tmp_path / "0") for p in (tmp_path / "0" / "cache").rglob("*.npz"))
    assert len(files) == 3
    for f in files:
        with np.load(tmp_path / "0" / f) as a, np.load(tmp_path / "1" / f) as b:
            assert set(a.files) == set(b.files)
            for key in set(a.files) - {"t_network", "t_prealign", "meta"}:
                assert a[key].dtype == b[key].dtype and a[key].tobytes() == b[key].tobytes(), (f, key)
            ma, mb = json.loads(str(a["meta"])), json.loads(str(b["meta"]))
            assert {k: v for k, v in ma.items() if k != "t_data"} == {k: v for k, v in mb.items() if k != "t_data"}
    assert runs[0]["per_num_corr"] == runs[1]["per_num_corr"]
    with pytest.raises(ValueError, match="num_workers"):
        _run(setup, tmp_path / "bad", num_workers=-1)


def test_cache_of_another_checkpoint_is_refused_or_replaced(setup, tmp_path):
    root, ckpt, cfg = setup
    res = _run(setup, tmp_path)
    n = res["n_pairs_all"]
    other = tmp_path / "other.pt"
    state = torch.load(ckpt, weights_only=True)
    state["model"] = {k: v + 0.01 if v.is_floating_point() else v for k, v in state["model"].items()}
    torch.save(state, other)
    kw = dict(checkpoint=other, cfg=cfg, progress=False, log=lambda *_: None)
    with pytest.raises(ValueError, match="checkpoint_sha256"):
        run_benchmark(BenchmarkRequest(SPLIT, root, tmp_path, **kw))
    res2 = run_benchmark(BenchmarkRequest(SPLIT, root, tmp_path, replace_stale=True, **kw))
    # the new checkpoint ran on every pair, and no stale per-pair row survived
    assert res2["stats"]["network_calls"] == 2 * n
    assert len((tmp_path / "pairs.jsonl").read_text().splitlines()) == 2 * n
    res3 = run_benchmark(BenchmarkRequest(SPLIT, root, tmp_path, **kw))
    assert res3["stats"]["network_calls"] == 0


def test_est_log_reads_back_to_the_same_rr(setup, tmp_path):
    from rgm_scene.data.gt_files import read_gt_log
    from rgm_scene.data.threedmatch import load_benchmark
    from rgm_scene.metrics import registration_recall

    root, _, cfg = setup
    res = _run(setup, tmp_path, tau=0.0, export_corr=True)
    recs = load_benchmark(root, SPLIT)
    z = np.load(tmp_path / "correspondences" / "50" / recs[0].scene / f"{recs[0].i}_{recs[0].j}.npz")
    assert z["src"].shape == z["tgt"].shape and len(z["scores"]) == len(z["src"]) <= 50
    assert np.all(np.diff(z["scores"]) <= 0) and z["transform"].shape == (4, 4)
    for k, entry in res["per_num_corr"].items():
        est = {}
        for scene in {r.scene for r in recs}:
            for i, j, n, T in read_gt_log(tmp_path / "est_traj" / SPLIT / k / scene / "est.log"):
                est[(scene, i, j)] = T
        assert len(est) == len(recs)
        rr = registration_recall(recs, [est[(r.scene, r.i, r.j)] for r in recs])
        assert rr["scene_averaged"] == entry["RR"] and rr["pair_averaged"] == entry["RR_pair_averaged"]
