"""Issue 13's usability items: the commands' logging (progress on stderr, results on stdout,
--quiet), the progress bars, rgm-register --show, and the speed benchmarks without ../shared."""
import logging

import pytest

from benchmark_scripts import load_script
from harness_utils import tiny_config_file
from rgm_scene.cli import benchmark_main, train_main
from rgm_scene.logs import PACKAGES, command_logging, level_of

SPLIT = "Synth3DMatch"


def test_command_logging_format_levels_and_cleanup(capsys):
    before = {name: (logging.getLogger(name).level, list(logging.getLogger(name).handlers)) for name in PACKAGES}
    with command_logging("prog"):
        logging.getLogger("rgm_scene.some.module").info("step 1 of 2")
        logging.getLogger("kpconv.other").warning("careful")
        logging.getLogger("rgm_scene.x").debug("not shown at INFO")
        logging.getLogger("elsewhere").warning("another package: not the command's to show")
    captured = capsys.readouterr()
    assert captured.err == "step 1 of 2\nprog: warning: careful\n" and captured.out == ""
    with command_logging("prog", level_of(quiet=True)):
        logging.getLogger("rgm_scene.x").info("hidden by --quiet")
        logging.getLogger("rgm_scene.x").error("shown")
    with command_logging("prog", level_of(verbose=True)):
        logging.getLogger("kpconv.x").debug("shown by --verbose")
    assert capsys.readouterr().err == "prog: error: shown\nprog: debug: shown by --verbose\n"
    # nothing is left behind: commands called in one process do not stack handlers
    assert before == {name: (logging.getLogger(name).level, list(logging.getLogger(name).handlers))
                      for name in PACKAGES}
    assert level_of() == logging.INFO


def test_quiet_and_verbose_exclude_each_other(capsys):
    with pytest.raises(SystemExit) as stop:
        benchmark_main(["--split", SPLIT, "--out", "nowhere", "--quiet", "--verbose"])
    err = capsys.readouterr().err.strip().splitlines()
    assert stop.value.code == 2 and len(err) == 1 and "--quiet" in err[0] and err[0].startswith("rgm-benchmark: error:")


def test_benchmark_prints_the_table_on_stdout_and_progress_on_stderr(setup, tmp_path, capsys):
    root, ckpt, cfg = setup
    args = ["--split", SPLIT, "--data-root", str(root), "--checkpoint", str(ckpt), "--device", "cpu",
            "--config", str(tiny_config_file(tmp_path, root)), "--out", str(tmp_path / "o"), "--max-pairs", "2"]
    benchmark_main(args + ["--no-progress"])
    first = capsys.readouterr()
    assert first.out.startswith(f"RGM on {SPLIT}") and "Seconds per pair" in first.out
    assert "inference: 2 pairs run, 0 from cache" in first.err and "RGM on" not in first.err
    benchmark_main(args + ["--quiet"])   # from the cache: the same table, nothing on stderr
    again = capsys.readouterr()
    assert again.err == "" and again.out.splitlines()[:3] == first.out.splitlines()[:3]


def test_train_prints_the_checkpoint_and_logs_epochs(setup, tmp_path, capsys):
    root, _, _ = setup
    cfg = tiny_config_file(tmp_path, root, train={"epochs": 1, "max_steps_per_epoch": 1})
    train_main(["--config", str(cfg)])
    captured = capsys.readouterr()
    assert captured.out == f"checkpoint: {tmp_path / 'train' / 'last.pt'}\n"
    (epoch_line,) = [line for line in captured.err.splitlines() if line.startswith("epoch=0 ")]
    assert "val_loss=" in epoch_line


def _recording_tqdm(monkeypatch, *modules):
    """Replace each module's ``tqdm`` by a tqdm that records the keyword arguments of every bar
    (one list for all of them, in the order the bars open)."""
    calls = []
    for module in modules:
        real = module.tqdm

        class Recorder(real):
            def __init__(self, *args, **kwargs):
                calls.append(kwargs)
                super().__init__(*args, **kwargs)
        monkeypatch.setattr(module, "tqdm", Recorder)
    return calls


def test_training_and_validation_bars_follow_progress_and_the_terminal(setup, tmp_path, monkeypatch):
    from rgm_scene import train as tr
    from rgm_scene import validation
    from rgm_scene.config import load_config

    root, _, _ = setup
    calls = _recording_tqdm(monkeypatch, tr, validation)
    cfg = load_config(tiny_config_file(tmp_path, root, train={"epochs": 1, "max_steps_per_epoch": 1}))
    tr.train(cfg, progress=True, log=lambda *_: None)
    # None: tqdm shows the bar only when stderr is a terminal (a log file gets no bar lines)
    assert [(c["desc"], c["disable"]) for c in calls] == [("epoch 0", None), ("validation", None)]
    calls.clear()
    tr.train(cfg, progress=False, overwrite=True, log=lambda *_: None)
    assert [(c["desc"], c["disable"]) for c in calls] == [("epoch 0", True), ("validation", True)]


def test_real_pairs_bar_follows_progress(setup, shared_3dmatch, tmp_path, monkeypatch):
    from rgm_scene import real_pairs as scoring

    _, ckpt, _ = setup
    real_pairs = load_script("real_pairs")
    # one real pair (the tiny checkpoint registers it in about a second)
    (tmp_path / "pairs").mkdir()
    (tmp_path / "pairs" / "redkitchen_0_5_regtr").symlink_to(shared_3dmatch / "pairs" / "redkitchen_0_5_regtr")
    (tmp_path / "benchmarks").symlink_to(shared_3dmatch / "benchmarks")
    calls = _recording_tqdm(monkeypatch, scoring)   # the bar is the library's score_real_pairs
    argv = ["--root", str(tmp_path), "--method", "rgm", "--checkpoint", str(ckpt), "--device", "cpu"]
    for kwargs, extra in (({}, []), ({"progress": False}, []), ({}, ["--no-progress"])):
        assert real_pairs.main(argv + extra, **kwargs) == 0
    assert [c["disable"] for c in calls] == [None, True, True]


def _record_windows(monkeypatch):
    """open3d.visualization.draw_geometries replaced by a recorder: the geometry lists it got."""
    import open3d as o3d

    windows = []
    monkeypatch.setattr(o3d.visualization, "draw_geometries", lambda geometries, **kw: windows.append(geometries))
    return windows


def test_show_without_a_display_fails_before_any_work(tmp_path, monkeypatch, capsys):
    from rgm_scene.cli import register_main

    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    windows = _record_windows(monkeypatch)
    # the inputs do not even exist: the display is checked first
    with pytest.raises(SystemExit) as stop:
        register_main([str(tmp_path / "src.npy"), str(tmp_path / "tgt.npy"), "--out", str(tmp_path / "o"), "--show"])
    err = capsys.readouterr().err.strip().splitlines()
    assert stop.value.code == 2 and len(err) == 1, err
    assert err[0].startswith("rgm-register: error: argument --show: no display") and "DISPLAY" in err[0]
    assert windows == [] and not (tmp_path / "o").exists()


def test_show_draws_the_aligned_pair_and_one_line_per_correspondence(setup, tmp_path, monkeypatch, capsys):
    import json

    import numpy as np
    import open3d as o3d
    from scipy.spatial import cKDTree

    from rgm_scene.cli import register_main
    from rgm_scene.data.threedmatch import load_fragment
    from rgm_scene.geometry import apply_transform
    from rgm_scene.register import SRC_COLOUR, TGT_COLOUR

    root, ckpt, cfg = setup
    monkeypatch.setenv("DISPLAY", ":99")
    windows = _record_windows(monkeypatch)
    src_file, tgt_file = root / "synth-test-000" / "cloud_bin_1.npy", root / "synth-test-000" / "cloud_bin_0.npy"
    out = tmp_path / "o"
    register_main([str(src_file), str(tgt_file), "--checkpoint", str(ckpt), "--out", str(out), "--tau", "0.0",
                   "--device", "cpu", "--show"])
    printed = capsys.readouterr().out
    assert "correspondences; transform (src -> tgt, RANSAC + point-to-plane ICP at" in printed
    assert f"written to {out}/transform.txt" in printed
    for name in ("transform.txt", "aligned_src.ply", "correspondences.csv", "alignment.png"):
        assert (out / name).stat().st_size > 0   # the PNG stays: --show adds the window
    (geometries,) = windows
    src, tgt, lines = geometries
    assert isinstance(src, o3d.geometry.PointCloud) and isinstance(tgt, o3d.geometry.PointCloud)
    assert isinstance(lines, o3d.geometry.LineSet)
    summary = json.loads((out / "summary.json").read_text())
    T = np.loadtxt(out / "transform.txt")
    csv = np.loadtxt(out / "correspondences.csv", delimiter=",", skiprows=1, ndmin=2)
    k = summary["n_correspondences"]
    assert k >= 3 and len(lines.lines) == k == len(csv)
    ends = np.asarray(lines.points)
    pairs = np.asarray(lines.lines)
    assert np.array_equal(pairs, np.stack([np.arange(k), np.arange(k) + k], 1))
    # line ends: the source end transformed by T, the target end where it was
    assert np.allclose(ends[:k], apply_transform(csv[:, :3], T), atol=1e-4)
    assert np.allclose(ends[k:], csv[:, 3:6], atol=1e-4)
    # the clouds are the voxelised ones the network saw, the source already moved into the target's
    # frame: each shown point lies within a voxel diagonal of the transformed (or target) input
    diagonal = cfg.data.voxel_size * 3 ** 0.5
    shown_src, shown_tgt = np.asarray(src.points), np.asarray(tgt.points)
    assert len(shown_src) == summary["n_src_points"] and len(shown_tgt) == summary["n_tgt_points"]
    moved = apply_transform(load_fragment(src_file, dtype=np.float64), T)
    assert cKDTree(moved).query(shown_src)[0].max() <= diagonal
    assert cKDTree(load_fragment(tgt_file, dtype=np.float64)).query(shown_tgt)[0].max() <= diagonal
    assert np.allclose(np.asarray(src.colors), SRC_COLOUR) and np.allclose(np.asarray(tgt.colors), TGT_COLOUR)


def test_show_alignment_colours_the_lines_by_their_residual(monkeypatch):
    import numpy as np

    from rgm_scene.register import INLIER_COLOUR, OUTLIER_COLOUR, show_alignment

    windows = _record_windows(monkeypatch)
    tgt = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    corr_src = tgt + np.array([[0.0, 0, 0], [0.05, 0, 0], [0, 0.5, 0]])   # metres off: inlier, inlier, outlier
    geometries = show_alignment(corr_src, tgt, corr_src, tgt, inlier_distance=0.1, title="t")
    assert windows == [geometries]
    assert np.allclose(np.asarray(geometries[2].colors), [INLIER_COLOUR, INLIER_COLOUR, OUTLIER_COLOUR])


def test_common_pair_and_json(tmp_path, capsys):
    import json

    import numpy as np

    from benchmarks._common import real_or_generated_pair, write_json

    src, tgt, desc = real_or_generated_pair(tmp_path / "nothing", "redkitchen_0_5_regtr", samples=20)
    again = real_or_generated_pair(tmp_path / "nothing", "redkitchen_0_5_regtr", samples=20)
    assert desc.startswith("generated room-corner pair") and str(tmp_path / "nothing") in desc
    assert src.dtype == tgt.dtype == np.float32 and src.shape[1] == tgt.shape[1] == 3
    assert np.array_equal(src, again[0]) and np.array_equal(tgt, again[1])   # deterministic
    write_json(tmp_path / "deep" / "r.json", {"a": 1})
    write_json(None, {"never": "written"})
    assert json.loads((tmp_path / "deep" / "r.json").read_text()) == {"a": 1}
    assert capsys.readouterr().out == f"wrote {tmp_path / 'deep' / 'r.json'}\n"


def test_perf_kpconv_ops_runs_without_the_shared_data(tmp_path, monkeypatch, capsys):
    import json

    monkeypatch.setenv("RGM_SHARED_3DMATCH", str(tmp_path / "no_shared"))
    ops = load_script("perf_kpconv_ops")
    out = tmp_path / "ops.json"
    assert ops.main(["--quick", "--repeats", "1", "--scale", "0.002", "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    (line,) = [x for x in printed.splitlines() if x.startswith("data: ")]
    assert "generated full-resolution room-corner pair" in line and "generated room-corner pair" in line
    assert str(tmp_path / "no_shared") in line
    res = json.loads(out.read_text())
    assert res["data"].startswith("generated") and res["pyramid_data"].startswith("generated")
    assert len(res["rows"]) == 2 + 2 + 8 and res["kpfcn_forward_s"] is not None


def test_perf_local_frames_runs_and_both_paths_agree(tmp_path, monkeypatch, capsys):
    import json

    monkeypatch.setenv("RGM_SHARED_3DMATCH", str(tmp_path / "no_shared"))
    bench = load_script("perf_local_frames")
    out = tmp_path / "frames.json"
    assert bench.main(["--voxel", "0.2", "--width", "4", "--repeats", "1", "--json", str(out)]) == 0
    assert "generated room-corner pair" in capsys.readouterr().out
    res = json.loads(out.read_text())
    assert [r["table"] for r in res["tables"]][:2] == ["neighbours L0", "neighbours L1"] and len(res["tables"]) == 7
    assert all(r["numba_s"] > 0 and r["torch_s"] > 0 and r["agree"] > 0.95 for r in res["tables"])
    assert res["forward_plain_s"] > 0 and res["forward_local_frames_s"] > 0
    with pytest.raises(SystemExit):
        bench.main(["--voxel", "0"])


def test_perf_train_paper_pair_runs_without_the_shared_data(tmp_path, monkeypatch):
    monkeypatch.setenv("RGM_SHARED_3DMATCH", str(tmp_path / "no_shared"))
    perf_train = load_script("perf_train")
    res = perf_train.bench_paper_pair(workers=0, samples=16)
    assert res["data"].startswith("generated room-corner pair")
    assert res["kpfcn_forward_s"] > 0 and res["whole_pair_s"] > 0


def test_perf_gpu_quick_runs_on_cpu(tmp_path, monkeypatch, capsys):
    import json

    monkeypatch.setenv("RGM_SHARED_3DMATCH", str(tmp_path / "no_shared"))
    perf_gpu = load_script("perf_gpu")
    out = tmp_path / "gpu.json"
    assert perf_gpu.main(["--device", "cpu", "--quick", "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "\ndevice cpu: CPU" in "\n" + printed and "every backend's tables equal numba's" in printed
    res = json.loads(out.read_text())
    assert res["device"] == "cpu" and res["quick"] and res["data"].startswith("generated room-corner pair")
    assert [r["config"] for r in res["training"]] == ["synthmatch.yaml", "3dmatch.yaml"]
    assert all(r["steps_per_s"] > 0 and r["neighbor_backend_on_device"] == "numba" for r in res["training"])
    assert res["pair"]["whole_pair_s"] > 0 and res["pair"]["passes"] >= 1
    n = res["neighbors"]
    assert n["differences"] == [] and len(n["searches"]) == 10
    assert {"numba", "torch"} <= set(n["pyramid"]) and n["pyramid"]["torch"]["backend_taken"] == "torch"


@pytest.mark.skipif(__import__("torch").cuda.is_available(), reason="CUDA is present here")
def test_perf_gpu_refuses_cuda_without_it(capsys):
    perf_gpu = load_script("perf_gpu")
    assert perf_gpu.main(["--device", "cuda", "--json", "never.json"]) == 2
    cap = capsys.readouterr()
    assert cap.out == "" and len(cap.err.strip().splitlines()) == 1
    assert cap.err.startswith("perf_gpu.py: error: --device cuda:") and "CUDA is not available" in cap.err
