"""rgm-benchmark --checkpoint-per-scene: each scene scored by the checkpoint that never saw it."""
import json
from pathlib import Path

import pytest

from harness_utils import fold_checkpoint, make_3dmatch_root
from rgm_scene.benchmark import BenchmarkRequest, assign_checkpoints, run_benchmark, run_per_scene_checkpoints
from rgm_scene.checkpoint import load_checkpoint
from rgm_scene.cli import benchmark_main

REPO = Path(__file__).resolve().parents[2]


def test_each_scene_goes_to_the_checkpoint_that_never_saw_it(two_folds):
    _, _, fold_a, fold_b = two_folds
    assert assign_checkpoints([fold_b, fold_a], ["scene-a", "scene-b", "scene-a"]) == {
        "scene-a": fold_a, "scene-b": fold_b}


def test_merged_run_equals_one_model_scoring_every_pair(two_folds, tmp_path):
    # same weights in both fold files: the merged rows must be exactly one plain run's
    ckpt, root, fold_a, fold_b = two_folds
    req = BenchmarkRequest("3DMatch", root, tmp_path / "per_scene", num_corr=[50, 100], device="cpu", progress=False)
    merged = run_per_scene_checkpoints(req, [fold_a, fold_b])
    plain = run_benchmark(BenchmarkRequest("3DMatch", root, tmp_path / "plain", checkpoint=ckpt, num_corr=[50, 100],
                                           device="cpu", progress=False))
    assert merged["n_pairs_all"] == plain["n_pairs_all"] == 5
    assert merged["checkpoint_per_scene"] == {"scene-a": str(fold_a), "scene-b": str(fold_b)}
    assert len(merged["per_checkpoint_runs"]) == 2
    for k in ("50", "100"):
        m, p = merged["per_num_corr"][k], plain["per_num_corr"][k]
        for key in ("RR", "RR_pair_averaged", "FMR", "IR", "per_scene", "RR_ci", "n_pairs"):
            assert m[key] == p[key], (k, key)
    on_disk = json.loads((tmp_path / "per_scene" / "results.json").read_text())
    assert on_disk["per_num_corr"]["50"]["per_scene"].keys() == {"scene-a", "scene-b"}
    assert (tmp_path / "per_scene" / "est_traj" / "3DMatch" / "50" / "scene-b" / "est.log").is_file()
    # each sub-run saw only its own scenes, scored by its own checkpoint
    subs = [json.loads((tmp_path / "per_scene" / "per_checkpoint" / n / "results.json").read_text())
            for n in ("0_fold_a", "1_fold_b")]
    assert [list(s["per_num_corr"]["50"]["per_scene"]) for s in subs] == [["scene-a"], ["scene-b"]]
    assert [s["scored_on_trained_scenes"] for s in subs] == [[], []]


def test_every_subsets_each_scene_in_the_merged_and_the_plain_run(two_folds, tmp_path):
    # scene-a's 3 pairs keep (0, 2) and (1, 3), scene-b's 2 keep (0, 2): every scene stays in the subset
    ckpt, root, fold_a, fold_b = two_folds
    want = [("scene-a", 0, 2), ("scene-a", 1, 3), ("scene-b", 0, 2)]
    merged = run_per_scene_checkpoints(BenchmarkRequest("3DMatch", root, tmp_path / "per_scene", num_corr=[50],
                                                        device="cpu", progress=False, every=2), [fold_a, fold_b])
    rc = benchmark_main(["--split", "3DMatch", "--data-root", str(root), "--checkpoint", str(ckpt), "--every", "2",
                         "--out", str(tmp_path / "plain"), "--num-corr", "50", "--device", "cpu", "--no-progress"])
    plain = json.loads((tmp_path / "plain" / "results.json").read_text())
    assert rc is None and merged["every"] == plain["every"] == 2
    assert merged["n_pairs_all"] == plain["n_pairs_all"] == 3
    # the merged folder has no pairs.jsonl of its own: its rows are the per-checkpoint runs'
    for runs in ([Path(d) for d in merged["per_checkpoint_runs"]], [tmp_path / "plain"]):
        rows = [json.loads(line) for d in runs for line in (d / "pairs.jsonl").read_text().splitlines()]
        assert sorted((r["scene"], r["i"], r["j"]) for r in rows) == want
    logged = (tmp_path / "per_scene" / "est_traj" / "3DMatch" / "50" / "scene-a" / "est.log").read_text()
    assert [line.split()[:2] for line in logged.splitlines()[::5]] == [["0", "2"], ["1", "3"]]
    m, p = merged["per_num_corr"]["50"], plain["per_num_corr"]["50"]
    assert all(m[key] == p[key] for key in ("RR", "FMR", "IR", "per_scene", "n_pairs"))


def test_every_below_one_is_refused_before_any_work(two_folds, tmp_path, capsys):
    ckpt, root, _, _ = two_folds
    with pytest.raises(ValueError, match="every must be a positive integer, got 0"):
        run_benchmark(BenchmarkRequest("3DMatch", root, tmp_path / "o", checkpoint=ckpt, device="cpu", every=0))
    with pytest.raises(SystemExit) as exc:
        benchmark_main(["--split", "3DMatch", "--data-root", str(root), "--out", str(tmp_path / "o"), "--every", "0"])
    assert exc.value.code == 2 and "--every" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_refusals_name_the_problem(two_folds, tmp_path):
    ckpt, root, fold_a, fold_b = two_folds
    both = fold_checkpoint(ckpt, tmp_path / "both.pt", ["scene-a", "scene-b"])
    none_seen = fold_checkpoint(ckpt, tmp_path / "other.pt", ["scene-z"])
    with pytest.raises(ValueError, match="scene-a was in the training of every checkpoint"):
        assign_checkpoints([fold_b, both], ["scene-a"])
    with pytest.raises(ValueError, match="scene-a is held out by 2 checkpoints"):
        assign_checkpoints([fold_a, none_seen], ["scene-a"])
    with pytest.raises(ValueError, match="records no training scenes"):
        assign_checkpoints([fold_a, fold_checkpoint(ckpt, tmp_path / "unrecorded.pt", [])], ["scene-a"])
    with pytest.raises(ValueError, match="two or more different checkpoints"):
        assign_checkpoints([fold_a, fold_a], ["scene-a"])
    out = tmp_path / "out"
    with pytest.raises(ValueError, match="scene-b was in the training of every checkpoint"):
        run_per_scene_checkpoints(BenchmarkRequest("3DMatch", root, out, device="cpu", progress=False), [fold_a, both])
    assert not out.exists()   # refused before any work


@pytest.mark.parametrize("extra, message", [
    (["--checkpoint", "{a}"], "not with --checkpoint"),
    (["--method", "fpfh"], "runs no network"),
    (["--allow-seen-scenes"], "not with --allow-seen-scenes"),
])
def test_cli_refuses_conflicting_flags(two_folds, tmp_path, capsys, extra, message):
    _, root, fold_a, fold_b = two_folds
    argv = ["--split", "3DMatch", "--data-root", str(root), "--out", str(tmp_path / "o"),
            "--checkpoint-per-scene", str(fold_a), str(fold_b)] + [e.format(a=fold_a) for e in extra]
    with pytest.raises(SystemExit) as exc:
        benchmark_main(argv)
    assert exc.value.code == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_cli_missing_checkpoint_is_named(two_folds, tmp_path, capsys):
    _, root, fold_a, _ = two_folds
    with pytest.raises(SystemExit):
        benchmark_main(["--split", "3DMatch", "--data-root", str(root), "--out", str(tmp_path / "o"),
                        "--checkpoint-per-scene", str(fold_a), str(tmp_path / "nope.pt")])
    err = capsys.readouterr().err
    assert "--checkpoint-per-scene: file not found" in err and "nope.pt" in err


def test_shipped_fold_checkpoints_hold_out_exactly_their_folds():
    """rgm_scene/checkpoints/real_fold_{A,B}.pt: each trained on the other fold's scenes only, so
    --checkpoint-per-scene gives every official test scene to its own fold's checkpoint."""
    from rgm_scene.checkpoint import trained_scenes
    from rgm_scene.data.real_folds import load_folds
    from rgm_scene.paths import default_checkpoint

    folds = load_folds(REPO / "configs" / "real_folds.yaml")
    ckpts = {f: default_checkpoint().parent / f"real_fold_{f}.pt" for f in folds.folds}
    every = [s for scenes in folds.folds.values() for s in scenes]
    for f, ck in ckpts.items():   # the SynthMatch rooms mixed into the training are no test scene
        assert [s for s in trained_scenes(ck) if s in every] == folds.training_scenes(f)
    chosen = assign_checkpoints(list(ckpts.values()), every)
    assert chosen == {s: ckpts[folds.fold_of(s)] for s in every}


def test_all_scenes_checkpoint_is_refused_on_every_official_test_scene(tmp_path):
    """rgm_scene/checkpoints/real_all.pt saw all 8 test scenes: any 3DMatch test pair is refused,
    before any work, unless forced (and then labelled)."""
    from rgm_scene.checkpoint import trained_scenes
    from rgm_scene.data.real_folds import load_folds
    from rgm_scene.paths import default_checkpoint

    ck = default_checkpoint().parent / "real_all.pt"
    folds = load_folds(REPO / "configs" / "real_folds.yaml")
    every = sorted(s for scenes in folds.folds.values() for s in scenes)
    assert trained_scenes(ck) == every
    for scene in (every[0], every[-1]):
        root = tmp_path / scene
        make_3dmatch_root(root, scene=scene)
        out = tmp_path / f"out_{scene}"
        with pytest.raises(ValueError, match=f"trained on 1 scene.*{scene}.*--allow-seen-scenes"):
            run_benchmark(BenchmarkRequest("3DMatch", root, out, checkpoint=ck, num_corr=[50], device="cpu",
                                           progress=False))
        assert not out.exists()


@pytest.mark.parametrize("name, config, step", [("real_fold_A", "real_fold_A_w32_mix", 3000),
                                                ("real_fold_B", "real_fold_B_w32_mix", 2000),
                                                ("real_all", "real_all_w32", 3000)])
def test_shipped_real_checkpoints_are_their_runs_at_the_chosen_step(name, config, step):
    """Each shipped real checkpoint carries exactly the config docs/real_training.md names for it,
    stopped at the step val chose, and the log beside it is that run's whole history (the
    checkpoint's own history its first rows)."""
    from rgm_scene.checkpoint import config_from_checkpoint
    from rgm_scene.config import load_config
    from rgm_scene.paths import default_checkpoint

    ck = load_checkpoint(default_checkpoint().parent / f"{name}.pt")
    assert config_from_checkpoint(ck) == load_config(REPO / "configs" / f"{config}.yaml")
    assert ck["step"] == step and "optimizer" not in ck
    log = default_checkpoint().parent / f"{name}_train_log.jsonl"
    rows = [json.loads(line) for line in log.read_text().splitlines()]
    assert [r["step"] for r in rows] == [500, 1000, 1500, 2000, 2500, 3000]
    assert rows[:step // 500] == ck["history"]
