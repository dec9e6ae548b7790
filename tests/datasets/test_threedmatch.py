"""3DMatch gt file readers/writers (rgm_scene.data.gt_files), pair lists, fragments, PairDataset and rgm_scene.geometry helpers."""
import json
import pickle
import shutil

import numpy as np
import pytest
import torch
import scipy.linalg
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from rgm_scene.config import AugmentConfig
from rgm_scene.data import gt_files as gtf
from rgm_scene.data import threedmatch as tm
from rgm_scene.geometry import (apply_transform, inverse_transform, orthonormalize,
                                random_rotation, rotation_error_deg, translation_error, voxelize)

# README table of shared/data/3dmatch: scene -> (N fragments, 3DMatch pairs, 3DLoMatch pairs).
OFFICIAL = {
    "7-scenes-redkitchen": (60, 506, 525),
    "sun3d-home_at-home_at_scan1_2013_jan_1": (60, 156, 289),
    "sun3d-home_md-home_md_scan9_2012_sep_30": (60, 208, 230),
    "sun3d-hotel_uc-scan3": (55, 226, 218),
    "sun3d-hotel_umd-maryland_hotel1": (57, 104, 158),
    "sun3d-hotel_umd-maryland_hotel3": (37, 54, 49),
    "sun3d-mit_76_studyroom-76-1studyroom2": (66, 292, 240),
    "sun3d-mit_lab_hj-lab_hj_tea_nov_2_2012_scan1_erika": (38, 77, 72),
}
HOTEL3 = "sun3d-hotel_umd-maryland_hotel3"


@pytest.fixture(scope="module")
def benchmarks(shared_3dmatch):
    root = shared_3dmatch / "benchmarks"
    return {s: tm.load_benchmark(root, s) for s in ("3DMatch", "3DLoMatch")}


# ---------------------------------------------------------------- real benchmark metadata

@pytest.mark.parametrize("split,col,total,nonconsec", [("3DMatch", 1, 1623, 1279), ("3DLoMatch", 2, 1781, 1726)])
def test_official_pair_counts(benchmarks, split, col, total, nonconsec):
    recs = benchmarks[split]
    assert len(recs) == total
    assert sum(r.j - r.i > 1 for r in recs) == nonconsec
    per_scene = {}
    for r in recs:
        per_scene[r.scene] = per_scene.get(r.scene, 0) + 1
        assert r.n_fragments == OFFICIAL[r.scene][0]
        assert r.transform.shape == (4, 4) and r.transform.dtype == np.float64
        assert r.information.shape == (6, 6)
        assert 0.0 <= r.overlap <= 1.0          # every pair has a gt_overlap.log line
    assert per_scene == {s: v[col] for s, v in OFFICIAL.items()}
    # Scenes come in the README / Predator order (sorted by name), gt.log order inside a scene.
    assert list(dict.fromkeys(r.scene for r in recs)) == list(OFFICIAL)


def test_every_nth_keeps_each_scenes_first_and_every_nth_pair():
    eye = np.eye(4)
    recs = [tm.PairRecord("a", i, j, eye) for i, j in ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3))]
    recs += [tm.PairRecord("b", i, j, eye) for i, j in ((0, 5), (2, 4))]
    kept = [(r.scene, r.i, r.j) for r in tm.every_nth(recs, 2)]
    assert kept == [("a", 0, 1), ("a", 0, 3), ("a", 1, 3), ("b", 0, 5)]
    assert tm.every_nth(recs, 1) == recs and len(tm.every_nth(recs, 99)) == 2
    for bad in (0, -1, 1.5, True, "2"):
        with pytest.raises(ValueError, match="every must be a positive integer"):
            tm.every_nth(recs, bad)


@pytest.mark.parametrize("split,col", [("3DMatch", 1), ("3DLoMatch", 2)])
def test_every_ninth_official_pair_keeps_every_scene(benchmarks, split, col):
    kept = tm.every_nth(benchmarks[split], 9)
    per_scene = {}
    for r in kept:
        per_scene[r.scene] = per_scene.get(r.scene, 0) + 1
    assert per_scene == {s: -(-v[col] // 9) for s, v in OFFICIAL.items()}   # ceil: each scene's first kept
    first = {}
    for r in benchmarks[split]:
        first.setdefault(r.scene, r)
    assert all(first[s] in kept for s in OFFICIAL)


@pytest.mark.parametrize("split", ["3DMatch", "3DLoMatch"])
def test_gt_log_and_both_pkl_lists_agree(shared_3dmatch, benchmarks, split):
    recs = benchmarks[split]
    pred = tm.load_pair_list(shared_3dmatch / "metadata" / "predator" / f"{split}.pkl")
    geo = tm.load_pair_list(shared_3dmatch / "metadata" / "geotransformer" / f"{split}.pkl")
    assert len(pred) == len(geo) == len(recs)
    diffs = []
    for r, p, g in zip(recs, pred, geo):
        assert (r.scene, r.i, r.j) == (p.scene, p.i, p.j) == (g.scene, g.i, g.j)
        assert p.src_path.endswith(f"{r.scene}/cloud_bin_{r.j}.pth")
        assert g.tgt_path.endswith(f"{r.scene}/cloud_bin_{r.i}.pth")
        diffs.append(max(np.abs(p.transform - r.transform).max(), np.abs(g.transform - r.transform).max()))
        if split == "3DLoMatch":
            assert p.overlap == pytest.approx(r.overlap, abs=5e-5)   # README: exactly gt_overlap.log
    # README: "agree with gt.log to <=1.1e-3 (median 5e-6)"; the largest is 1.105e-3.
    assert max(diffs) < 1.15e-3 and np.median(diffs) < 1e-5


def test_official_files_round_trip_byte_exact(shared_3dmatch):
    files = sorted((shared_3dmatch / "benchmarks").glob("3D*Match/*/gt*"))
    assert len(files) == 48
    for f in files:
        text = f.read_bytes()
        if f.name == "gt_overlap.log":
            out = _write_to_bytes(gtf.write_gt_overlap, gtf.read_gt_overlap(f), f)
        else:
            style = "sci" if text.split(b"\n", 1)[0].count(b"\t ") else "fixed"
            reader, writer = ((gtf.read_gt_log, gtf.write_gt_log) if f.name == "gt.log"
                              else (gtf.read_gt_info, gtf.write_gt_info))
            out = _write_to_bytes(lambda p, e: writer(p, e, style=style), reader(f), f)
        assert out == text, f


def _write_to_bytes(writer, entries, ref_path, _cache={}):
    import tempfile
    from pathlib import Path
    d = _cache.setdefault("d", Path(tempfile.mkdtemp()))
    p = d / ref_path.name
    writer(p, entries)
    return p.read_bytes()


def test_zero_information_pair_present(benchmarks):
    zero = [(r.scene, r.i, r.j) for r in benchmarks["3DLoMatch"] if not np.any(r.information)]
    assert zero == [("sun3d-home_md-home_md_scan9_2012_sep_30", 23, 25)]
    assert not any(not np.any(r.information) for r in benchmarks["3DMatch"])


# ---------------------------------------------------------------- writers and readers

def _random_entries(rng, n_pairs, n_frag=20):
    log, info, ov = [], [], []
    for k in range(n_pairs):
        i, j = sorted(rng.choice(n_frag, 2, replace=False))
        T = np.eye(4)
        T[:3, :3] = Rotation.random(random_state=int(rng.integers(1 << 31))).as_matrix()
        T[:3, 3] = rng.normal(0, 2, 3)
        A = rng.normal(0, 100, (6, 6))
        log.append((i, j, n_frag, T))
        info.append((i, j, n_frag, A @ A.T))
        ov.append((i, j, float(rng.uniform())))
    return log, info, ov


@pytest.mark.parametrize("style,rtol", [("fixed", 1e-11), ("sci", 1e-8)])
def test_write_read_round_trip(tmp_path, style, rtol):
    log, info, ov = _random_entries(np.random.default_rng(0), 25)
    gtf.write_gt_log(tmp_path / "gt.log", log, style=style)
    gtf.write_gt_info(tmp_path / "gt.info", info, style=style)
    gtf.write_gt_overlap(tmp_path / "gt_overlap.log", ov)
    for (a, b) in ((log, gtf.read_gt_log(tmp_path / "gt.log")), (info, gtf.read_gt_info(tmp_path / "gt.info"))):
        assert len(a) == len(b)
        for (i, j, n, M), (i2, j2, n2, M2) in zip(a, b):
            assert (i, j, n) == (i2, j2, n2)
            np.testing.assert_allclose(M2, M, rtol=rtol, atol=1e-11 * np.abs(M).max())
    back = gtf.read_gt_overlap(tmp_path / "gt_overlap.log")
    assert [(i, j) for i, j, _ in back] == [(i, j) for i, j, _ in ov]
    np.testing.assert_allclose([o for *_, o in back], [o for *_, o in ov], atol=5e-5)
    # A folder written with the writers loads as a benchmark.
    scene = tmp_path / "bench" / "Split" / "scene_a"
    for name in ("gt.log", "gt.info", "gt_overlap.log"):
        scene.mkdir(parents=True, exist_ok=True)
        shutil.copy(tmp_path / name, scene / name)
    recs = tm.load_benchmark(tmp_path / "bench", "Split")
    assert [(r.i, r.j) for r in recs] == [(i, j) for i, j, *_ in log]
    # pairs repeat in the random list; the dict lookup keeps the last value written for a pair
    last = {(i, j): o for i, j, o in ov}
    np.testing.assert_allclose([r.overlap for r in recs], [last[(r.i, r.j)] for r in recs], atol=5e-5)


def test_writer_rejects_bad_entries(tmp_path):
    with pytest.raises(ValueError, match="must be \\(4, 4\\)"):
        gtf.write_gt_log(tmp_path / "a", [(0, 1, 3, np.eye(3))])
    with pytest.raises(ValueError, match="NaN"):
        gtf.write_gt_info(tmp_path / "a", [(0, 1, 3, np.full((6, 6), np.nan))])
    with pytest.raises(ValueError, match="overlap must be in"):
        gtf.write_gt_overlap(tmp_path / "a", [(0, 1, 1.5)])
    with pytest.raises(ValueError, match="style"):
        gtf.write_gt_log(tmp_path / "a", [(0, 1, 3, np.eye(4))], style="tabs")


def _write_text(path, text):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def test_malformed_gt_log_names_file_and_line(tmp_path):
    good = "0\t1\t3\n" + "1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n"
    bad = "0\t2\t3\n" + "1 0 0 0\n0 1 0\n0 0 1 0\n0 0 0 1\n"        # line 8 has 3 numbers
    p = _write_text(tmp_path / "gt.log", good + bad)
    with pytest.raises(ValueError, match=rf"{p}:8: expected 4 numbers"):
        gtf.read_gt_log(p)
    p = _write_text(tmp_path / "t.log", good + "0\t2\t3\n1 0 0 0\n")       # truncated block
    with pytest.raises(ValueError, match=rf"{p}:8: .*truncated"):
        gtf.read_gt_log(p)
    p = _write_text(tmp_path / "h.log", good + "0 x 3\n" + good.split("\n", 1)[1])
    with pytest.raises(ValueError, match=rf"{p}:6: block header"):
        gtf.read_gt_log(p)
    p = _write_text(tmp_path / "o.csv", "0,1,0.5\n0,2\n")
    with pytest.raises(ValueError, match=rf"{p}:2: expected 'i,j,overlap'"):
        gtf.read_gt_overlap(p)
    with pytest.raises(FileNotFoundError, match="gt.log file not found"):
        gtf.read_gt_log(tmp_path / "missing.log")


def test_mismatched_gt_log_and_gt_info(tmp_path):
    T = np.eye(4)
    scene = tmp_path / "Split" / "s"
    gtf.write_gt_log(scene / "gt.log", [(0, 1, 5, T), (0, 2, 5, T), (1, 3, 5, T)])
    gtf.write_gt_info(scene / "gt.info", [(0, 1, 5, np.eye(6)), (0, 3, 5, np.eye(6)), (1, 3, 5, np.eye(6))])
    with pytest.raises(ValueError, match=rf"{scene / 'gt.info'}:8: pair \(0, 3, 5\) does not match"):
        tm.load_benchmark(tmp_path, "Split")
    gtf.write_gt_info(scene / "gt.info", [(0, 1, 5, np.eye(6)), (0, 2, 5, np.eye(6))])
    with pytest.raises(ValueError, match=rf"{scene / 'gt.info'}:15: gt.info has 2 blocks"):
        tm.load_benchmark(tmp_path, "Split")


# ---------------------------------------------------------------- pair lists

def test_pair_list_direction_predator_vs_geotransformer(tmp_path, real_pair):
    src, tgt, T = real_pair
    pred = {"src": ["test/sc/cloud_bin_5.pth"], "tgt": ["test/sc/cloud_bin_0.pth"],
            "rot": [T[:3, :3]], "trans": [T[:3, 3:4]], "overlap": [0.4]}
    geo = [{"pcd0": "test/sc/cloud_bin_0.pth", "pcd1": "test/sc/cloud_bin_5.pth", "rotation": T[:3, :3],
            "translation": T[:3, 3], "overlap": 0.4, "scene_name": "sc", "frag_id0": 0, "frag_id1": 5}]
    for name, obj in (("p.pkl", pred), ("g.pkl", geo)):
        with open(tmp_path / name, "wb") as f:
            pickle.dump(obj, f)
        (r,) = tm.load_pair_list(tmp_path / name)
        assert (r.scene, r.i, r.j) == ("sc", 0, 5)
        # src = fragment j maps onto tgt = fragment i: most src points land on tgt
        d, _ = cKDTree(tgt).query(apply_transform(src, r.transform))
        assert np.mean(d < 0.0375) > 0.4


def test_pair_list_refuses_code(tmp_path):
    marker = tmp_path / "pwned"

    class Evil:
        def __reduce__(self):
            return (shutil.copy, (__file__, str(marker)))

    with open(tmp_path / "evil.pkl", "wb") as f:
        pickle.dump({"src": [Evil()]}, f)
    with pytest.raises(ValueError, match="not allowed"):
        tm.load_pair_list(tmp_path / "evil.pkl")
    assert not marker.exists()


# ---------------------------------------------------------------- fragments

def test_load_fragment_formats(shared_3dmatch, tmp_path):
    d = shared_3dmatch / "pairs" / "hotel3_8_15_regtr"
    ref = np.load(d / "src.npy")
    # RegTR's real .pth fragment loads safely (weights_only, numpy arrays only)
    pth = tm.load_fragment(d / "original" / "cloud_bin_15.pth")
    assert pth.dtype == np.float32 and np.array_equal(pth, ref.astype(np.float32))
    torch.save({"points": ref}, tmp_path / "dict.pth")
    with pytest.raises(ValueError, match="must hold one"):
        tm.load_fragment(tmp_path / "dict.pth")

    class Evil:
        def __reduce__(self):
            return (print, ("never",))
    torch.save([Evil()], tmp_path / "evil.pth")
    with pytest.raises(ValueError, match="safe load refuses"):
        tm.load_fragment(tmp_path / "evil.pth")
    npy = tm.load_fragment(d / "src.npy")
    assert np.array_equal(npy, ref)
    info = json.loads((shared_3dmatch / "pairs" / "redkitchen_0_7_mac" / "info.json").read_text())
    pcd = tm.load_fragment(shared_3dmatch / "pairs" / "redkitchen_0_7_mac" / "original" / "src.pcd")
    assert pcd.shape == (info["src_points"], 3)
    ply = tm.load_fragment(shared_3dmatch / "pairs" / "redkitchen_0_1_ply_3dsmoothnet" / "original" / "cloud_bin_1.ply")
    assert np.allclose(ply, np.load(shared_3dmatch / "pairs" / "redkitchen_0_1_ply_3dsmoothnet" / "src.npy"))


def test_load_fragment_bad_input(tmp_path):
    with pytest.raises(FileNotFoundError, match="cloud_bin_9.npy"):
        tm.load_fragment(tmp_path / "cloud_bin_9.npy")
    np.save(tmp_path / "empty.npy", np.zeros((0, 3), np.float32))
    with pytest.raises(ValueError, match="empty"):
        tm.load_fragment(tmp_path / "empty.npy")
    bad = np.zeros((5, 3), np.float32)
    bad[2, 1] = np.nan
    np.save(tmp_path / "nan.npy", bad)
    with pytest.raises(ValueError, match="NaN"):
        tm.load_fragment(tmp_path / "nan.npy")
    np.save(tmp_path / "shape.npy", np.zeros((5, 4), np.float32))
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        tm.load_fragment(tmp_path / "shape.npy")
    np.save(tmp_path / "obj.npy", np.array([{"a": 1}], dtype=object))
    with pytest.raises(ValueError, match="plain .npy"):
        tm.load_fragment(tmp_path / "obj.npy")


# ---------------------------------------------------------------- PairDataset

@pytest.fixture(scope="module")
def hotel3_dataset_root(shared_3dmatch, tmp_path_factory, benchmarks):
    d = shared_3dmatch / "pairs" / "hotel3_8_15_regtr"
    root = tmp_path_factory.mktemp("frags")
    (root / HOTEL3).mkdir()
    shutil.copy(d / "src.npy", root / HOTEL3 / "cloud_bin_15.npy")
    shutil.copy(d / "tgt.npy", root / HOTEL3 / "cloud_bin_8.npy")
    (rec,) = [r for r in benchmarks["3DMatch"] if (r.scene, r.i, r.j) == (HOTEL3, 8, 15)]
    return root, rec


def _overlap(src, tgt, T, radius=0.0375):
    d, _ = cKDTree(tgt).query(apply_transform(src, T))
    return float(np.mean(d < radius))


def test_pair_dataset_plain_and_augmented(hotel3_dataset_root):
    root, rec = hotel3_dataset_root
    plain = tm.PairDataset([rec], root)[0]
    assert plain["src"].dtype == np.float32 and plain["src"].shape[1] == 3
    assert (plain["scene"], plain["i"], plain["j"]) == (HOTEL3, 8, 15)
    assert np.array_equal(plain["T"], rec.transform) and plain["overlap"] == rec.overlap
    raw = np.load(root / HOTEL3 / "cloud_bin_15.npy")
    assert np.array_equal(plain["src"], voxelize(raw, 0.025))
    ov_plain = _overlap(plain["src"], plain["tgt"], plain["T"])
    assert ov_plain > 0.4

    aug = AugmentConfig(rotation_deg=360.0, noise_std=0.002)
    ds = tm.PairDataset([rec], root, augment=aug, seed=3)
    a0 = ds[0]
    assert np.array_equal(a0["src"], ds[0]["src"]) and np.array_equal(a0["T"], ds[0]["T"])
    ds.set_epoch(1)
    a1 = ds[0]
    assert not np.allclose(a1["T"], a0["T"])
    ds.set_epoch(0)
    assert np.array_equal(ds[0]["tgt"], a0["tgt"])
    for a in (a0, a1):
        assert np.abs(a["src"].mean(0) - plain["src"].mean(0)).max() > 0.05   # really moved
        assert abs(_overlap(a["src"], a["tgt"], a["T"]) - ov_plain) < 0.05   # T follows the motion
        R = a["T"][:3, :3]
        assert np.allclose(R @ R.T, np.eye(3), atol=2e-3)

    capped = tm.PairDataset([rec], root, max_points=5000, seed=1)[0]
    assert len(capped["src"]) == 5000 and len(capped["tgt"]) == 5000
    assert _overlap(capped["src"], plain["tgt"], rec.transform) > 0.3


def test_voxelize_matches_open3d_on_a_full_resolution_fragment(shared_3dmatch):
    import open3d as o3d
    full = tm.load_fragment(shared_3dmatch / "pairs" / "redkitchen_0_7_mac" / "original" / "src.pcd")
    vox = voxelize(full, 0.025)
    ref = np.asarray(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(full.astype(np.float64)))
                     .voxel_down_sample(0.025).points)
    assert vox.dtype == np.float32
    assert abs(len(vox) - len(ref)) < 0.01 * len(ref)       # grid origins differ, counts agree
    d, _ = cKDTree(full).query(vox)
    assert d.max() < 0.025 * np.sqrt(3)                    # barycentres stay within their voxel
    d, _ = cKDTree(vox).query(ref)
    assert np.median(d) < 0.0125


def test_pair_dataset_missing_fragment(hotel3_dataset_root, tmp_path):
    _, rec = hotel3_dataset_root
    ds = tm.PairDataset([rec], tmp_path)
    with pytest.raises(FileNotFoundError, match="cloud_bin_15"):
        ds[0]
    with pytest.raises(ValueError, match="at least one"):
        tm.PairDataset([], tmp_path)


# ---------------------------------------------------------------- transforms

def test_random_rotation_range_and_orthonormality():
    rng = np.random.default_rng(0)
    angles = []
    for _ in range(200):
        R = random_rotation(rng, 30.0)
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-12) and np.isclose(np.linalg.det(R), 1.0)
        angles.append(np.degrees(Rotation.from_matrix(R).magnitude()))
    assert max(angles) <= 30.0 + 1e-9 and max(angles) > 25.0
    full = [np.degrees(Rotation.from_matrix(random_rotation(rng, 360.0)).magnitude()) for _ in range(200)]
    assert max(full) > 170.0
    with pytest.raises(ValueError):
        random_rotation(rng, -1.0)


@pytest.mark.parametrize("angle_deg", [0.0, 1e-8, 1e-3, 1.0, 90.0, 179.999, 180.0])
def test_rotation_error_deg_is_accurate_over_the_whole_range(angle_deg):
    # R_gt random, R_est = R_gt turned by a known axis-angle: the error must be that angle. Building
    # R from a rotation vector and one matrix product round each entry by ~1e-16, which moves the
    # angle by ~1e-14 deg anywhere in [0, 180] for the atan2 form; 1e-10 deg is far above that and
    # far below arccos's ~1e-6 deg at the ends of the range.
    rng = np.random.default_rng(7)
    for trial in range(20):
        R_gt = Rotation.random(random_state=int(rng.integers(1 << 31))).as_matrix()
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        turn = Rotation.from_rotvec(np.radians(angle_deg) * axis).as_matrix()
        R_est = R_gt @ turn
        assert rotation_error_deg(R_est, R_gt) == pytest.approx(angle_deg, abs=1e-10)
        assert rotation_error_deg(R_gt, R_est) == pytest.approx(angle_deg, abs=1e-10)
    # independent reference: scipy's rotation-vector norm of R_gt^T R_est
    ref = np.degrees(Rotation.from_matrix(R_gt.T @ R_est).magnitude())
    assert rotation_error_deg(R_est, R_gt) == pytest.approx(ref, abs=1e-9)


def test_orthonormalize_and_errors():
    rng = np.random.default_rng(1)
    R = Rotation.random(random_state=1).as_matrix()
    noisy = R + rng.normal(0, 3e-4, (3, 3))
    U = orthonormalize(noisy)
    np.testing.assert_allclose(U, scipy.linalg.polar(noisy)[0], atol=1e-12)
    # U and orthonormalize(noisy) agree to rounding: the angle between them is ~1e-14 deg; 1e-9
    # leaves room for any BLAS summation order (arccos of the trace gave up to 3e-6 here)
    assert rotation_error_deg(U, noisy) < 1e-9
    Rz = Rotation.from_euler("z", 30, degrees=True).as_matrix()
    assert rotation_error_deg(Rz @ R, R) == pytest.approx(30.0, abs=1e-9)
    assert translation_error([1.0, 2.0, 3.0], np.array([[1.0], [2.0], [7.0]])) == pytest.approx(4.0)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, [1.0, -2.0, 0.5]
    np.testing.assert_allclose(inverse_transform(T) @ T, np.eye(4), atol=1e-12)
    pts = rng.normal(size=(10, 3)).astype(np.float32)
    out = apply_transform(pts, T)
    assert out.dtype == np.float32
    np.testing.assert_allclose(out, pts @ R.T + T[:3, 3], atol=1e-5)
