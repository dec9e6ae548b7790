"""Issue #20 (reliability, round 3): one test per defect, each failing on the code before its fix.

Commands run in a subprocess where a crash (a signal) must be told from an error; elsewhere their
main functions are called in-process to keep the default run fast.
"""
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1"}


def _python(code: str, timeout=600):
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=ENV,
                          cwd=REPO, timeout=timeout)


def _sample_pairs(shared_3dmatch):
    pairs = sorted(p for p in (shared_3dmatch / "pairs").iterdir() if (p / "src.npy").is_file())
    assert len(pairs) == 7, pairs
    return pairs


# Segfaults: cKDTree under flush-to-zero ------------------------------------------------------

def test_no_kdtree_built_outside_spatial():
    """Every KD-tree of the package comes from rgm_scene.spatial.kdtree, which keeps denormals."""
    direct = re.compile(r"\bc?KDTree\(|from\s+scipy\.spatial\s+import\s+.*\bc?KDTree\b|spatial\.c?KDTree\b")
    offenders = []
    for folder in ("rgm_scene", "kpconv", "benchmarks"):
        for path in (REPO / folder).rglob("*.py"):
            if path == REPO / "rgm_scene" / "spatial.py":
                continue
            for n, line in enumerate(path.read_text().splitlines(), 1):
                code = line.split("#")[0]
                if direct.search(code) and "rgm_scene.spatial" not in code:
                    offenders.append(f"{path.relative_to(REPO)}:{n}: {line.strip()}")
    assert not offenders, "build KD-trees with rgm_scene.spatial.kdtree:\n" + "\n".join(offenders)


def test_kdtree_survives_flush_to_zero(shared_3dmatch):
    """A real scan's source concatenated with itself crashes scipy's tree build under FTZ (exit -11
    before the fix on 5 of the 7 sample pairs); kdtree builds it and answers like a plain tree."""
    srcs = [str(p / "src.npy") for p in _sample_pairs(shared_3dmatch)]
    proc = _python(f"""
import numpy as np
from scipy.spatial import cKDTree
from rgm_scene.runtime import denormals_flushed, flush_denormals
from rgm_scene.spatial import kdtree
for path in {srcs!r}:
    src = np.load(path).astype(np.float64)
    twice = np.concatenate([src, src])
    q = src[::97]
    ref = cKDTree(twice).query(q, k=2)[0]   # IEEE mode: the reference
    flush_denormals()
    assert denormals_flushed()
    tree = kdtree(twice)
    assert denormals_flushed()   # the mode is restored for torch
    assert np.array_equal(tree.query(q, k=2)[0], ref)
    kdtree(np.concatenate([src, src, src]))
    import torch; torch.set_flush_denormal(False)
print("ok")
""")
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", (proc.returncode, proc.stderr[-2000:])


def test_register_command_on_the_seven_sample_pairs(shared_3dmatch, tiny_setup, tmp_path):
    """rgm-register's whole path (input checks, warnings, network, RANSAC, ICP, outputs) under the
    command's flush-to-zero on all 7 real pairs; the tiny checkpoint keeps it to seconds (the shipped
    one, and the accuracy, are test_register_shipped_checkpoint_on_the_seven_sample_pairs, -m slow).
    Before the fix 3 of them died with SIGSEGV in scan_warnings."""
    _, ckpt, _ = tiny_setup
    pairs = _sample_pairs(shared_3dmatch)
    calls = [[str(p / "src.npy"), str(p / "tgt.npy"), "--checkpoint", str(ckpt), "--out", str(tmp_path / p.name),
              "--device", "cpu", "--quiet"] for p in pairs]
    proc = _python(f"""
from rgm_scene.cli import register_main
for argv in {calls!r}:
    try:
        register_main(argv)
    except SystemExit as exc:   # a one-line failure of the tiny model (too few matches) is not a crash
        print("exit", exc.code)
""")
    assert proc.returncode == 0, (proc.returncode, proc.stderr[-3000:])
    assert "Traceback" not in proc.stderr, proc.stderr[-3000:]


@pytest.mark.slow
def test_register_shipped_checkpoint_on_the_seven_sample_pairs(shared_3dmatch, tmp_path):
    """The shipped checkpoint through rgm-register registers every sample pair (RRE < 15 deg, RTE < 0.3 m,
    the 3DMatch registration-recall bar is 0.2 m RMSE); minutes on a CPU, hence -m slow."""
    from rgm_scene.geometry import rotation_error_deg

    for p in _sample_pairs(shared_3dmatch):
        out = tmp_path / p.name
        proc = subprocess.run([sys.executable, "-m", "rgm_scene.cli", "register", str(p / "src.npy"),
                               str(p / "tgt.npy"), "--out", str(out), "--quiet"], capture_output=True,
                              text=True, env=ENV, cwd=REPO, timeout=1200)
        assert proc.returncode == 0, (p.name, proc.returncode, proc.stderr[-2000:])
        T, gt = np.loadtxt(out / "transform.txt"), np.loadtxt(p / "gt.txt")
        assert rotation_error_deg(T[:3, :3], gt[:3, :3]) < 15 and np.linalg.norm(T[:3, 3] - gt[:3, 3]) < 0.3, p.name


# In-process command calls ------------------------------------------------------------------

def run_main(main, argv, capsys):
    """(exit status, stdout, stderr) of a command's main called in this process; the command's
    flush-to-zero is undone afterwards so that it does not leak into other tests."""
    import torch

    capsys.readouterr()
    try:
        main([str(a) for a in argv])
        code = 0
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else 1
    finally:
        torch.set_flush_denormal(False)
    out, err = capsys.readouterr()
    return code, out, err


def assert_one_line_error(code, err, expected_code, *words):
    assert code == expected_code, (code, err[-2000:])
    assert "Traceback" not in err
    lines = [ln for ln in err.splitlines() if ln.strip() and ": warning: " not in ln and "Warning" not in ln]
    assert len(lines) == 1, err
    for w in words:
        assert w in lines[0], lines[0]
    return lines[0]


# Benchmark-root readers ---------------------------------------------------------------------

def _entries(n, size):
    rng = np.random.default_rng(n)
    out = []
    for k in range(n):
        if size == 4:
            M = np.eye(4)
            M[:3, 3] = rng.normal(size=3)
        else:
            B = rng.normal(size=(6, 6))
            M = B @ B.T * 100
        out.append((k, k + 2, 10, M))
    return out


@pytest.mark.parametrize("size, name", [(4, "gt.log"), (6, "gt.info")])
def test_duplicate_pairs_refused_with_file_and_line(tmp_path, size, name):
    from rgm_scene.data.gt_files import read_gt_info, read_gt_log, write_gt_info, write_gt_log

    write, read = (write_gt_log, read_gt_log) if size == 4 else (write_gt_info, read_gt_info)
    entries = _entries(3, size)
    path = tmp_path / name
    write(path, entries + [entries[1]])
    with pytest.raises(ValueError) as err:
        read(path)
    block = size + 1
    assert f"{path}:{3 * block + 1}:" in str(err.value) and "(1, 3)" in str(err.value)
    assert f"line {block + 1}" in str(err.value)
    write(path, entries)  # (j, i) is another pair, and unique pairs read back as written
    assert [e[:3] for e in read(path)] == [e[:3] for e in entries]


def test_information_matrix_must_be_symmetric_psd(tmp_path):
    from rgm_scene.data.gt_files import read_gt_info, write_gt_info

    entries = _entries(3, 6)
    path = tmp_path / "gt.info"
    indefinite = entries[2][3].copy()
    indefinite[0, 0] = -1e7   # the probe: every estimate would pass
    write_gt_info(path, entries[:2] + [(*entries[2][:3], indefinite)])
    with pytest.raises(ValueError, match=rf"{path}:15: .*pair \(2, 4\).*positive semi-definite"):
        read_gt_info(path)
    skew = entries[0][3].copy()
    skew[0, 5] += 0.1 * np.abs(skew).max()
    write_gt_info(path, [(*entries[0][:3], skew)] + entries[1:])
    with pytest.raises(ValueError, match=rf"{path}:1: .*pair \(0, 2\).*not symmetric"):
        read_gt_info(path)
    # PSD within rounding and the all-zero matrix (one official 3DLoMatch entry) are kept
    rounded = entries[1][3].copy()
    rounded[3, 3] -= np.linalg.eigvalsh(rounded).min() + 1e-9 * np.abs(rounded).max()
    write_gt_info(path, [(0, 2, 10, np.zeros((6, 6))), (*entries[1][:3], rounded)], style="sci")
    assert len(read_gt_info(path)) == 2


def test_official_benchmark_files_pass_the_checks(shared_3dmatch):
    from rgm_scene.data.threedmatch import load_benchmark

    root = shared_3dmatch / "benchmarks"
    assert [len(load_benchmark(root, s)) for s in ("3DMatch", "3DLoMatch")] == [1623, 1781]


def _broken_fragments(tmp_path):
    """{name: path} of fragment files a user could hand over broken."""
    import torch

    pts = np.random.default_rng(0).normal(size=(500, 3)).astype(np.float32)
    good_npy, good_pth = tmp_path / "good.npy", tmp_path / "good.pth"
    np.save(good_npy, pts)
    torch.save(pts, good_pth)
    files = {}
    for ext, good in ((".npy", good_npy), (".pth", good_pth)):
        data = good.read_bytes()
        for what, content in (("empty", b""), ("truncated", data[: len(data) // 2]), ("header_only", data[:60])):
            files[f"{what}{ext}"] = tmp_path / f"{what}{ext}"
            files[f"{what}{ext}"].write_bytes(content)
    for ext in (".ply", ".pcd"):
        files[f"empty{ext}"] = tmp_path / f"empty{ext}"
        files[f"empty{ext}"].write_bytes(b"")
    return files


def test_broken_fragment_files_give_one_line_naming_the_file(tmp_path):
    from rgm_scene.data.threedmatch import load_fragment

    for name, path in _broken_fragments(tmp_path).items():
        with pytest.raises(ValueError) as err:
            load_fragment(path)
        msg = str(err.value)
        assert str(path) in msg and "\n" not in msg, (name, msg)


def test_benchmark_with_an_empty_fragment_fails_in_one_line(tiny_setup, tmp_path, capsys):
    import shutil

    from rgm_scene.cli import benchmark_main

    root, ckpt, _ = tiny_setup
    copy = tmp_path / "root"
    shutil.copytree(root, copy)
    frag = sorted((copy / "synth-test-000").glob("cloud_bin_*.npy"))[0]
    frag.write_bytes(b"")
    code, _, err = run_main(benchmark_main, ["--split", "Synth3DMatch", "--data-root", copy, "--checkpoint", ckpt,
                                             "--out", tmp_path / "o", "--no-progress", "--device", "cpu",
                                             "--num-workers", "0"], capsys)
    assert_one_line_error(code, err, 1, str(frag), "empty")


# Outputs of rgm-register --------------------------------------------------------------------

OUTPUT_NAMES = ("transform.txt", "aligned_src.ply", "correspondences.csv", "alignment.png", "summary.json")


def _register_args(tiny_setup, out, *extra, src=None):
    root, ckpt, _ = tiny_setup
    frag = root / "synth-test-000"
    return [src or frag / "cloud_bin_1.npy", frag / "cloud_bin_0.npy", "--checkpoint", ckpt, "--out", out,
            "--device", "cpu", "--quiet", *extra]


def _listing(folder):
    return sorted(p.name for p in folder.iterdir() if p.name != ".lock") if folder.exists() else []


def test_out_is_checked_before_any_work(tiny_setup, tmp_path, capsys, monkeypatch):
    from rgm_scene import register as register_module
    from rgm_scene.cli import register_main

    def no_work(*a, **k):
        raise AssertionError("the model was loaded before --out was checked")
    monkeypatch.setattr(register_module, "load_model", no_work)
    monkeypatch.chdir(tmp_path)
    code, _, err = run_main(register_main, _register_args(tiny_setup, ""), capsys)
    assert_one_line_error(code, err, 2, "--out", "empty")
    assert list(tmp_path.iterdir()) == []
    taken = tmp_path / "taken"
    taken.write_text("keep")
    code, _, err = run_main(register_main, _register_args(tiny_setup, taken), capsys)
    assert_one_line_error(code, err, 2, "--out", "not a folder")
    assert taken.read_text() == "keep"


def test_an_input_is_never_written_over(tiny_setup, tmp_path, capsys):
    from rgm_scene.cli import register_main
    from rgm_scene.data.threedmatch import load_fragment
    from rgm_scene.register import write_ply

    root, _, _ = tiny_setup
    out = tmp_path / "o"
    out.mkdir()
    src = out / "aligned_src.ply"
    write_ply(src, load_fragment(root / "synth-test-000" / "cloud_bin_1.npy"))
    before = src.read_bytes()
    code, _, err = run_main(register_main, _register_args(tiny_setup, out, src=src), capsys)
    assert_one_line_error(code, err, 1, str(src), "written over")
    assert src.read_bytes() == before
    (out / "alignment.png").mkdir()   # an output name taken by a folder: refused before any work
    code, _, err = run_main(register_main, _register_args(tiny_setup, out), capsys)
    assert_one_line_error(code, err, 1, "alignment.png", "folder")


def test_outputs_appear_together_or_not_at_all(tiny_setup, tmp_path, capsys, monkeypatch):
    import json

    from rgm_scene import register as register_module
    from rgm_scene.cli import register_main

    out = tmp_path / "o"
    code, _, err = run_main(register_main, _register_args(tiny_setup, out), capsys)
    assert code == 0, err
    assert _listing(out) == sorted(OUTPUT_NAMES)
    assert json.loads((out / "summary.json").read_text())["status"] == "complete"

    # a failure between two writes: nothing of the new run and nothing of the old one remains
    def broken_plot(path, *a, **k):
        raise OSError(f"could not write {path}")
    monkeypatch.setattr(register_module, "plot_alignment", broken_plot)
    code, _, err = run_main(register_main, _register_args(tiny_setup, out), capsys)
    assert_one_line_error(code, err, 1, "could not write")
    assert _listing(out) == []

    # Ctrl-C while writing: exit 130, one line, no partial file
    def interrupted(path, *a, **k):
        path.write_bytes(b"half a png")
        raise KeyboardInterrupt
    monkeypatch.setattr(register_module, "plot_alignment", interrupted)
    code, _, err = run_main(register_main, _register_args(tiny_setup, out), capsys)
    assert_one_line_error(code, err, 130, "interrupted")
    assert _listing(out) == []


def test_a_second_run_on_the_same_out_is_refused(tiny_setup, tmp_path, capsys):
    from rgm_scene.cli import register_main
    from rgm_scene.outputs import output_lock

    out = tmp_path / "o"
    with output_lock(out, "rgm-register"):   # what a first run holds while it works
        code, _, err = run_main(register_main, _register_args(tiny_setup, out), capsys)
    assert_one_line_error(code, err, 1, "another rgm-register", str(out))
    assert _listing(out) == []


# Evidence in the result ---------------------------------------------------------------------

def test_evidence_against_brute_force():
    from scipy.spatial.transform import Rotation

    from rgm_scene.confidence import evidence

    rng = np.random.default_rng(3)
    tgt = rng.uniform(0, 2, size=(400, 3))
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", 30, degrees=True).as_matrix()
    T[:3, 3] = [0.3, -0.2, 0.1]
    src = (tgt[:300] - T[:3, 3]) @ T[:3, :3] + rng.normal(scale=0.01, size=(300, 3))  # T maps src onto tgt
    corr_src, corr_tgt = src[:100].copy(), tgt[:100].copy()
    corr_tgt[60:] = rng.uniform(0, 2, size=(40, 3))   # 40 wrong matches
    for M in (T, T @ np.diag([-1.0, -1.0, 1.0, 1.0])):  # right, and off by a half-turn about z
        ev = evidence(M, corr_src, corr_tgt, src, tgt, 0.05)
        moved = src @ M[:3, :3].T + M[:3, 3]
        inl = np.linalg.norm(corr_src @ M[:3, :3].T + M[:3, 3] - corr_tgt, axis=1) < 0.05
        nearest = np.sqrt(((moved[:, None] - tgt[None]) ** 2).sum(-1)).min(1)
        assert ev["inlier_count"] == inl.sum() and ev["inlier_ratio"] == inl.mean()
        assert ev["fitness"] == pytest.approx(np.mean(nearest < 0.05), abs=0)
    assert evidence(T, corr_src, corr_tgt, src, tgt, 0.05)["confidence"] == "ok"
    assert evidence(T @ np.diag([-1.0, -1.0, 1.0, 1.0]), corr_src, corr_tgt, src, tgt, 0.05)["confidence"] == "low"
    assert evidence(None, corr_src, corr_tgt, src, tgt, 0.05)["confidence"] == "low"


def test_register_reports_its_confidence_and_strict_fails_on_low(tiny_setup, tmp_path, capsys, monkeypatch):
    import json

    from rgm_scene import confidence
    from rgm_scene.cli import register_main

    out = tmp_path / "o"
    code, stdout, err = run_main(register_main, _register_args(tiny_setup, out), capsys)
    assert code == 0, err
    s = json.loads((out / "summary.json").read_text())
    for key in ("inlier_count", "inlier_ratio", "fitness", "confidence", "inlier_distance"):
        assert key in s, key
    assert 0 <= s["inlier_ratio"] <= 1 and 0 <= s["fitness"] <= 1
    assert s["inlier_count"] <= s["n_correspondences"] and s["confidence"] in ("ok", "low")
    assert f"confidence {s['confidence']}" in stdout
    # a floor no result can reach: a warning, and with --strict a one-line error (files still written)
    monkeypatch.setitem(confidence.RULE, "min_fitness", 2.0)
    code, _, err = run_main(register_main, _register_args(tiny_setup, out, "--strict"), capsys)
    assert "low confidence" in err
    assert_one_line_error(code, err, 1, "--strict", "low")
    assert json.loads((out / "summary.json").read_text())["confidence"] == "low"
    code, _, err = run_main(register_main, _register_args(tiny_setup, out), capsys)
    assert code == 0 and "low confidence" in err


def test_benchmark_rows_carry_the_evidence(tiny_setup, tmp_path):
    import json

    from rgm_scene.benchmark import BenchmarkRequest, run_benchmark

    root, ckpt, cfg = tiny_setup
    run_benchmark(BenchmarkRequest("Synth3DMatch", root, tmp_path / "b", checkpoint=ckpt, cfg=cfg, max_pairs=2, progress=False,
                                   log=lambda *_: None, num_workers=0))
    rows = [json.loads(ln) for ln in (tmp_path / "b" / "pairs.jsonl").read_text().splitlines()]
    assert rows
    for r in rows:
        assert r["confidence"] in ("ok", "low") and 0 <= r["fitness"] <= 1 and 0 <= r["inlier_ratio"] <= 1
        assert r["inlier_count"] == round(r["inlier_ratio"] * r["n_corr"])


# Arguments and inputs checked up front ------------------------------------------------------

@pytest.mark.parametrize("device", ["xpu", "meta", "mps", "cuda:99", "cpu:3", "nonsense"])
def test_bad_device_is_a_usage_error_in_every_command(tiny_setup, tmp_path, capsys, device):
    import torch

    from rgm_scene.cli import benchmark_main, register_main, train_main
    from harness_utils import tiny_config_file

    if device == "mps" and torch.backends.mps.is_available():
        pytest.skip("MPS is available here")
    if device == "cuda:99" and not torch.cuda.is_available():
        device = "cuda"   # still refused: no CUDA
    root, ckpt, _ = tiny_setup
    frag = root / "synth-test-000" / "cloud_bin_1.npy"
    calls = [(register_main, [frag, frag, "--checkpoint", ckpt, "--out", tmp_path / "r", "--device", device]),
             (benchmark_main, ["--split", "Synth3DMatch", "--data-root", root, "--checkpoint", ckpt,
                               "--out", tmp_path / "b", "--device", device]),
             (train_main, ["--config", tiny_config_file(tmp_path, root), "--device", device, "--max-steps", "1"])]
    for main, argv in calls:
        code, _, err = run_main(main, argv, capsys)
        assert_one_line_error(code, err, 2, "--device", device)
    assert not (tmp_path / "r").exists() and not (tmp_path / "b").exists()


def test_complex_refused_and_integer_warned(tmp_path, caplog):
    from rgm_scene.data.threedmatch import load_fragment

    pts = np.random.default_rng(0).uniform(0, 3, size=(100, 3))
    np.save(tmp_path / "c.npy", pts.astype(np.complex128))
    with pytest.raises(ValueError, match="complex"):
        load_fragment(tmp_path / "c.npy")
    np.save(tmp_path / "u.npy", (pts * 50).astype(np.uint8))
    with caplog.at_level("WARNING"):
        out = load_fragment(tmp_path / "u.npy")
    assert np.array_equal(out, (pts * 50).astype(np.uint8).astype(np.float32))
    assert "uint8" in caplog.text and "millimetres" in caplog.text


def test_num_corr_below_three_names_num_corr(tiny_setup, tmp_path, capsys):
    from rgm_scene.cli import register_main

    code, _, err = run_main(register_main, _register_args(tiny_setup, tmp_path / "o", "--num-corr", "1"), capsys)
    assert_one_line_error(code, err, 2, "--num-corr")
    assert not (tmp_path / "o").exists()


def test_empty_num_corr_list_refused_by_the_config_check(tmp_path):
    from harness_utils import tiny_config_file
    from rgm_scene.config import load_config

    with pytest.raises(ValueError, match="matching.num_corr"):
        load_config(tiny_config_file(tmp_path, tmp_path, matching={"num_corr": []}))


def test_units_warning_ignores_a_few_far_outliers(tiny_setup):
    from rgm_scene.data.threedmatch import load_fragment
    from rgm_scene.pipeline import scan_warnings

    root, _, cfg = tiny_setup
    src = load_fragment(root / "synth-test-000" / "cloud_bin_1.npy").astype(np.float64)
    far = np.random.default_rng(1).uniform(-1000, 1000, size=(10, 3))
    assert not any("millimetres" in w for w in scan_warnings(np.concatenate([src, far]), cfg, "src"))
    assert any("millimetres" in w for w in scan_warnings(src * 1000, cfg, "src"))


# Superpoint cap -------------------------------------------------------------------------------

def test_superpoint_count_matches_the_network_pyramid(tiny_setup):
    from kpconv.fcn import superpoint_level
    from rgm_scene.data.threedmatch import load_fragment
    from rgm_scene.geometry import voxelize
    from rgm_scene.network import collate_pairs
    from rgm_scene.pipeline import superpoint_count

    root, _, cfg = tiny_setup
    cloud = voxelize(load_fragment(root / "synth-test-000" / "cloud_bin_1.npy"), cfg.data.voxel_size)
    batch = collate_pairs([{"src": cloud, "tgt": cloud}], cfg)
    assert superpoint_count(cloud, cfg) == int(batch.pyramid.lengths[superpoint_level(cfg.backbone)][0])


def test_millimetre_pair_stops_before_the_network(tiny_setup, tmp_path, capsys, monkeypatch):
    from rgm_scene import pipeline
    from rgm_scene.cli import register_main
    from rgm_scene.data.threedmatch import load_fragment
    from rgm_scene.geometry import voxelize

    root, _, cfg = tiny_setup
    metres = load_fragment(root / "synth-test-000" / "cloud_bin_1.npy")
    mm = tmp_path / "mm.npy"
    np.save(mm, metres * 1000)
    n_m = pipeline.superpoint_count(voxelize(metres, cfg.data.voxel_size), cfg)
    n_mm = pipeline.superpoint_count(voxelize(metres * 1000, cfg.data.voxel_size), cfg)
    assert n_mm > 5 * n_m
    cap = str(2 * n_m)  # the tiny model's clouds are small: a cap in its proportion

    def no_network(*a, **k):
        raise AssertionError("the network ran")
    monkeypatch.setattr(pipeline, "infer", no_network)
    code, _, err = run_main(register_main, _register_args(tiny_setup, tmp_path / "o", "--max-superpoints", cap,
                                                          src=mm), capsys)
    assert_one_line_error(code, err, 1, f"{n_mm} superpoints", "metres", "--max-superpoints")
    assert _listing(tmp_path / "o") == []
    with pytest.raises(AssertionError, match="the network ran"):   # a cloud in metres passes the same cap
        run_main(register_main, _register_args(tiny_setup, tmp_path / "o", "--max-superpoints", cap), capsys)


def test_default_cap_is_far_above_a_real_fragment(shared_3dmatch):
    from rgm_scene.checkpoint import config_from_checkpoint, load_checkpoint
    from rgm_scene.data.threedmatch import load_fragment
    from rgm_scene.geometry import voxelize
    from rgm_scene.paths import default_checkpoint
    from rgm_scene.pipeline import superpoint_count

    cfg = config_from_checkpoint(load_checkpoint(default_checkpoint()), default_checkpoint())
    counts = [superpoint_count(voxelize(load_fragment(p / f), cfg.data.voxel_size), cfg)
              for p in _sample_pairs(shared_3dmatch) for f in ("src.npy", "tgt.npy")]
    assert max(counts) * 5 < cfg.data.max_superpoints, counts


# Seeded fuzz: malformed inputs to the readers and the commands -------------------------------

def _malformed_clouds(rng, folder):
    """(name, path) of seeded malformed fragment files: truncated, empty, wrong dtype, wrong shape,
    non-finite; each must be refused."""
    good = rng.uniform(0, 3, size=(300, 3))
    arrays = {"complex": good.astype(np.complex64), "strings": good.astype(str), "bools": good > 1,
              "shape_n2": good[:, :2], "shape_1d": good.ravel(), "shape_n31": good[:, :, None],
              "zero_rows": good[:0], "nan": np.where(rng.random(good.shape) < 0.01, np.nan, good),
              "inf": np.where(rng.random(good.shape) < 0.01, -np.inf, good), "object": good.astype(object)}
    out = []
    for name, arr in arrays.items():
        path = folder / f"{name}.npy"
        np.save(path, arr, allow_pickle=True)
        out.append((name, path))
    np.save(folder / "good.npy", good)
    data = (folder / "good.npy").read_bytes()
    for k, cut in enumerate(sorted(rng.choice(len(data) - 1, 6, replace=False))):
        path = folder / f"cut{k}.npy"
        path.write_bytes(data[:cut])
        out.append((f"cut at byte {cut}", path))
    junk = folder / "junk.npy"
    junk.write_bytes(rng.bytes(500))
    out.append(("random bytes", junk))
    return out


def _mutated_gt(rng, folder, size):
    """(name, path, refused) of seeded gt.log (size 4) / gt.info (size 6) files: duplicated pairs,
    indefinite or asymmetric information, a value made non-finite or non-numeric, a line dropped."""
    from rgm_scene.data.gt_files import write_gt_info, write_gt_log

    write = write_gt_log if size == 4 else write_gt_info
    entries = _entries(5, size)
    good = folder / f"good{size}.txt"
    write(good, entries)
    lines = good.read_text().splitlines()
    cases = []
    k = int(rng.integers(len(entries)))
    cases.append(("duplicated pair", lines + lines[k * (size + 1):(k + 1) * (size + 1)]))
    row = int(rng.integers(len(lines)))
    while row % (size + 1) == 0:
        row = int(rng.integers(len(lines)))
    vals = lines[row].split()
    for what in ("nan", "inf", "x1"):
        vals2 = list(vals)
        vals2[int(rng.integers(len(vals2)))] = what
        cases.append((f"{what} in line {row + 1}", lines[:row] + [" ".join(vals2)] + lines[row + 1:]))
    drop = int(rng.integers(len(lines)))
    cases.append((f"line {drop + 1} dropped", lines[:drop] + lines[drop + 1:]))
    cases.append(("empty", []))
    out = [(name, text) for name, text in cases]
    if size == 6:
        bad = [list(e) for e in entries]
        bad[k][3] = bad[k][3].copy()
        bad[k][3][int(rng.integers(6)), int(rng.integers(6))] -= 1e7   # indefinite or asymmetric
        write(folder / "tmp.txt", [tuple(e) for e in bad])
        out.append(("indefinite / asymmetric information", (folder / "tmp.txt").read_text().splitlines()))
    files = []
    for n, (name, text) in enumerate(out):
        path = folder / f"case{size}_{n}.txt"
        path.write_text("\n".join(text) + ("\n" if text else ""))
        files.append((name, path))
    return files


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_fuzz_readers_refuse_in_one_line(tmp_path, seed):
    from rgm_scene.data.gt_files import read_gt_info, read_gt_log
    from rgm_scene.data.threedmatch import load_fragment

    rng = np.random.default_rng(seed)
    for name, path in _malformed_clouds(rng, tmp_path):
        with pytest.raises(ValueError) as err:
            load_fragment(path)
        assert str(path) in str(err.value) and "\n" not in str(err.value), (name, str(err.value))
    for size, read in ((4, read_gt_log), (6, read_gt_info)):
        for name, path in _mutated_gt(rng, tmp_path, size):
            with pytest.raises(ValueError) as err:
                read(path)
            assert str(path) in str(err.value) and "\n" not in str(err.value), (name, str(err.value))


def test_fuzz_commands_fail_in_one_line_and_overwrite_nothing(tiny_setup, tmp_path, capsys):
    import shutil

    from rgm_scene.cli import benchmark_main, register_main

    root, ckpt, _ = tiny_setup
    rng = np.random.default_rng(7)
    out = tmp_path / "o"
    out.mkdir()
    (out / "transform.txt").write_text("an earlier result\n")   # a previous run's file stays or goes, never half-new
    (tmp_path / "clouds").mkdir()
    clouds = _malformed_clouds(rng, tmp_path / "clouds")
    for name, path in [clouds[int(i)] for i in rng.choice(len(clouds), 6, replace=False)]:
        before = path.read_bytes()
        code, _, err = run_main(register_main, _register_args(tiny_setup, out, src=path), capsys)
        assert code != 0 and "Traceback" not in err, (name, err)
        assert_one_line_error(code, err, code, str(path))
        assert path.read_bytes() == before
        assert not (out / "summary.json").exists() and not list(out.glob(".*partial*"))
    # benchmark roots with a broken gt.log / gt.info: refused before any work, in one line
    for size, target in ((4, "gt.log"), (6, "gt.info")):
        for name, path in _mutated_gt(rng, tmp_path, size)[:3]:
            copy = tmp_path / f"root_{size}"
            shutil.rmtree(copy, ignore_errors=True)
            shutil.copytree(root, copy)
            gt = next((copy / "Synth3DMatch").rglob(target))
            shutil.copy(path, gt)
            code, _, err = run_main(benchmark_main, ["--split", "Synth3DMatch", "--data-root", copy, "--checkpoint",
                                                     ckpt, "--out", tmp_path / "b", "--no-progress",
                                                     "--device", "cpu"], capsys)
            assert_one_line_error(code, err, 1, str(gt))
            assert not (tmp_path / "b" / "results.json").exists()


# Summaries against their own rows ------------------------------------------------------------

def assert_summary_matches_rows(out, results_dir=None):
    """results.json's per-setting FMR / IR / RR, scene- and pair-averaged, recomputed from
    <out>/pairs.jsonl with the published rule written out here (FMR: inlier ratio > 5 %; RR: official
    RMSE <= 0.2 m over pairs with j - i > 1 and a non-zero information matrix), independently of
    rgm_scene.report. ``out`` must hold one run's rows only (a fresh folder)."""
    import json

    res = json.loads(((results_dir or out) / "results.json").read_text())
    rows = [json.loads(ln) for ln in (out / "pairs.jsonl").read_text().splitlines()]
    rows = [r for r in rows if r["method"] == res["method"] and r["tau"] == res["tau"]]
    for setting, s in res["per_num_corr"].items():
        assert s["n_pairs_all"] == res["n_pairs_all"], setting
        assert_summary_agrees(s, [r for r in rows if str(r["num_corr"]) == setting])
    return res


def assert_summary_agrees(s, rs):
    """One setting's summary ``s`` against its rows ``rs`` (pairs.jsonl dicts), recomputed here."""
    assert rs

    def mean(xs):
        xs = list(xs)
        return sum(xs) / len(xs) if xs else None

    def close(a, b):
        return (a is None and b is None) or (a is not None and b is not None and abs(a - b) < 1e-12)

    setting = rs[0]["num_corr"]
    assert len(rs) == s["n_pairs_all"], setting
    assert len({(r["scene"], r["i"], r["j"]) for r in rs}) == len(rs), "a pair has two rows"
    for r in rs:
        assert (r["rr"] == "adjacent") == (r["j"] - r["i"] <= 1), r
        assert r["success"] == (r["rr"] == "counted" and r["rmse"] is not None and r["rmse"] <= 0.2), r

    def figures(group):
        counted = [r for r in group if r["rr"] == "counted"]
        return {"FMR": mean(r["IR"] > 0.05 for r in group), "IR": mean(r["IR"] for r in group),
                "RR": mean(r["rmse"] is not None and r["rmse"] <= 0.2 for r in counted), "n": len(counted)}

    pair = figures(rs)
    scenes = {sc: figures([r for r in rs if r["scene"] == sc]) for sc in {r["scene"] for r in rs}}
    want = {"FMR_pair_averaged": pair["FMR"], "IR_pair_averaged": pair["IR"], "RR_pair_averaged": pair["RR"],
            "FMR": mean(v["FMR"] for v in scenes.values()), "IR": mean(v["IR"] for v in scenes.values()),
            "RR": mean(v["RR"] for v in scenes.values() if v["RR"] is not None)}
    for key, value in want.items():
        assert close(s[key], value), (setting, key, s[key], value)
    assert s["n_pairs"] == pair["n"]
    low = sum(r["confidence"] == "low" for r in rs)
    assert s["low_confidence"] == low and close(s["low_confidence_fraction"], low / len(rs)), setting
    assert s["unrated"] == sum(r["confidence"] is None for r in rs)
    assert sorted(s["per_scene"]) == sorted(scenes)
    for sc, v in scenes.items():
        assert close(s["per_scene"][sc]["RR"], v["RR"]) and close(s["per_scene"][sc]["FMR"], v["FMR"]), sc


@pytest.mark.parametrize("seed", range(5))
def test_fuzz_summarise_agrees_with_the_rows(seed):
    """The tiny model's benchmark runs register few pairs, so the run tests above seldom see a success;
    here seeded rows (scenes of unequal sizes; adjacent, zero-information and counted pairs; RMSEs and
    inlier ratios on both sides of, and exactly at, the 0.2 m and 5 % bars; missing estimates; every
    verdict) go through report.summarise and the written row format."""
    import json

    from rgm_scene.report import PairRow, summarise

    rng = np.random.default_rng(seed)
    rows = []
    for s in range(int(rng.integers(1, 5))):
        pairs = {(int(i), int(i) + int(rng.integers(1, 4))) for i in rng.integers(0, 30, int(rng.integers(1, 9)))}
        for i, j in sorted(pairs, key=lambda _: rng.random()):
            kind = "adjacent" if j - i <= 1 else str(rng.choice(["counted"] * 4 + ["zero_information"]))
            has_t = rng.random() < 0.85
            rmse = float(rng.choice([0.2, rng.uniform(0, 0.4)])) if has_t and kind != "zero_information" else None
            ir = float(rng.choice([0.05, rng.uniform(0, 0.12)]))
            rows.append(PairRow(scene=f"s{s}", i=i, j=j, method="rgm", tau=0.7, num_corr=50, IR=ir, n_corr=50,
                                rr=kind, success=kind == "counted" and rmse is not None and rmse <= 0.2,
                                rmse=rmse, RRE=1.0 if has_t else None, RTE=0.1 if has_t else None,
                                confidence=rng.choice(["ok", "low", None])))
    dicts = [json.loads(r.to_json()) for r in rows]
    assert_summary_agrees(json.loads(json.dumps(summarise(rows, resamples=10))), dicts)


def test_tiny_benchmark_summary_matches_its_rows(tiny_setup, tmp_path, capsys):
    from rgm_scene.cli import benchmark_main

    root, ckpt, _ = tiny_setup
    out = tmp_path / "b"
    code, _, err = run_main(benchmark_main, ["--split", "Synth3DMatch", "--data-root", root, "--checkpoint", ckpt,
                                             "--out", out, "--no-progress", "--device", "cpu",
                                             "--num-workers", "0"], capsys)
    assert code == 0, err
    assert_summary_matches_rows(out)


def _fuzzed_root(rng, root, dst):
    """A copy of the tiny root whose Synth3DMatch holds a second scene (the same fragments under another
    name) listing a seeded, shuffled subset of the pairs, some information matrices zeroed (pairs the
    official RR leaves out): scene- and pair-averages then differ and every row kind occurs."""
    import shutil

    from rgm_scene.data.gt_files import read_gt_info, read_gt_log, write_gt_info, write_gt_log

    shutil.copytree(root, dst)
    bench = dst / "Synth3DMatch"
    first = sorted(p for p in bench.iterdir() if p.is_dir())[0]
    log, info = read_gt_log(first / "gt.log"), read_gt_info(first / "gt.info")
    name = first.name[:-3] + "900"
    shutil.copytree(dst / first.name, dst / name)
    (bench / name).mkdir()
    keep = sorted(rng.choice(len(log), int(rng.integers(1, len(log) + 1)), replace=False), key=lambda _: rng.random())
    zeroed = set(int(k) for k in keep if rng.random() < 0.4)
    info_by_pair = {(e[0], e[1]): e for e in info}
    write_gt_log(bench / name / "gt.log", [log[k] for k in keep])
    write_gt_info(bench / name / "gt.info",
                  [(*info_by_pair[log[k][:2]][:3], np.zeros((6, 6)) if k in zeroed else info_by_pair[log[k][:2]][3])
                   for k in keep])
    shutil.copy(first / "gt_overlap.log", bench / name / "gt_overlap.log")
    return dst


@pytest.mark.parametrize("seed", [0, 1])
def test_fuzz_benchmark_summaries_agree_with_their_rows(tiny_setup, tmp_path, capsys, seed):
    """Seeded benchmark roots (a second scene with a shuffled subset of pairs, zeroed information) run
    by rgm-benchmark, RGM (tiny checkpoint, two top-k settings) and FPFH: every summary figure equals
    the figure recomputed from the per-pair rows."""
    from rgm_scene.cli import benchmark_main

    root, ckpt, _ = tiny_setup
    rng = np.random.default_rng(seed)
    data = _fuzzed_root(rng, root, tmp_path / "root")
    for method in ("rgm", "fpfh"):
        out = tmp_path / method
        code, _, err = run_main(benchmark_main, ["--split", "Synth3DMatch", "--data-root", data, "--checkpoint", ckpt,
                                                 "--method", method, "--out", out, "--no-progress", "--device",
                                                 "cpu", "--num-workers", "0"], capsys)
        assert code == 0, err
        res = assert_summary_matches_rows(out)
        assert len(res["per_num_corr"]["50" if method == "rgm" else next(iter(res["per_num_corr"]))]["per_scene"]) == 2


def test_benchmark_counts_low_confidence_and_strict_fails_on_it(tiny_setup, tmp_path, capsys, monkeypatch):
    """results.json counts the 'low' rows per setting; --strict exits 1 in one line when there is one,
    after writing the files, and 0 when there is none."""
    import json

    from rgm_scene import confidence
    from rgm_scene.cli import benchmark_main

    root, ckpt, _ = tiny_setup

    def bench(out, *extra):
        return run_main(benchmark_main, ["--split", "Synth3DMatch", "--data-root", root, "--checkpoint", ckpt,
                                         "--out", out, "--no-progress", "--device", "cpu", "--num-workers", "0",
                                         "--max-pairs", "3", *extra], capsys)

    monkeypatch.setitem(confidence.RULE, "min_fitness", 2.0)   # a floor no result reaches: every pair low
    code, stdout, err = bench(tmp_path / "low", "--strict", "--quiet")
    assert_one_line_error(code, err, 1, "--strict", "low confidence", "3 of 3 pairs at 50", "3 of 3 pairs at 100")
    res = assert_summary_matches_rows(tmp_path / "low")
    assert [s["low_confidence"] for s in res["per_num_corr"].values()] == [3, 3]
    assert "Confidence low" in stdout
    code, _, err = bench(tmp_path / "low2")   # without --strict: the same files, exit 0
    assert code == 0, err
    for key, value in {"min_fitness": 0.0, "min_inlier_ratio": 0.0, "min_inlier_count": 0}.items():
        monkeypatch.setitem(confidence.RULE, key, value)   # no floor: every pair ok
    code, _, err = bench(tmp_path / "ok", "--strict")
    assert code == 0, err
    res = json.loads((tmp_path / "ok" / "results.json").read_text())
    assert [s["low_confidence"] for s in res["per_num_corr"].values()] == [0, 0]
