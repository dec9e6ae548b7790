"""benchmarks.merge_scene_runs: a split's summary from one-scene runs equals one run over every scene."""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from benchmarks.merge_scene_runs import main as merge_main
from rgm_scene.benchmark import BenchmarkRequest, run_benchmark, run_per_scene_checkpoints
from rgm_scene.benchmark.merge import merge_scene_runs

REPO = Path(__file__).resolve().parents[2]
COMPARED = ("RR", "RR_pair_averaged", "FMR", "IR", "IR_pair_averaged", "per_scene", "RR_ci", "n_pairs", "n_pairs_all")


def _one_scene_root(root, scene, dst):
    (dst / "3DMatch").mkdir(parents=True)
    (dst / "3DMatch" / scene).symlink_to(root / "3DMatch" / scene, target_is_directory=True)
    return dst


@pytest.fixture(scope="module")
def runs(two_folds, tmp_path_factory):
    """One --checkpoint-per-scene run per scene, and the plain run of both scenes (same weights)."""
    ckpt, root, fold_a, fold_b = two_folds
    tmp = tmp_path_factory.mktemp("merge")
    scene_runs = {}
    for scene in ("scene-a", "scene-b"):
        lists = _one_scene_root(root, scene, tmp / "lists" / scene)
        req = BenchmarkRequest("3DMatch", lists, tmp / scene, num_corr=[50, 100], device="cpu", progress=False,
                               fragments_root=root)
        run_per_scene_checkpoints(req, [fold_a, fold_b])
        scene_runs[scene] = tmp / scene
    plain = run_benchmark(BenchmarkRequest("3DMatch", root, tmp / "plain", checkpoint=ckpt, num_corr=[50, 100],
                                           device="cpu", progress=False))
    return root, scene_runs, plain, tmp


def test_merged_scene_runs_equal_one_run_of_every_scene(runs):
    root, scene_runs, plain, tmp = runs
    merged = merge_scene_runs("3DMatch", root, [scene_runs["scene-b"], scene_runs["scene-a"]])
    assert merged["n_pairs_all"] == plain["n_pairs_all"] == 5
    assert merged["scenes_missing"] == []
    assert list(merged["checkpoint_per_scene"]) == ["scene-a", "scene-b"]   # the lists' order
    assert merged["checkpoint_per_scene"]["scene-b"].endswith("fold_b.pt")
    for k in ("50", "100"):
        for key in COMPARED:
            assert merged["per_num_corr"][k][key] == plain["per_num_corr"][k][key], (k, key)
    # a plain run's folder merges as well, alone: the same summary as its own
    alone = merge_scene_runs("3DMatch", root, [tmp / "plain"])
    assert alone["per_num_corr"]["50"]["per_scene"] == plain["per_num_corr"]["50"]["per_scene"]


def test_fpfh_scene_runs_merge_without_a_checkpoint(runs, two_folds):
    """FPFH loads no checkpoint: its one-scene runs merge to the plain FPFH run of both scenes, and
    a run at another voxel is refused (the voxel is part of the rows' identity)."""
    from rgm_scene.config import Config

    root, _, _, tmp = runs
    ckpt = two_folds[0]
    fpfh = lambda lists, out, cfg=None: run_benchmark(BenchmarkRequest(   # noqa: E731
        "3DMatch", lists, tmp / out, method="fpfh", device="cpu", progress=False, fragments_root=root, cfg=cfg))
    plain = fpfh(root, "fpfh_plain")
    assert plain["checkpoint"] is None
    # the CLI always passes --checkpoint's default; an FPFH run reads it not, so names it not
    named = run_benchmark(BenchmarkRequest("3DMatch", root, tmp / "fpfh_named", method="fpfh", checkpoint=ckpt,
                                           device="cpu", progress=False, fragments_root=root))
    assert named["checkpoint"] is None
    for scene in ("scene-a", "scene-b"):
        fpfh(tmp / "lists" / scene, f"fpfh_{scene}")
    merged = merge_scene_runs("3DMatch", root, [tmp / "fpfh_scene-b", tmp / "fpfh_scene-a"])
    assert merged["method"] == "fpfh" and merged["checkpoint_sha256"] == {}
    assert merged["checkpoint_per_scene"] == {"scene-a": None, "scene-b": None}
    for key in COMPARED:
        assert merged["per_num_corr"]["all"][key] == plain["per_num_corr"]["all"][key], key
    coarse = Config()
    coarse.data.voxel_size = 2 * coarse.data.voxel_size
    fpfh(tmp / "lists" / "scene-b", "fpfh_coarse_b", coarse)
    with pytest.raises(ValueError, match="differs from .* in identity"):
        merge_scene_runs("3DMatch", root, [tmp / "fpfh_scene-a", tmp / "fpfh_coarse_b"])


def test_missing_scene_is_refused_unless_partial_and_then_named(runs):
    root, scene_runs, plain, _ = runs
    with pytest.raises(ValueError, match="1 of 2 scenes of 3DMatch are in no run: scene-b"):
        merge_scene_runs("3DMatch", root, [scene_runs["scene-a"]])
    part = merge_scene_runs("3DMatch", root, [scene_runs["scene-a"]], allow_partial=True)
    assert part["scenes_missing"] == ["scene-b"]
    assert part["n_pairs_all"] == 3
    assert part["per_num_corr"]["50"]["per_scene"]["scene-a"] == plain["per_num_corr"]["50"]["per_scene"]["scene-a"]


def test_overlapping_differing_and_incomplete_runs_are_refused(runs, two_folds):
    root, scene_runs, _, tmp = runs
    _, _, fold_a, fold_b = two_folds
    with pytest.raises(ValueError, match="scene scene-a is in two runs"):
        merge_scene_runs("3DMatch", root, [scene_runs["scene-a"], tmp / "plain"])
    lists = tmp / "lists" / "scene-b"
    other = BenchmarkRequest("3DMatch", lists, tmp / "b_rotated", num_corr=[50, 100], device="cpu", progress=False,
                             fragments_root=root, rotate=3)
    run_per_scene_checkpoints(other, [fold_a, fold_b])
    with pytest.raises(ValueError, match="differs from .* in rotate"):
        merge_scene_runs("3DMatch", root, [scene_runs["scene-a"], tmp / "b_rotated"])
    short = BenchmarkRequest("3DMatch", lists, tmp / "b_short", num_corr=[50, 100], device="cpu", progress=False,
                             fragments_root=root, max_pairs=1)
    run_per_scene_checkpoints(short, [fold_a, fold_b])
    with pytest.raises(ValueError, match="1 official pairs have no row at num_corr 50 .*scene-b"):
        merge_scene_runs("3DMatch", root, [scene_runs["scene-a"], tmp / "b_short"])
    with pytest.raises(ValueError, match="is a run of 3DMatch, not 3DLoMatch"):
        merge_scene_runs("3DLoMatch", root, [scene_runs["scene-a"]])
    with pytest.raises(FileNotFoundError, match="results.json not found"):
        merge_scene_runs("3DMatch", root, [tmp / "lists"])


def test_cli_prints_the_tables_and_writes_only_a_new_folder(runs, capsys):
    root, scene_runs, plain, tmp = runs
    args = ["--split", "3DMatch", "--benchmark-root", str(root), "--runs", str(scene_runs["scene-a"]),
            str(scene_runs["scene-b"])]
    assert merge_main(args + ["--out", str(tmp / "merged")]) == 0
    printed = capsys.readouterr().out
    assert "RGM on 3DMatch" in printed and "scene-b" in printed and "PARTIAL" not in printed
    written = json.loads((tmp / "merged" / "results.json").read_text())
    assert written["per_num_corr"]["100"]["RR"] == plain["per_num_corr"]["100"]["RR"]
    with pytest.raises(SystemExit):
        merge_main(args + ["--out", str(tmp / "merged")])
    assert "exists and is not empty" in capsys.readouterr().err
    assert merge_main(args[:-1] + []) == 1
    assert "scene-b" in capsys.readouterr().err


def test_scene_by_scene_script_keeps_each_scene_and_skips_kept_ones(runs, two_folds, tmp_path):
    root, _, plain, _ = runs
    _, _, fold_a, fold_b = two_folds
    script = REPO / "scripts" / "scene_by_scene.sh"
    env = dict(os.environ, RGM_BENCHMARK=str(Path(sys.executable).parent / "rgm-benchmark"))
    cmd = [str(script), "3DMatch", str(root), str(tmp_path / "records"), str(tmp_path / "work"),
           "--fragments-root", str(root), "--checkpoint-per-scene", str(fold_a), str(fold_b),
           "--num-corr", "50", "100", "--device", "cpu", "--no-progress"]
    first = subprocess.run(cmd, env=env, capture_output=True, text=True)
    assert first.returncode == 0, first.stderr
    kept = sorted(p.name for p in (tmp_path / "records").iterdir())
    assert kept == ["scene-a", "scene-b"]
    assert (tmp_path / "records" / "scene-b" / "est_traj" / "3DMatch" / "50" / "scene-b" / "est.log").is_file()
    merged = merge_scene_runs("3DMatch", root, [tmp_path / "records" / s for s in kept])
    for k in ("50", "100"):
        for key in COMPARED:
            assert merged["per_num_corr"][k][key] == plain["per_num_corr"][k][key], (k, key)
    again = subprocess.run(cmd, env=env, capture_output=True, text=True)
    assert again.returncode == 0, again.stderr
    assert again.stdout.count("skipped") == 2 and "->" not in again.stdout
    bad = subprocess.run([str(script), "3DMatch", str(tmp_path)], env=env, capture_output=True, text=True)
    assert bad.returncode == 2 and "usage" in bad.stderr


def test_frame_accuracy_splits_the_runs_counted_pairs(runs, capsys):
    """benchmarks/frame_accuracy.py --runs reads the records merge_scene_runs reads: its two parts
    hold every counted pair of the merged summary, with the same successes."""
    import re

    from benchmark_scripts import load_script

    root, scene_runs, plain, _ = runs
    mod = load_script("frame_accuracy")
    args = ["--benchmark-root", str(root), "--fragments-root", str(root), "--split", "3DMatch",
            "--runs", str(scene_runs["scene-a"]), str(scene_runs["scene-b"])]
    with pytest.raises(SystemExit):
        mod.main(args)   # the runs hold two num_corr settings
    assert "--num-corr: choose one of the runs' settings 50, 100" in capsys.readouterr().err
    assert mod.main(args + ["--num-corr", "100"]) == 0
    got = re.search(r"within 10 deg: (\d+) pairs, RR ([\d.]+|nan) %; none: (\d+) pairs, RR ([\d.]+|nan) %\. "
                    r"Failures with such a start: (\d+) kept a wrong turn \((\d+) of them the pair as given\), "
                    r"(\d+) lost at the right turn",
                    capsys.readouterr().out)
    assert got, "no failure split printed"
    near, far = int(got[1]), int(got[3])
    summary = plain["per_num_corr"]["100"]
    assert near + far == summary["n_pairs"]
    rr = lambda n, s: 0.0 if n == 0 else n * float(s) / 100.0   # noqa: E731
    successes = rr(near, got[2]) + rr(far, got[4])
    assert successes == pytest.approx(summary["RR_pair_averaged"] * summary["n_pairs"])
    assert int(got[5]) + int(got[7]) == round(near - rr(near, got[2])) and int(got[6]) <= int(got[5])
    with pytest.raises(SystemExit):
        mod.main(args + ["--num-corr", "100", "--every", "2"])
    assert "leave --every at 1" in capsys.readouterr().err
