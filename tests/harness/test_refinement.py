"""ICP refinement in the harness: rgm+icp / fpfh+icp rows and outputs apart from the paper's,
pass_kept in every RGM row, rgm-register with and without --no-refine, one-line config errors."""
import json

import numpy as np
import pytest
import yaml

from harness_utils import QUIET, SPLIT, pair_rows, tiny_config_file
from rgm_scene.cli import benchmark_main, register_main
from rgm_scene.data.threedmatch import PairRecord, fragment_path, load_fragment
from rgm_scene.geometry import voxelize
from rgm_scene.benchmark import BenchmarkRequest, cache_path, run_benchmark
from rgm_scene.pipeline import PairOutput
from rgm_scene.refine import refine_icp



def test_rgm_and_rgm_icp_rows_and_outputs_stay_apart(setup, tmp_path):
    root, ckpt, cfg = setup
    kw = dict(checkpoint=ckpt, cfg=cfg, tau=0.0, max_pairs=2, **QUIET)
    plain = run_benchmark(BenchmarkRequest(SPLIT, root, tmp_path, method="rgm", **kw))
    refined = run_benchmark(BenchmarkRequest(SPLIT, root, tmp_path, method="rgm+icp", **kw))
    # one cache serves both: the refinement acts after it
    assert plain["stats"]["network_calls"] > 0 and refined["stats"]["network_calls"] == 0
    assert plain["method"] == "rgm" and plain["refine"] is None
    assert refined["method"] == "rgm+icp" and refined["refine"]["method"] == "icp"
    assert refined["refine"]["distances"] == cfg.icp_distances()
    # the paper's files stay where they were, the refined ones go under <out>/rgm+icp/
    assert json.loads((tmp_path / "results.json").read_text())["method"] == "rgm"
    assert json.loads((tmp_path / "rgm+icp" / "results.json").read_text())["method"] == "rgm+icp"
    assert "RGM+ICP" in (tmp_path / "rgm+icp" / "results.md").read_text()
    scene = "synth-test-000"
    for k in ("50", "100"):
        assert (tmp_path / "est_traj" / SPLIT / k / scene / "est.log").is_file()
        assert (tmp_path / "rgm+icp" / "est_traj" / SPLIT / k / scene / "est.log").is_file()
    rows = pair_rows(tmp_path)
    by = {m: {(r.i, r.j, r.num_corr): r for r in rows if r.method == m} for m in ("rgm", "rgm+icp")}
    assert len(by["rgm"]) == len(by["rgm+icp"]) == 2 * 2 and len(rows) == 8
    for key, r in by["rgm"].items():
        ref = by["rgm+icp"][key]
        assert "icp" not in r.seconds and "icp" in ref.seconds and "prealign" in r.seconds
        assert ref.IR == r.IR and ref.n_corr == r.n_corr          # same correspondences, refined transform
        assert (r.transform is None) == (ref.transform is None)
        # every RGM row says which test-time pass it used: the cached pair's
        pair, _ = PairOutput.from_npz(cache_path(tmp_path, PairRecord(r.scene, r.i, r.j, np.eye(4))))
        assert r.pass_kept == ref.pass_kept == pair.pass_kept and 1 <= pair.pass_kept <= pair.passes
    assert sum(plain["per_num_corr"]["50"]["pass_kept"].values()) == 2
    # an rgm+icp transform is refine_icp of the rgm row's RANSAC estimate on the voxelised fragments
    key, r = next((k, r) for k, r in by["rgm"].items() if r.transform is not None)
    src, tgt = (voxelize(load_fragment(fragment_path(root, r.scene, k)), cfg.data.voxel_size) for k in (r.j, r.i))
    T = refine_icp(src, tgt, np.reshape(r.transform, (4, 4)), cfg.icp_distances(),
                   cfg.matching.icp_max_iteration, cfg.data.voxel_size)
    np.testing.assert_allclose(np.reshape(by["rgm+icp"][key].transform, (4, 4)), T, atol=1e-9)
    assert not np.allclose(T, np.reshape(r.transform, (4, 4)), atol=1e-6)   # ICP did move it
    # a rerun of either label reuses its own rows only
    again = run_benchmark(BenchmarkRequest(SPLIT, root, tmp_path, method="rgm+icp", **kw))
    assert again["stats"]["rows_from_jsonl"] == 4 and again["stats"]["pairs_registered"] == 0


def test_fpfh_icp_has_its_own_label(setup, tmp_path):
    root, _, cfg = setup
    res = run_benchmark(BenchmarkRequest(SPLIT, root, tmp_path, method="fpfh+icp", cfg=cfg, max_pairs=1, **QUIET))
    assert res["method"] == "fpfh+icp" and res["tau"] is None
    rows = pair_rows(tmp_path)
    assert [r.method for r in rows] == ["fpfh+icp"] and "icp" in rows[0].seconds
    assert rows[0].pass_kept is None
    assert (tmp_path / "fpfh+icp" / "est_traj" / SPLIT / "all").is_dir()
    assert not (tmp_path / "results.json").exists()


def test_register_refines_unless_told_not_to(setup, tmp_path, capsys):
    root, ckpt, _ = setup
    src = root / "synth-test-000" / "cloud_bin_1.npy"
    tgt = root / "synth-test-000" / "cloud_bin_0.npy"
    args = [str(src), str(tgt), "--checkpoint", str(ckpt), "--tau", "0.0", "--device", "cpu"]
    register_main(args + ["--out", str(tmp_path / "icp")])
    said_icp = capsys.readouterr().out
    register_main(args + ["--out", str(tmp_path / "plain"), "--no-refine"])
    said_plain = capsys.readouterr().out
    icp = json.loads((tmp_path / "icp" / "summary.json").read_text())
    plain = json.loads((tmp_path / "plain" / "summary.json").read_text())
    assert icp["refine"] == "icp" and plain["refine"] == "none"
    assert "point-to-plane ICP" in said_icp and "--no-refine" in said_plain
    # the same RANSAC estimate underneath; without refinement it is the answer
    np.testing.assert_allclose(icp["transform_ransac"], plain["transform"], atol=1e-9)
    np.testing.assert_allclose(plain["transform_ransac"], plain["transform"], atol=0)
    np.testing.assert_allclose(np.loadtxt(tmp_path / "icp" / "transform.txt"), icp["transform"], atol=1e-9)
    assert icp["test_time_pass_kept"] in (1, 2)


@pytest.mark.parametrize("value", [[], [2, -1]])
def test_bad_icp_distances_are_one_line_errors(setup, tmp_path, capsys, value):
    root, _, _ = setup
    path = tiny_config_file(tmp_path, root)
    d = yaml.safe_load(path.read_text())
    d["matching"]["icp_distance_voxels"] = value
    path.write_text(yaml.safe_dump(d))
    with pytest.raises(SystemExit) as stop:
        benchmark_main(["--split", SPLIT, "--data-root", str(root), "--method", "fpfh+icp", "--config", str(path),
                        "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert stop.value.code == 1 and len(err.splitlines()) == 1 and "matching.icp_distance_voxels" in err
    assert not (tmp_path / "o").exists()
