"""benchmarks/ablate_loss.py and ablate_tau.py on the tiny SynthMatch data: arms, overrides, resume,
the refusal of another config, the real pairs (skipped with a reason when absent) and the intervals."""
import json

import pytest

from benchmark_scripts import load_script
from harness_utils import tiny_config_file
from rgm_scene.checkpoint import load_checkpoint
from rgm_scene.config import Config, ConfigError


def test_ablate_loss_arms():
    mod = load_script("ablate_loss")
    assert mod.arm_overrides("ce") == {"loss": {"type": "ce", "alpha": 0.5, "gamma": 0.0}}
    assert mod.arm_overrides("ot") == {"loss": {"type": "focal", "alpha": 0.25, "gamma": 2.0},
                                       "head": {"sinkhorn_slack": "ot"}}
    assert mod.arm_overrides("focal-ir0.15")["loss"] == {"type": "focal", "alpha": 0.25, "gamma": 2.0,
                                                         "ignore_radius": 0.15}
    assert mod.arm_overrides("ce-ir0")["loss"]["ignore_radius"] == 0.0
    for bad in ("sgd", "focal-ir", "focal-0.1", "focal-ir-1"):
        with pytest.raises(ValueError, match="unknown arm"):
            mod.arm_overrides(bad)


def test_ablate_loss_tiny_run(tiny_setup, tmp_path, capsys):
    root, _, _ = tiny_setup
    cfg = tiny_config_file(tmp_path, root, train={"epochs": 1, "max_steps_per_epoch": 1})
    mod = load_script("ablate_loss")
    out = tmp_path / "out"
    args = ["--config", str(cfg), "--out", str(out), "--arms", "ot", "focal-ir0", "--max-steps", "1",
            "--max-pairs", "1", "--num-corr", "50", "--real-root", str(tmp_path / "no_shared")]
    assert mod.main(args) == 0
    printed = capsys.readouterr().out
    assert "real 3DMatch pairs skipped: real pairs not found at" in printed
    res = json.loads((out / "ablate_loss.json").read_text())
    assert list(res["arms"]) == ["ot", "focal-ir0"]
    stored = {a: load_checkpoint(out / f"train_{a}" / "last.pt")["config"] for a in res["arms"]}
    assert stored["ot"]["head"]["sinkhorn_slack"] == "ot" and stored["ot"]["loss"]["ignore_radius"] == 0.3
    assert stored["focal-ir0"]["head"]["sinkhorn_slack"] == "rpm" and stored["focal-ir0"]["loss"]["ignore_radius"] == 0.0
    for arm in res["arms"].values():
        assert arm["step"] == 1 and arm["val"]["epoch"] == 0 and 0.0 <= arm["val"]["val_RR"] <= 1.0
        assert set(arm["test"]) == {"Synth3DMatch", "Synth3DLoMatch"}
        for split in arm["test"].values():
            assert "FMR_ci" in split["50"] and split["50"]["bootstrap"]["resamples"] == 1000
        assert "skipped" in arm["real_pairs"]
    table = (out / "ablate_loss.md").read_text()
    assert "| ot | 0 | 1 |" in table and "| focal-ir0 | Synth3DLoMatch | 50 |" in table
    assert "bootstrap interval over the 1 scenes" in table and table in printed

    # the same arguments again: every arm is finished, nothing is trained or inferred again
    before = {a: (out / f"train_{a}" / "last.pt").read_bytes() for a in res["arms"]}
    assert mod.main(args) == 0
    assert all((out / f"train_{a}" / "last.pt").read_bytes() == b for a, b in before.items())
    assert (out / "train_ot" / "train_log.jsonl").read_text().count("\n") == 1
    assert json.loads((out / "ablate_loss.json").read_text())["arms"] == res["arms"]
    capsys.readouterr()

    # another config in the same folders is refused by train, naming the key; a --set of a key
    # that the arm sets is refused before anything runs
    assert mod.main(args + ["--set", "loss.gt_match_radius=0.4"]) == 1
    assert "loss.gt_match_radius: 0.48 -> 0.4" in capsys.readouterr().err
    assert mod.main(args + ["--set", "loss.gamma=1"]) == 1
    assert "--set loss.gamma clashes with arm 'ot'" in capsys.readouterr().err
    assert all((out / f"train_{a}" / "last.pt").read_bytes() == b for a, b in before.items())


@pytest.mark.slow  # 7-11 s: the 7 real pairs through the tiny model
def test_ablate_loss_real_pairs(tiny_setup, shared_3dmatch, tmp_path, capsys):
    root, _, _ = tiny_setup
    cfg = tiny_config_file(tmp_path, root, train={"epochs": 1, "max_steps_per_epoch": 1})
    mod = load_script("ablate_loss")
    out = tmp_path / "out"
    assert mod.main(["--config", str(cfg), "--out", str(out), "--arms", "ce", "--max-steps", "1",
                     "--max-pairs", "1", "--num-corr", "50", "--splits", "Synth3DMatch",
                     "--real-root", str(shared_3dmatch)]) == 0
    real = json.loads((out / "ablate_loss.json").read_text())["arms"]["ce"]["real_pairs"]
    assert real["n_pairs"] == 7 and real["official_counted"] == 6
    assert 0 <= real["registered"] <= 7 and 0 <= real["official_successes"] <= 6
    s = real["summary"]
    assert s["bootstrap"]["n_scenes"] == 7 and s["IR_ci"][0] <= s["IR"] <= s["IR_ci"][1]
    table = (out / "ablate_loss.md").read_text()
    assert f"| ce | {real['registered']}/7 | {real['official_successes']}/6 |" in table
    assert "bootstrap interval over the 7 pairs" in table


def test_real_pairs_script_without_the_data(tmp_path, capsys):
    mod = load_script("real_pairs")
    assert mod.main(["--root", str(tmp_path / "none")]) == 2
    assert "real pairs not found at" in capsys.readouterr().err
    with pytest.raises(FileNotFoundError, match="RGM_SHARED_3DMATCH"):
        mod.load_real_pairs(tmp_path / "none")


def test_ablate_loss_val_only(tiny_setup, tmp_path, capsys):
    root, _, _ = tiny_setup
    cfg = tiny_config_file(tmp_path, root, train={"epochs": 1, "max_steps_per_epoch": 1})
    mod = load_script("ablate_loss")
    out = tmp_path / "out"
    # no test split is read: a missing bench root is no error with --val-only
    assert mod.main(["--config", str(cfg), "--out", str(out), "--arms", "focal-ir0.2", "--max-steps", "1",
                     "--val-only", "--bench-root", str(tmp_path / "none"), "--set", "train.hard_match_every=0"]) == 0
    res = json.loads((out / "ablate_loss.json").read_text())
    arm = res["arms"]["focal-ir0.2"]
    assert "test" not in arm and "real_pairs" not in arm and arm["val"]["step"] == 1
    assert load_checkpoint(out / "train_focal-ir0.2" / "last.pt")["config"]["train"]["hard_match_every"] == 0
    assert "Test splits" not in (out / "ablate_loss.md").read_text()
    with pytest.raises(ConfigError):
        mod.arm_config(cfg, "focal", {"loss": {"type": "ce"}}, out, None, None)
    assert mod.main(["--config", str(cfg), "--out", str(out), "--bench-root", str(tmp_path / "none")]) == 1
    assert "test split folder(s) not found" in capsys.readouterr().err


def test_ablate_tau_prints_the_intervals(tiny_setup, tmp_path, capsys):
    root, ckpt, _ = tiny_setup
    mod = load_script("ablate_tau")
    out = tmp_path / "tau"
    mod.main(["--split", "Synth3DLoMatch", "--data-root", str(root), "--checkpoint", str(ckpt), "--out", str(out),
              "--taus", "0.3", "0.7", "--num-corr", "50", "--max-pairs", "2", "--device", "cpu"])
    rows = json.loads((out / "ablate_tau.json").read_text())
    assert [r["tau"] for r in rows] == [0.3, 0.7] and rows[1]["network_calls"] == 0
    for r in rows:  # one tiny scene: no interval over scenes, and the table says why
        assert r["FMR_ci"] is None and r["RR_ci"] is None and r["bootstrap"]["n_scenes"] == 1
    table = (out / "ablate_tau.md").read_text()
    assert "95 % percentile bootstrap interval over the 1 scenes" in table and "fewer than 2 scenes" in table
    assert table in capsys.readouterr().out and (out / "ablate_tau.png").stat().st_size > 0


def test_ablate_icp_refines_one_cache_per_schedule(tiny_setup, tmp_path, capsys):
    import numpy as np

    root, ckpt, cfg = tiny_setup
    mod = load_script("ablate_icp")
    out = tmp_path / "icp"
    assert mod.main(["--split", "Synth3DMatch", "--data-root", str(root), "--checkpoint", str(ckpt), "--out", str(out),
                     "--schedules", "6,3,1.5", "2,1", "--num-corr", "50", "--max-pairs", "2", "--device", "cpu"]) == 0
    rows = json.loads((out / "ablate_icp.json").read_text())
    assert [r["schedule"] for r in rows] == ["RANSAC only (rgm)", "6,3,1.5", "2,1"]
    v = cfg.data.voxel_size
    np.testing.assert_allclose(rows[1]["distances_m"], [6 * v, 3 * v, 1.5 * v])
    np.testing.assert_allclose(rows[2]["distances_m"], [2 * v, v])
    assert rows[0]["distances_m"] is None and rows[0]["icp_s"] is None and rows[2]["icp_s"] > 0
    # the last schedule's rows are what <out>/rgm+icp/results.json holds, from the one rgm cache
    stored = json.loads((out / "rgm+icp" / "results.json").read_text())
    assert stored["refine"]["distances"] == rows[2]["distances_m"] and stored["stats"]["network_calls"] == 0
    assert (out / "ablate_icp.md").read_text() in capsys.readouterr().out


@pytest.mark.parametrize("bad", ["2,x", "1,2", "0", "-1,0.5"])
def test_ablate_icp_refuses_a_bad_schedule(bad, capsys):
    mod = load_script("ablate_icp")
    with pytest.raises(SystemExit):
        mod.main(["--out", "unused", "--schedules", bad])
    assert "schedule" in capsys.readouterr().err


def test_ablate_tau_runs_on_the_val_folders(tiny_setup, tmp_path):
    root, ckpt, _ = tiny_setup
    val = tmp_path / "val_bench"
    assert load_script("val_benchmark").main(["--data-root", str(root), "--out", str(val)]) == 0
    out = tmp_path / "tau"
    load_script("ablate_tau").main(["--split", "Synth3DMatch", "--data-root", str(tmp_path / "unused"),
                              "--benchmark-root", str(val), "--fragments-root", str(root),
                              "--checkpoint", str(ckpt), "--out", str(out), "--taus", "0.7",
                              "--num-corr", "50", "--max-pairs", "1", "--device", "cpu"])
    stored = json.loads((out / "results.json").read_text())
    assert stored["benchmark_root"] == str(val) and stored["fragments_root"] == str(root)
    assert all(r["scene"].startswith("synth-val-") for r in
               (json.loads(line) for line in (out / "pairs.jsonl").read_text().splitlines()))


def test_orientation_dependence_turns_both_clouds_alike(tiny_setup, tmp_path, capsys, monkeypatch):
    """benchmarks/orientation_dependence.py: three poses, the first the identity, all rotations; an
    estimate that is the truth in the turned frame counts as registered for every pose (the turn is
    taken back); and a tiny run's table, never written over."""
    from types import SimpleNamespace

    import numpy as np
    from scipy.spatial.transform import Rotation

    from rgm_scene.benchmark.context import load_pair
    from rgm_scene.data.threedmatch import load_benchmark

    mod = load_script("orientation_dependence")
    poses = mod.turns(3)
    assert list(poses)[0] == "as given" and np.array_equal(poses["as given"], np.eye(3))
    for R in poses.values():
        assert np.allclose(R @ R.T, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)
    root, ckpt, _ = tiny_setup
    val = tmp_path / "val_bench"
    assert load_script("val_benchmark").main(["--data-root", str(root), "--out", str(val)]) == 0
    capsys.readouterr()
    rec = next(r for r in load_benchmark(val, "Synth3DMatch") if r.j - r.i > 1)
    src, tgt = load_pair(root, rec)

    def truth_in_the_turned_frame(s_turned):
        R = Rotation.align_vectors(s_turned - s_turned.mean(0), src - src.mean(0))[0].as_matrix()
        M = np.eye(4)
        M[:3, :3] = R
        return M @ rec.transform @ np.linalg.inv(M)

    def fake_infer(model, s, t, cfg, device, guard=True):
        # infer's kept pass carries its estimate when a guard ran; else registered scores it
        est = SimpleNamespace(transform=truth_in_the_turned_frame(np.asarray(s, np.float64)))
        return SimpleNamespace(estimate=est if guard else None, s=np.asarray(s, np.float64))
    for guard in (True, False):
        with monkeypatch.context() as mp:
            mp.setattr(mod, "infer", lambda *args, g=guard: fake_infer(*args, guard=g))
            mp.setattr(mod, "score_pass", lambda out, m, seed, device: (0, truth_in_the_turned_frame(out.s)))
            assert all(mod.registered(None, Config(), rec, src, tgt, R) for R in poses.values())
    out = tmp_path / "orientation"
    assert mod.main(["--benchmark-root", str(val), "--fragments-root", str(root), "--split", "Synth3DMatch",
                     "--every", "4", "--checkpoint", str(ckpt), "--out", str(out)]) == 0
    import torch
    assert torch.is_grad_enabled()   # in-process: no global state left for later tests
    page = (out / "orientation.md").read_text()
    assert page == capsys.readouterr().out
    assert [ln.split(" | ")[0] for ln in page.splitlines() if ln.startswith("| as given") or
            ln.startswith("| both turned")] == ["| as given", "| both turned at random",
                                                 "| both turned 90 deg about the camera's y axis"]
    with pytest.raises(SystemExit):   # never over an earlier page
        mod.main(["--benchmark-root", str(val), "--fragments-root", str(root), "--split", "Synth3DMatch",
                  "--checkpoint", str(ckpt), "--out", str(out)])


def test_frame_accuracy_failure_split_by_hand():
    """failure_split on hand-made pairs of a turned run: the frame hypotheses are the octahedral
    group (both frames the identity), the run's motion M a turn of 40 deg about x."""
    import numpy as np

    from scipy.spatial.transform import Rotation

    from rgm_scene.report import PairRow
    from rgm_scene.rotation_groups import rotation_group

    def axis_angle_matrix(axis, angle):
        return Rotation.from_rotvec(axis * angle).as_matrix()
    mod = load_script("frame_accuracy")
    M = np.eye(4)
    M[:3, :3] = axis_angle_matrix(np.array([1.0, 0, 0]), np.radians(40))
    quarter = rotation_group(24)[5]                        # some 90 or 180 deg turn
    R_far = axis_angle_matrix(np.array([0, 0, 1.0]), np.radians(45))   # 45 deg from every hypothesis
    gts = [np.eye(3), np.eye(3), np.eye(3), np.eye(3), R_far, np.eye(3)]

    class Rec:
        def __init__(self, k, R):
            self.scene, self.i, self.j = "s", 0, k + 2
            self.transform = np.eye(4)
            self.transform[:3, :3] = R
    records = [Rec(k, R) for k, R in enumerate(gts)]
    motions = {(r.scene, r.i, r.j): M for r in records}

    def row(k, success, R_est_turned, rr="counted"):
        T = None
        if R_est_turned is not None:
            T = np.eye(4)
            T[:3, :3] = R_est_turned
            T = T.ravel().tolist()
        return PairRow("s", 0, k + 2, "rgm", 0.7, 100, 0.0, 0, rr, success, transform=T)
    turned = M[:3, :3]
    rows = [row(0, True, turned),                   # registered at the right turn
            row(1, False, turned @ quarter),        # a wrong hypothesis kept
            row(2, False, turned @ axis_angle_matrix(np.array([0, 1.0, 0]), np.radians(30))),   # off every start
            row(3, False, None),                    # no estimate
            row(4, False, turned),                  # no start near its truth (R_far)
            row(5, False, turned @ quarter, rr="adjacent")]   # not counted
    turns = [rotation_group(24)] * len(records)
    given = mod.run_turns(records, motions)
    starts = mod.search_starts(turns, given)
    assert all(s.shape == (25, 3, 3) for s in starts) and np.allclose(starts[0][-1], turned.T)
    f = mod.split_run(turns, records, rows, motions, 10.0)
    assert f["near"] == {"pairs": 4, "rr": 25.0} and f["far"] == {"pairs": 1, "rr": 0.0}
    assert (f["wrong_turn"], f["right_turn"], f["wrong_given"]) == (1, 2, 0)
    # the pair as given (the turned problem's identity) kept is a wrong turn too
    rows[2] = row(2, False, np.eye(3))
    f = mod.split_run(turns, records, rows, motions, 10.0)
    assert (f["wrong_turn"], f["right_turn"], f["wrong_given"]) == (2, 1, 1)


def test_frame_accuracy_finds_each_views_true_turn(tmp_path, capsys):
    """benchmarks/frame_accuracy.py on hand-made views of one room corner, each in its own random
    frame: the best of the 24 frame hypotheses is within a few degrees of every pair's gt rotation,
    the same hypotheses as the pipeline's (src = fragment j, tgt = fragment i)."""
    import numpy as np

    from harness_utils import make_3dmatch_root
    from rgm_scene.data.threedmatch import fragment_path, load_benchmark, load_fragment
    from rgm_scene.geometry import rotation_error_deg, voxelize
    from rgm_scene.manhattan import frame_hypotheses

    mod = load_script("frame_accuracy")
    make_3dmatch_root(tmp_path, n_fragments=4)
    records = load_benchmark(tmp_path, "3DMatch")
    err = mod.hypothesis_errors(mod.pair_turns(records, tmp_path, 0.05, 0.25, 10.0),
                                [r.transform[:3, :3] for r in records]).min(axis=1)
    assert len(err) == len(records) and err.max() < 5.0
    r = records[0]
    src, tgt = (voxelize(load_fragment(fragment_path(tmp_path, r.scene, k)), 0.05) for k in (r.j, r.i))
    assert np.isclose(err[0], min(rotation_error_deg(H, r.transform[:3, :3])
                                  for H in frame_hypotheses(src, tgt, 0.25, 10.0)), atol=1e-6)
    assert mod.main(["--benchmark-root", str(tmp_path), "--fragments-root", str(tmp_path), "--split", "3DMatch"]) == 0
    printed = capsys.readouterr().out
    assert f"3DMatch: {len(records)} pairs" in printed and "100.0 % within 5 deg" in printed
    with pytest.raises(SystemExit):
        mod.main(["--benchmark-root", str(tmp_path), "--fragments-root", str(tmp_path), "--split", "3DMatch",
                  "--near", "5"])
    assert "apply to --runs only" in capsys.readouterr().err
