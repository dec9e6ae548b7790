"""Benchmark throughput features that must not change a result: one RANSAC per distinct
correspondence set, the per-fragment LRU, adaptive RANSAC's identity handling."""
import dataclasses

import numpy as np
import pytest

from rgm_scene import pipeline
from rgm_scene.benchmark import benchmark_records, rows as bench_rows
from rgm_scene.benchmark.run import cache_identity, run_identity
from rgm_scene.data.threedmatch import fragment_path, load_fragment
from rgm_scene.geometry import voxelize
from rgm_scene.pipeline import PairOutput, match
from rgm_scene.benchmark import BenchmarkRequest, read_rows, run_benchmark
from rgm_scene.fragment_cache import FragmentCache, LRUCache, file_digest

SPLIT = "Synth3DMatch"


def _run(setup, out, cfg=None, **kw):
    root, ckpt, cfg0 = setup
    return run_benchmark(BenchmarkRequest(SPLIT, root, out, checkpoint=ckpt, cfg=cfg or cfg0, progress=False,
                                          log=lambda *_: None, **kw))


def _rows(out):
    """{(scene, i, j, num_corr): row as a dict without its timings}."""
    rows = {}
    for key, row in read_rows(out / "pairs.jsonl").items():
        d = dataclasses.asdict(row)
        d.pop("seconds")
        rows[(key.scene, key.i, key.j, key.num_corr)] = d
    return rows


def _count_ransacs(monkeypatch) -> list:
    """The correspondence counts of the benchmark's stage-2 RANSAC calls, in order: pipeline.estimate
    counted while stage 2 (register_from_cache) runs, so the test-time guard's calls are not."""
    calls = []
    real, stage_2 = pipeline.estimate, bench_rows.register_from_cache

    def counting(corr, *a, **k):
        calls.append(len(corr))
        return real(corr, *a, **k)

    def counted_stage_2(*a, **k):
        with monkeypatch.context() as m:
            m.setattr(pipeline, "estimate", counting)
            return stage_2(*a, **k)

    monkeypatch.setattr(bench_rows, "register_from_cache", counted_stage_2)
    return calls


def test_one_ransac_per_distinct_correspondence_set(setup, tmp_path, monkeypatch):
    """The tiny graphs have ~100 nodes, so top-400 and top-800 keep the same hard matches: one
    RANSAC per pair, and each row identical to a run of that top-k alone."""
    calls = _count_ransacs(monkeypatch)
    # without the guard's estimate (tested below), so that every distinct set needs a RANSAC
    monkeypatch.setattr(PairOutput, "from_npz", _without_estimate(PairOutput.from_npz))
    res = _run(setup, tmp_path / "both", num_corr=[400, 800], max_pairs=3)
    n = res["n_pairs_all"]
    assert len(calls) == n and all(c < 400 for c in calls)
    both = _rows(tmp_path / "both")
    for k in (400, 800):
        alone = _run(setup, tmp_path / str(k), num_corr=[k], max_pairs=3)
        assert alone["per_num_corr"][str(k)] == res["per_num_corr"][str(k)]
        for key, row in _rows(tmp_path / str(k)).items():
            assert both[key] == row, key
    # a top-k below the set size is another input: its own RANSAC
    calls.clear()
    _run(setup, tmp_path / "small", num_corr=[5, 400], max_pairs=3)
    assert len(calls) == 2 * n and calls.count(5) >= n


def _without_estimate(from_npz):
    def read(path):
        pair, meta = from_npz(path)
        pair.estimate = None
        return pair, meta
    return read


def test_guard_estimate_is_reused_only_on_the_same_input(setup, tmp_path, monkeypatch):
    """With two test-time passes the kept pass's guard ran RANSAC on Soft2Hard at the config's tau,
    every match: a top-k keeping every match at that tau is the same input, so stage 2 takes that
    transform; the rows equal those of stage 2 running its own RANSAC (the code before the reuse)."""
    calls = _count_ransacs(monkeypatch)
    res = _run(setup, tmp_path / "reuse", num_corr=[5, 400], max_pairs=3)
    n = res["n_pairs_all"]
    assert calls == [5] * n                     # top-400 (every match) reused the guard's RANSAC
    calls.clear()
    monkeypatch.setattr(PairOutput, "from_npz", _without_estimate(PairOutput.from_npz))
    _run(setup, tmp_path / "own", num_corr=[5, 400], max_pairs=3)
    assert len(calls) == 2 * n
    assert _rows(tmp_path / "reuse") == _rows(tmp_path / "own")
    # the reuse test itself: the same matches in the same order, the same seed and device type
    monkeypatch.undo()
    pair, _ = PairOutput.from_npz(next((tmp_path / "reuse" / "cache").rglob("*.npz")))
    est = pair.estimate
    corr = match(pair, setup[2].matching)
    assert est is not None and est.reusable_for(corr, est.seed, "cpu")
    assert not est.reusable_for(corr, est.seed + 1, "cpu")
    assert not est.reusable_for(corr.top(len(corr) - 1), est.seed, "cpu")
    swapped = match(pair, setup[2].matching)
    swapped.src_idx = swapped.src_idx[::-1].copy()
    assert not est.reusable_for(swapped, est.seed, "cpu")
    est.device_type = "cuda"
    assert not est.reusable_for(corr, est.seed, "cpu")


def test_lru_evicts_the_least_recently_used_within_its_bound():
    lru = LRUCache(3000)
    made = []

    def make(v):
        return lambda: made.append(v) or np.full(125, v, np.float64)   # 1000 bytes

    for v in (1, 2, 3):
        lru.get_or_make(v, make(v))
    assert lru.get_or_make(1, make(1))[0] == 1 and made == [1, 2, 3]   # a hit; 1 now most recent
    lru.get_or_make(4, make(4))                                         # evicts 2, the oldest
    assert len(lru) == 3 and lru.bytes == 3000
    lru.get_or_make(2, make(2))
    assert made == [1, 2, 3, 4, 2] and lru.hits == 1 and lru.misses == 5
    big = LRUCache(500).get_or_make("x", make(9))                       # larger than the bound
    assert big.shape == (125,)
    assert len(LRUCache(0)._items) == 0
    with pytest.raises(ValueError, match="max_bytes"):
        LRUCache(-1)
    with pytest.raises(ValueError, match="MB"):
        FragmentCache(-1)


def test_fragment_cache_is_keyed_by_content_and_voxel(tmp_path):
    rng = np.random.default_rng(0)
    path = tmp_path / "cloud_bin_0.npy"
    np.save(path, rng.uniform(0, 2, (5000, 3)).astype(np.float32))
    loads = []

    def loader(p):
        loads.append(p)
        return load_fragment(p)

    cache = FragmentCache(1)
    a = cache.voxelized(path, 0.1, loader)
    np.testing.assert_array_equal(a, voxelize(load_fragment(path), 0.1))
    assert not a.flags.writeable
    np.testing.assert_array_equal(cache.voxelized(path, 0.1, loader), a)
    assert len(loads) == 1
    cache.voxelized(path, 0.2, loader)                                  # another voxel: a miss
    np.save(path, rng.uniform(0, 2, (5000, 3)).astype(np.float32))      # same name, new content
    b = cache.voxelized(path, 0.1, loader)
    assert len(loads) == 3 and not np.array_equal(a, b)
    np.testing.assert_array_equal(b, voxelize(load_fragment(path), 0.1))
    assert file_digest(path) != "" and len(file_digest(path)) == 64


def test_fpfh_feature_cache_gives_the_uncached_rows(setup, tmp_path):
    """FPFH rows with each fragment's features cached and with the cache off: the same rows (every
    field but the timings), and the cache hits whenever a fragment recurs."""
    on = _run(setup, tmp_path / "on", method="fpfh", max_pairs=4)
    off = _run(setup, tmp_path / "off", method="fpfh", max_pairs=4, fragment_cache_mb=0)
    records = benchmark_records(SPLIT, setup[0])[:4]
    fragments = {(r.scene, k) for r in records for k in (r.i, r.j)}
    assert on["stats"]["fpfh_from_cache"] == 2 * len(records) - len(fragments) > 0
    assert off["stats"]["fpfh_from_cache"] == 0
    assert _rows(tmp_path / "on") == _rows(tmp_path / "off") and on["per_num_corr"] == off["per_num_corr"]


def test_fragment_cache_gives_the_uncached_results(setup, tmp_path, monkeypatch):
    """The benchmark with the LRU on (one worker, so the hits happen in a spawned process too) and
    off: the same cache files array for array and the same rows; on, each fragment loads once and
    a fragment's pass-1 superpoints are computed once (pass 1 then runs the head on cached
    backbone output instead of the stacked pair: bit for bit the same matrices)."""
    loads = []
    real = FragmentCache.voxelized_with_key

    def counting(self, path, voxel_size, loader=None):
        before = self.lru.misses
        out = real(self, path, voxel_size, loader)
        loads.append(self.lru.misses > before or self.lru.max_bytes == 0)
        return out

    monkeypatch.setattr(FragmentCache, "voxelized_with_key", counting)
    on = _run(setup, tmp_path / "on", max_pairs=4, num_workers=0)
    n_loads_on = sum(loads)
    loads.clear()
    off = _run(setup, tmp_path / "off", max_pairs=4, num_workers=0, fragment_cache_mb=0)
    records = benchmark_records(SPLIT, setup[0])[:4]
    fragments = {(r.scene, k) for r in records for k in (r.i, r.j)}
    assert n_loads_on == len(fragments) < 2 * len(records) == sum(loads)
    # each fragment through the backbone once for pass 1; the rest were hits
    assert on["stats"]["backbone_from_cache"] == 2 * len(records) - len(fragments) > 0
    assert off["stats"]["backbone_from_cache"] == 0
    assert on["per_num_corr"] == off["per_num_corr"]
    assert _rows(tmp_path / "on") == _rows(tmp_path / "off")
    for f in sorted((tmp_path / "on" / "cache").rglob("*.npz")):
        g = tmp_path / "off" / f.relative_to(tmp_path / "on")
        with np.load(f) as a, np.load(g) as b:
            for key in set(a.files) - {"t_network", "t_prealign", "meta"}:
                assert a[key].tobytes() == b[key].tobytes(), (f, key)
    # in a spawned worker the same files come out (the LRU travels with the dataset)
    work = _run(setup, tmp_path / "worker", max_pairs=4, num_workers=1)
    assert work["per_num_corr"] == on["per_num_corr"] and _rows(tmp_path / "worker") == _rows(tmp_path / "on")
    with pytest.raises(ValueError, match="MB"):
        _run(setup, tmp_path / "bad", fragment_cache_mb=-1)


def test_adaptive_ransac_identity(setup, tmp_path):
    """Confidence 1 leaves the identities as they were (caches from before the key stay valid);
    an adaptive run is another identity, and its rows still register the tiny pairs."""
    root, ckpt, cfg = setup
    ident = cache_identity("x", cfg)
    assert "ransac_confidence" not in ident["pre_alignment"]
    adaptive = dataclasses.replace(cfg, matching=dataclasses.replace(cfg.matching, ransac_confidence=0.99))
    assert cache_identity("x", adaptive)["pre_alignment"]["ransac_confidence"] == 0.99
    assert run_identity("rgm", adaptive, "x") != run_identity("rgm", cfg, "x")
    res = _run(setup, tmp_path, cfg=adaptive, max_pairs=2)
    assert res["ransac"]["confidence"] == 0.99


def test_perf_real_pair_script_on_generated_stand_ins(setup, tmp_path, capsys):
    """Without the real data the script times the generated room corner (both sets) and says so;
    its table has every stage, FPFH included, and the stages add up to the total."""
    from benchmark_scripts import load_script

    mod = load_script("perf_real_pair")
    _, ckpt, _ = setup
    assert mod.main(["--root", str(tmp_path / "none"), "--synth-root", str(tmp_path / "none"),
                     "--checkpoint", str(ckpt), "--pairs", "1", "--json", str(tmp_path / "perf.json")]) == 0
    out = capsys.readouterr().out
    assert out.count("generated room corner") == 2
    for stage in mod.STAGES + mod.CPU_STAGES:
        assert f"| {stage} |" in out
    import json
    sets = json.loads((tmp_path / "perf.json").read_text())["sets"]
    for s in sets:
        r = s["pairs"][0]
        assert r["total"] == pytest.approx(sum(r[k] for k in ("data", "network", "prealign", "soft2hard", "ransac")))
        assert r["fpfh"] > 0 and r["network"] > 0 and r["cpu_infer"] > 0
        assert r["cpu_total"] == pytest.approx(r["cpu_data"] + r["cpu_infer"] + r["cpu_final"])


def test_second_pass_reuses_tgt_superpoints_bit_for_bit(setup, monkeypatch):
    """Pass 2 sends only the moved src through the backbone and takes pass 1's tgt superpoints:
    the kept pass's matrix, nodes and estimate equal those of running the whole stacked pair again."""
    from rgm_scene.checkpoint import load_model

    root, ckpt, _ = setup
    model, cfg, dev, _ = load_model(ckpt, "cpu")
    rec = benchmark_records(SPLIT, root)[0]
    src, tgt = (voxelize(load_fragment(fragment_path(root, rec.scene, k)), cfg.data.voxel_size)
                for k in (rec.j, rec.i))
    src_only = []
    real = pipeline.network_pass

    def spy(*a, tgt_side=None, **k):
        src_only.append(tgt_side is not None)
        return real(*a, tgt_side=tgt_side, **k)

    monkeypatch.setattr(pipeline, "network_pass", spy)
    reused = pipeline.infer(model, src, tgt, cfg, dev, seed=3)
    assert src_only == [False, True]

    monkeypatch.setattr(pipeline, "network_pass", lambda *a, tgt_side=None, **k: real(*a, **k))
    stacked = pipeline.infer(model, src, tgt, cfg, dev, seed=3)
    assert reused.passes == stacked.passes == 2 and reused.pass_kept == stacked.pass_kept
    for name in ("C", "src_nodes", "tgt_nodes", "T_init"):
        assert getattr(reused, name).tobytes() == getattr(stacked, name).tobytes(), name
    assert reused.estimate.reusable_for(
        pipeline.Correspondences(None, None, None, stacked.estimate.src_idx, stacked.estimate.tgt_idx), 3, dev)
    assert reused.tgt_side is None
