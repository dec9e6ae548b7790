"""Manhattan frames (rgm_scene.manhattan) and the rotation search that takes its hypotheses from
them (matching.rotation_frame: manhattan): frames that turn with the cloud, hypotheses that hold the
true rotation, checked on hand-made rooms, on the real sample pairs' ground truth, and through
pipeline.infer with a hand-made network that matches only near the truth."""
import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from rgm_scene import pipeline
from rgm_scene.benchmark.run import cache_identity, run_identity
from rgm_scene.config import Config, ConfigError, check_rotation_args, with_rotation_search
from rgm_scene.geometry import about_point, apply_transform, rotation_angle, rotation_error_deg, voxelize
from rgm_scene.manhattan import cloud_frame, cloud_normals, frame_hypotheses, manhattan_frame
from rgm_scene.pipeline import PairOutput, infer, start_rotations
from rgm_scene.rotation_groups import rotation_group

RADIUS, ANGLE = 0.25, 10.0    # the config's frame_normal_radius and frame_angle_deg


def _room(seed: int = 0, spacing: float = 0.1) -> np.ndarray:
    """(N, 3) float32 metres: a floor, two walls and a box of a 4 x 3 x 2.5 m room, jittered by
    5 mm, in a random pose (so that its frame is not the coordinate axes)."""
    rng = np.random.default_rng(seed)
    u, v = np.arange(0, 4, spacing), np.arange(0, 3, spacing)
    h = np.arange(0, 2.5, spacing)
    grid = lambda a, b: np.stack(np.meshgrid(a, b, indexing="ij"), -1).reshape(-1, 2)   # noqa: E731
    floor = np.c_[grid(u, v), np.zeros(len(u) * len(v))]
    wall_x = np.c_[np.zeros(len(v) * len(h)), grid(v, h)]
    wall_y = np.c_[grid(u, h)[:, :1], np.zeros(len(u) * len(h)), grid(u, h)[:, 1:]]
    b = np.arange(0, 0.8, spacing)
    box_top = np.c_[grid(b, b) + 2.0, np.full(len(b) ** 2, 0.8)]
    box_side = np.c_[np.full(len(b) ** 2, 2.0), grid(b, b)[:, :1] + 2.0, grid(b, b)[:, 1:]]
    pts = np.concatenate([floor, wall_x, wall_y, box_top, box_side]) + rng.normal(0, 0.005, (1, 3))
    pts += rng.normal(0, 0.005, pts.shape)
    R = Rotation.random(random_state=seed).as_matrix()
    return (pts @ R.T + rng.uniform(-1, 1, 3)).astype(np.float32)


def _nearest_symmetry_deg(M_a: np.ndarray, M_b: np.ndarray) -> float:
    """Degrees between frames M_a and M_b up to the octahedral group (a frame's axes have no names
    or signs)."""
    return min(rotation_error_deg(M_a @ G, M_b) for G in rotation_group(24))


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_a_rooms_frame_turns_with_the_room(seed):
    room = _room()
    R = Rotation.random(random_state=seed).as_matrix()
    M = cloud_frame(room, RADIUS, ANGLE)
    M_turned = cloud_frame((room @ R.T).astype(np.float32), RADIUS, ANGLE)
    assert M.support > 0.8 and M_turned.support > 0.8
    assert _nearest_symmetry_deg(R @ M.R, M_turned.R) < 1.0
    assert np.allclose(M.R.T @ M.R, np.eye(3), atol=1e-9) and np.isclose(np.linalg.det(M.R), 1.0)


def test_the_frame_fits_the_rooms_planes():
    """The room's axes are its random pose's rotation: the frame lies within a degree of them."""
    R_pose = Rotation.random(random_state=0).as_matrix()
    assert _nearest_symmetry_deg(R_pose, cloud_frame(_room(), RADIUS, ANGLE).R) < 1.0


def test_hypotheses_hold_the_true_rotation_of_an_overlapping_pair():
    room = _room(spacing=0.05)
    src = room[room[:, 0] < np.quantile(room[:, 0], 0.7)]          # two overlapping parts
    tgt = room[room[:, 0] > np.quantile(room[:, 0], 0.3)]
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=7).as_matrix()
    T[:3, 3] = [0.3, -2.0, 1.0]
    hyps = frame_hypotheses(src, apply_transform(tgt, T), RADIUS, ANGLE)
    assert hyps.shape == (24, 3, 3)
    errs = sorted(rotation_error_deg(H, T[:3, :3]) for H in hyps)
    assert errs[0] < 1.5 and errs[1] > 60   # one right, the others a symmetry away


def test_clutter_has_little_support_and_bad_normals_are_refused():
    sphere = np.random.default_rng(0).normal(size=(3000, 3))
    sphere /= np.linalg.norm(sphere, axis=1, keepdims=True)
    assert manhattan_frame(sphere).support < 0.35 < cloud_frame(_room(), RADIUS, ANGLE).support
    with pytest.raises(ValueError, match=r"normals must be \(N, 3\)"):
        manhattan_frame(np.zeros((10, 2)))
    with pytest.raises(ValueError, match="N >= 3"):
        manhattan_frame(np.eye(3)[:2])


def test_normals_are_unit_and_perpendicular_to_a_plane():
    xy = np.random.default_rng(0).uniform(0, 2, (2000, 2))
    n = cloud_normals(np.c_[xy, np.zeros(len(xy))], RADIUS)
    assert np.allclose(np.linalg.norm(n, axis=1), 1.0) and np.abs(n[:, 2]).min() > 0.999


def test_real_pairs_frames_hold_the_ground_truth(shared_3dmatch):
    """The 7 real sample pairs (their verified gt): on each, one of the 24 hypotheses of the two
    fragments' frames (at the shipped config's 0.05 m voxel) lies within 5 deg of the truth."""
    pairs = sorted(p for p in (shared_3dmatch / "pairs").iterdir() if (p / "gt.txt").is_file())
    if not pairs:
        pytest.skip(f"no real sample pairs under {shared_3dmatch / 'pairs'}")
    for d in pairs:
        src, tgt = (voxelize(np.load(d / f).astype(np.float32), 0.05) for f in ("src.npy", "tgt.npy"))
        gt = np.loadtxt(d / "gt.txt")
        best = min(rotation_error_deg(H, gt[:3, :3]) for H in frame_hypotheses(src, tgt, RADIUS, ANGLE))
        assert best < 5.0, (d.name, best)


def _cfg(frame: str, order: int = 24) -> Config:
    cfg = Config()
    return dataclasses.replace(cfg, matching=dataclasses.replace(
        cfg.matching, ransac_max_iteration=2000, rotation_hypotheses=order, rotation_frame=frame))


def test_start_rotations_are_the_identity_then_the_frames():
    room = _room()
    cfg = _cfg("manhattan")
    tgt = apply_transform(room, about_point(Rotation.random(random_state=3).as_matrix(), np.zeros(3)))
    turns = start_rotations(room, tgt, cfg.matching)
    assert turns.shape == (25, 3, 3) and np.array_equal(turns[0], np.eye(3))
    assert np.allclose(turns[1:], frame_hypotheses(room, tgt, RADIUS, ANGLE))
    assert np.array_equal(start_rotations(room, tgt, _cfg("none").matching), rotation_group(24))


class _Model:
    def eval(self):
        return self


NODES = 30          # the hand-made network's nodes: 30 points spread over the room (src and tgt alike)
CAPTURE_DEG = 8.0   # it matches them right only within this angle of the truth


@pytest.fixture
def narrow_network(monkeypatch):
    """Replace the network: NODES points of src matched to their true partners in tgt when
    the src it is given lies within CAPTURE_DEG of tgt's orientation, else each to a wrong one;
    records every (src, tgt) given."""
    seen = []

    def fake(model, src, tgt, cfg, device, batch=None, **sides):
        seen.append((np.asarray(src, np.float64).copy(), np.asarray(tgt, np.float64).copy()))
        idx = np.random.default_rng(0).choice(len(src), NODES, replace=False)   # tgt[k] is src[k] moved
        s, t = src[idx], tgt[idx]
        R = Rotation.align_vectors(t - t.mean(0), s - s.mean(0))[0].as_matrix()
        right = np.degrees(rotation_angle(R)) < CAPTURE_DEG
        C = np.zeros((NODES, NODES), np.float32)
        C[np.arange(NODES), np.arange(NODES) if right else np.roll(np.arange(NODES), 7)] = 0.9
        return PairOutput(C=C, src_nodes=np.asarray(s, np.float32), tgt_nodes=np.asarray(t, np.float32),
                          t_network=0.01, tgt_side=("t", "t"), src_side=("s", "s"))
    monkeypatch.setattr(pipeline, "network_pass", fake)
    return seen


def _far_pair():
    src = _room()
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(np.deg2rad(150) * np.array([0.6, -0.64, 0.48])).as_matrix()
    T[:3, 3] = [0.5, 0.1, -0.3]
    return src, apply_transform(src, T), T


def test_the_frames_find_a_turn_the_group_misses(narrow_network):
    """A room turned 150 deg, a network that needs the orientation within 8 deg: the octahedral
    group's nearest element is farther, so the plain search fails; the Manhattan frames' hypotheses
    hold it, and pass 1 ran on src as given, then src turned by each of them."""
    src, tgt, T = _far_pair()
    nearest = min(rotation_error_deg(G, T[:3, :3]) for G in rotation_group(24))
    assert nearest > CAPTURE_DEG
    group = infer(_Model(), src, tgt, _cfg("none"), "cpu")
    assert rotation_error_deg(group.estimate.transform[:3, :3], T[:3, :3]) > 30
    narrow_network.clear()
    out = infer(_Model(), src, tgt, _cfg("manhattan"), "cpu")
    assert rotation_error_deg(out.estimate.transform[:3, :3], T[:3, :3]) < 1e-3
    centre = src.astype(np.float64).mean(0)
    for h, R in enumerate(start_rotations(src, tgt, _cfg("manhattan").matching)):
        assert np.allclose(narrow_network[h][0], apply_transform(src, about_point(R, centre)), atol=1e-4)
        assert np.array_equal(narrow_network[h][1], tgt)
    assert len(narrow_network) in (25 + 8, 25 + 9)


def test_moving_tgt_shows_the_network_src_as_given(narrow_network):
    """matching.moved_cloud tgt: every pass sees src as given and tgt moved by the inverse of its
    pose (a hypothesis about src's centroid, or pass 1's estimate); the estimate and the nodes are
    in the original frames, the same registration as moving src."""
    src, tgt, T = _far_pair()
    cfg = _cfg("manhattan")
    cfg = dataclasses.replace(cfg, matching=dataclasses.replace(cfg.matching, moved_cloud="tgt"))
    out = infer(_Model(), src, tgt, cfg, "cpu")
    assert rotation_error_deg(out.estimate.transform[:3, :3], T[:3, :3]) < 1e-3
    centre = src.astype(np.float64).mean(0)
    starts = start_rotations(src, tgt, cfg.matching)
    for h, R in enumerate(starts):
        assert np.array_equal(narrow_network[h][0], src)
        assert np.allclose(narrow_network[h][1], apply_transform(tgt, np.linalg.inv(about_point(R, centre))), atol=1e-4)
    # the later passes: tgt moved back by a pass-1 estimate, src still as given
    assert all(np.array_equal(s_, src) for s_, _ in narrow_network[len(starts):])
    idx = np.random.default_rng(0).choice(len(src), NODES, replace=False)
    assert np.allclose(out.tgt_nodes, tgt[idx], atol=1e-4) and np.allclose(out.src_nodes, src[idx], atol=1e-6)


def test_bad_frame_settings_are_refused():
    for kw, key in (({"rotation_frame": "gravity"}, "matching.rotation_frame"),
                    ({"rotation_frame": "manhattan", "rotation_hypotheses": 12}, "matching.rotation_frame"),
                    ({"frame_normal_radius": 0.0}, "matching.frame_normal_radius"),
                    ({"frame_angle_deg": 45.0}, "matching.frame_angle_deg"),
                    ({"moved_cloud": "both"}, "matching.moved_cloud")):
        cfg = Config()
        with pytest.raises(ConfigError, match=key):
            dataclasses.replace(cfg, matching=dataclasses.replace(cfg.matching, **kw)).validate()
    with pytest.raises(ValueError, match="--rotation-frame manhattan needs --rotation-hypotheses 24"):
        check_rotation_args(60, "manhattan")
    with pytest.raises(ValueError, match="--rotation-frame must be one of"):
        check_rotation_args(None, "up")
    assert with_rotation_search(Config(), None, "manhattan").matching.rotation_hypotheses == 24
    on = with_rotation_search(Config(), None, "manhattan")
    with pytest.raises(ValueError, match="rotation_frame manhattan needs 24"):
        with_rotation_search(on, 12, None)   # a config's frame with another flag's order


def test_bad_frame_requests_are_refused_before_work(tmp_path):
    from rgm_scene.benchmark import BenchmarkRequest
    from rgm_scene.cli import benchmark_parser, register_main
    from rgm_scene.register import register_files

    with pytest.raises(ValueError, match="rotation_frame manhattan needs rotation_hypotheses 24"):
        BenchmarkRequest("Synth3DMatch", tmp_path, tmp_path / "o", rotation_frame="manhattan",
                         rotation_hypotheses=12).validate()
    with pytest.raises(ValueError, match="rotation_frame: method fpfh runs no network"):
        BenchmarkRequest("Synth3DMatch", tmp_path, tmp_path / "o", method="fpfh", rotation_frame="manhattan").validate()
    with pytest.raises(ValueError, match="moved_cloud must be one of src, tgt"):
        BenchmarkRequest("Synth3DMatch", tmp_path, tmp_path / "o", moved_cloud="both").validate()
    with pytest.raises(ValueError, match="moved_cloud: method fpfh runs no network"):
        BenchmarkRequest("Synth3DMatch", tmp_path, tmp_path / "o", method="fpfh", moved_cloud="tgt").validate()
    for flag in ("--rotation-frame", "--moved-cloud"):
        with pytest.raises(SystemExit):
            benchmark_parser().parse_args(["--split", "Synth3DMatch", "--out", "o", flag, "gravity"])
    with pytest.raises(SystemExit, match="2"):
        register_main(["a.ply", "b.ply", "--out", str(tmp_path / "r"), "--rotation-frame", "gravity"])
    with pytest.raises(ValueError, match="--rotation-frame manhattan needs --rotation-hypotheses 24"):
        register_files("a.npy", "b.npy", "c.pt", tmp_path / "r", rotation_hypotheses=60, rotation_frame="manhattan")
    with pytest.raises(ValueError, match="--moved-cloud must be one of src, tgt"):
        register_files("a.npy", "b.npy", "c.pt", tmp_path / "r", moved_cloud="both")
    assert not (tmp_path / "o").exists() and not (tmp_path / "r").exists()


def test_identities_name_the_frames_only_when_on():
    group, frames = _cfg("none"), _cfg("manhattan")
    assert "rotation_frame" not in cache_identity("x", group) and "rotation_frame" not in str(run_identity("rgm", group, "x"))
    assert cache_identity("x", frames)["rotation_frame"] == "manhattan"
    assert cache_identity("x", frames)["frame_normal_radius"] == RADIUS
    assert run_identity("rgm", frames, "x") != run_identity("rgm", group, "x")
    moving_tgt = dataclasses.replace(frames, matching=dataclasses.replace(frames.matching, moved_cloud="tgt"))
    assert "moved_cloud" not in cache_identity("x", frames) and cache_identity("x", moving_tgt)["moved_cloud"] == "tgt"
    assert run_identity("rgm", moving_tgt, "x") != run_identity("rgm", frames, "x")
    # the group search's identity is what it was before the frames existed
    assert set(cache_identity("x", group)) == set(cache_identity("x", frames)) - {
        "rotation_frame", "frame_normal_radius", "frame_angle_deg"}
