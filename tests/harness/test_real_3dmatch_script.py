"""benchmarks/real_3dmatch.py on a tiny hand-made root in the official layout (the real test set is
never needed): the completeness check, the --every subset lists and the tables of every row."""
import json

import pytest

from benchmark_scripts import load_script
from harness_utils import make_3dmatch_root
from rgm_scene.data.threedmatch import load_benchmark

PAIRS = ((0, 2), (0, 3), (1, 3), (0, 4), (2, 4))
SCENES = ("scene-a", "scene-b")


@pytest.fixture
def tiny_root(tmp_path):
    root = tmp_path / "root"
    for k, scene in enumerate(SCENES):
        make_3dmatch_root(root, scene=scene, n_fragments=5, pairs=PAIRS, splits=("3DMatch", "3DLoMatch"), seed=k)
    return root


def _main(script, root, out, ckpt, *flags) -> int:
    """real_3dmatch's main on the tiny root read in place, with RGM's tiny checkpoint."""
    return script.main(["--benchmark-root", str(root), "--fragments-root", str(root), "--out", str(out),
                        "--checkpoint", str(ckpt), *flags])


def _titles(page: str) -> list:
    """The method titles of the page's 3DMatch headline rows, in order."""
    return [ln.split(" | ")[2] for ln in page.splitlines() if ln.startswith("| 3DMatch |")]


@pytest.fixture
def script(monkeypatch):
    mod = load_script("real_3dmatch")
    monkeypatch.setattr(mod, "OFFICIAL", {s: (5, len(PAIRS), len(PAIRS)) for s in SCENES})
    return mod


def test_completeness_errors_name_what_is_missing(tiny_root, script, monkeypatch):
    script.check_complete(tiny_root, tiny_root, ("3DMatch", "3DLoMatch"))   # complete: no error
    official = load_script("real_3dmatch").OFFICIAL
    with pytest.raises(script.IncompleteData, match=r"no gt.log for 8 scene\(s\).*beyond the official 8.*433"):
        script.check_complete(tiny_root, tiny_root, ("3DMatch",), official)
    (tiny_root / "scene-b" / "cloud_bin_3.npy").unlink()
    (tiny_root / "3DLoMatch" / "scene-a" / "gt.info").unlink()
    with pytest.raises(script.IncompleteData) as exc:
        script.check_complete(tiny_root, tiny_root, ("3DMatch", "3DLoMatch"))
    msg = str(exc.value)
    assert "\n" not in msg and "3DLoMatch/scene-a: gt.info missing" in msg
    assert "1 of the 10 fragments missing" in msg and "scene-b/cloud_bin_3" in msg


def test_subset_lists_keep_every_nth_block_verbatim(tiny_root, script, tmp_path):
    sub = script.subset_lists(tiny_root, "3DMatch", 2, tmp_path / "out")
    full, part = load_benchmark(tiny_root, "3DMatch"), load_benchmark(sub, "3DMatch")
    assert [(r.scene, r.i, r.j) for r in part] == [(r.scene, r.i, r.j) for s in SCENES
                                                   for r in [x for x in full if x.scene == s][::2]]
    lines = (tiny_root / "3DMatch" / "scene-a" / "gt.log").read_bytes().splitlines(keepends=True)
    assert (sub / "3DMatch" / "scene-a" / "gt.log").read_bytes() == b"".join(lines[0:5] + lines[10:15] + lines[20:25])
    assert script.subset_lists(tiny_root, "3DMatch", 1, tmp_path / "out") == tiny_root


def test_script_runs_every_row(tiny_root, script, tiny_setup, tmp_path, capsys):
    _, ckpt, _ = tiny_setup
    out = tmp_path / "out"
    rc = _main(script, tiny_root, out, ckpt, "--every", "2", "--max-pairs", "4", "--fpfh-voxels", "0.1",
               "--rotate", "3", "--num-corr", "100", "--no-progress")
    assert rc == 0
    page = (out / "real_3dmatch.md").read_text()
    assert page == capsys.readouterr().out.rstrip("\n") + "\n"
    rows = [ln for ln in page.splitlines() if ln.startswith("| 3DMatch |") or ln.startswith("| 3DLoMatch |")]
    assert len(rows) == 2 * 2 * 2   # splits x (RGM, FPFH) x (original, rotated)
    assert sum("rotated (--rotate 3)" in r for r in rows) == 4 and sum("voxel 0.1 m" in r for r in rows) == 4
    assert "every 2th pair of each scene (gt.log order), then the first 4 pairs" in page and "**3DLoMatch: official RR % per scene**" in page
    stored = json.loads((out / "real_3dmatch.json").read_text())
    by_label = {(d["row"]["split"], d["label"]): d["results"] for d in stored}
    assert by_label[("3DMatch", "fpfh_voxel0.1_rotate3")]["identity"]["voxel_size"] == 0.1
    assert by_label[("3DMatch", "rgm_rotate3")]["rotate"] == 3 and by_label[("3DMatch", "rgm")]["rotate"] is None
    # every 2nd of 5 pairs per scene (3 per scene), then the first 4: scene-a's 3 and one of scene-b
    assert all(r["n_pairs_all"] == 4 for r in by_label.values())
    assert list(by_label[("3DLoMatch", "rgm")]["per_num_corr"]["100"]["per_scene"]) == list(SCENES)


def test_script_refuses_an_incomplete_set_before_any_work(tiny_root, script, tmp_path, capsys):
    (tiny_root / "scene-a" / "cloud_bin_0.npy").unlink()
    rc = script.main(["--benchmark-root", str(tiny_root), "--fragments-root", str(tiny_root),
                      "--out", str(tmp_path / "out"), "--methods", "fpfh"])
    err = capsys.readouterr().err
    assert rc == 1 and err.count("\n") == 1 and "scene-a/cloud_bin_0" in err
    assert not (tmp_path / "out").exists()


def test_sc2_rows_beside_ransac_share_the_folder_and_cache(tiny_root, script, tiny_setup, tmp_path, capsys):
    _, ckpt, _ = tiny_setup
    out = tmp_path / "out"
    rc = _main(script, tiny_root, out, ckpt, "--splits", "3DMatch", "--max-pairs", "3", "--fpfh-voxels", "0.1",
               "--orientations", "original", "--estimators", "ransac", "sc2", "--num-corr", "100",
               "--no-progress")
    assert rc == 0
    assert _titles(capsys.readouterr().out) == ["RGM", "RGM + SC2-PCR", "FPFH + RANSAC, voxel 0.1 m", "FPFH + SC2-PCR, voxel 0.1 m"]
    stored = json.loads((out / "real_3dmatch.json").read_text())
    by = {(d["label"], d["row"]["estimator"]): d["results"] for d in stored}
    assert by[("rgm", "sc2")]["method"] == "rgm-sc2" and by[("fpfh_voxel0.1", "sc2")]["method"] == "fpfh-sc2"
    assert by[("rgm", "ransac")]["stats"]["network_calls"] > 0
    assert by[("rgm", "sc2")]["stats"]["network_calls"] == 0   # the ransac row's inference cache
    assert (out / "3DMatch" / "rgm" / "rgm-sc2" / "results.json").is_file()
    assert (out / "3DMatch" / "fpfh_voxel0.1" / "fpfh-sc2" / "results.json").is_file()


def test_heading_rows_get_their_own_folder_and_turn_about_y(tiny_root, script, tiny_setup, tmp_path, capsys):
    _, ckpt, _ = tiny_setup
    out = tmp_path / "out"
    rc = _main(script, tiny_root, out, ckpt, "--splits", "3DMatch", "--max-pairs", "2", "--methods", "fpfh",
               "--fpfh-voxels", "0.1", "--orientations", "rotated", "heading", "--rotate", "4", "--no-progress")
    assert rc == 0
    page = capsys.readouterr().out
    assert _titles(page) == ["FPFH + RANSAC, voxel 0.1 m, rotated (--rotate 4)",
                             "FPFH + RANSAC, voxel 0.1 m, heading-turned (--rotate 4 --rotate-about heading)"]
    assert "- heading-turned: " in page
    by = {d["label"]: d["results"] for d in json.loads((out / "real_3dmatch.json").read_text())}
    assert set(by) == {"fpfh_voxel0.1_rotate4", "fpfh_voxel0.1_heading4"}
    assert by["fpfh_voxel0.1_heading4"]["identity"]["rotate_about"] == "heading"
    assert "rotate_about" not in by["fpfh_voxel0.1_rotate4"]["identity"]
    # the heading row's ground truth differs from the original by a turn about y only
    original = load_benchmark(tiny_root, "3DMatch")[:2]
    turned = load_benchmark(out / "3DMatch" / "fpfh_voxel0.1_heading4" / "rotated_benchmark", "3DMatch")
    for a, b in zip(original, turned):
        R = b.transform[:3, :3] @ a.transform[:3, :3].T
        assert abs(R[1, 1] - 1) < 1e-9 and abs(R[0, 0] - 1) > 1e-6


def test_rotation_hypotheses_rows_get_their_own_folder_and_identity(tiny_root, script, tiny_setup, tmp_path, capsys):
    _, ckpt, _ = tiny_setup
    out = tmp_path / "out"
    rc = _main(script, tiny_root, out, ckpt, "--splits", "3DMatch", "--max-pairs", "1", "--methods", "rgm",
               "--orientations", "original", "--rotation-hypotheses", "1", "12", "--num-corr", "100",
               "--no-progress")
    assert rc == 0
    assert _titles(capsys.readouterr().out) == ["RGM", "RGM, 12 rotation hypotheses"]
    stored = json.loads((out / "real_3dmatch.json").read_text())
    by = {d["label"]: d["results"] for d in stored}
    assert set(by) == {"rgm", "rgm_hyp12"}
    assert by["rgm_hyp12"]["identity"]["matching"]["rotation_hypotheses"] == 12
    assert "rotation_hypotheses" not in by["rgm"]["identity"]["matching"]
    assert (out / "3DMatch" / "rgm_hyp12" / "results.json").is_file()


def test_manhattan_rows_moving_tgt_get_their_own_folder_and_identity(tiny_root, script, tiny_setup, tmp_path, capsys):
    _, ckpt, _ = tiny_setup
    out = tmp_path / "out"
    rc = _main(script, tiny_root, out, ckpt, "--splits", "3DMatch", "--max-pairs", "1", "--methods", "rgm",
               "--orientations", "original", "--rotation-hypotheses", "24", "--rotation-frame", "manhattan",
               "--moved-cloud", "tgt", "--num-corr", "100", "--no-progress")
    assert rc == 0
    assert _titles(capsys.readouterr().out) == ["RGM, 24 rotation hypotheses (Manhattan frames, moving tgt)"]
    (row,) = json.loads((out / "real_3dmatch.json").read_text())
    assert row["label"] == "rgm_hyp24_manhattan_movetgt"
    m = row["results"]["identity"]["matching"]
    assert (m["rotation_frame"], m["moved_cloud"], m["rotation_hypotheses"]) == ("manhattan", "tgt", 24)


@pytest.mark.parametrize("flags", [("--rotation-frame", "manhattan", "--rotation-hypotheses", "1", "12"),
                                   ("--moved-cloud", "tgt")])
def test_search_flags_without_their_rows_are_refused(tiny_root, script, tiny_setup, tmp_path, flags):
    _, ckpt, _ = tiny_setup
    with pytest.raises(SystemExit):
        _main(script, tiny_root, tmp_path / "out", ckpt, "--methods", "rgm", *flags)
    assert not (tmp_path / "out").exists()
