"""Tiny SynthMatch data and tiny configs for the training / benchmark tests."""
from pathlib import Path

import numpy as np
import yaml
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from rgm_scene.data.gt_files import write_gt_info, write_gt_log, write_gt_overlap
from rgm_scene.geometry import apply_transform, inverse_transform

from rgm_scene.config import load_config
from rgm_scene.synthmatch import SynthParams, generate_split

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
RADIUS = 0.05   # metres: ground-truth correspondence radius of make_3dmatch_root's gt.info
TINY_PARAMS = dict(fragments_per_scene=5, frames_per_fragment=10, width=64, height=48)
SPLIT = "Synth3DMatch"   # the split make_tiny_data writes and the benchmark tests run
QUIET = dict(progress=False, log=lambda *_: None)   # a BenchmarkRequest without bars or log lines


def pair_rows(out: Path) -> list:
    """The PairRows of a benchmark out folder's pairs.jsonl, in file order."""
    from rgm_scene.report import PairRow
    return [PairRow.from_json(line) for line in (Path(out) / "pairs.jsonl").read_text().splitlines()]


def make_tiny_data(root: Path) -> Path:
    params = SynthParams(**TINY_PARAMS)
    for split in ("train", "val", "test"):
        generate_split(root, split, num_scenes=1, seed=0, params=params)
    return root


def tiny_config_file(tmp: Path, data_root: Path, **sections) -> Path:
    """configs/synthmatch.yaml shrunk to a model and schedule that run in seconds."""
    d = yaml.safe_load((CONFIGS / "synthmatch.yaml").read_text())
    # Coarse voxels (0.08 m, superpoints at 0.32 m) keep the graphs at ~100 nodes per cloud.
    d["backbone"].update(first_feats_dim=8, final_feats_dim=32, group_norm_groups=4,
                         first_subsampling_dl=0.08)
    d["head"].update(in_dim=32, hidden_dim=32, ff_dim=64)
    d["data"].update(root=str(data_root), voxel_size=0.08, max_points=30000)
    d["loss"].update(gt_match_radius=0.48)
    d["data"]["augment"].update(rotation_deg=0.0, noise_std=0.0)
    d["matching"].update(num_corr=[50, 100], ransac_max_iteration=300, ransac_distance=0.2)
    d["train"].update(epochs=2, max_steps_per_epoch=2, val_max_pairs=1, out_dir=str(tmp / "train"),
                      lr=0.01, milestones=[100], device="cpu")
    for name, values in sections.items():
        d[name].update(values)
    path = tmp / "tiny.yaml"
    path.write_text(yaml.safe_dump(d))
    load_config(path)  # fail here, not in the test, if the tiny config is invalid
    return path


def _skew(x):
    """(K, 3, 3) cross-product matrices [x]_x of x (K, 3)."""
    z = np.zeros(len(x))
    return np.stack([np.stack([z, -x[:, 2], x[:, 1]], 1), np.stack([x[:, 2], z, -x[:, 0]], 1),
                     np.stack([-x[:, 1], x[:, 0], z], 1)], 1)


def gt_correspondences(src, tgt, T):
    """Indices (src, tgt) of the src points whose nearest tgt point after T is within RADIUS."""
    d, nn = cKDTree(tgt).query(apply_transform(src.astype(np.float64), T))
    keep = np.flatnonzero(d < RADIUS)
    return keep, nn[keep]


def _information(x):
    """gt.info matrix sum_k J_k^T J_k, J_k = [I, -[x_k]_x], of points x (K, 3) in the frame the
    error dT = inv(T_gt) T_est acts in (the source's)."""
    J = np.concatenate([np.broadcast_to(np.eye(3), (len(x), 3, 3)), -_skew(x)], axis=2)
    return np.einsum("kai,kaj->ij", J, J)


def fold_checkpoint(src, dst, scenes):
    """A copy of checkpoint ``src`` at ``dst`` recording ``scenes`` as its training scenes."""
    from rgm_scene.checkpoint import load_checkpoint, save_checkpoint

    ck = load_checkpoint(src)
    ck["trained_scenes"] = list(scenes)
    save_checkpoint(dst, ck)
    return dst


def make_3dmatch_root(root, scene="scene-a", n_fragments=4, pairs=((0, 2), (0, 3), (1, 3)), splits=("3DMatch",),
                      seed=1):
    """A hand-made 3DMatch-layout root (<root>/<split>/<scene>/gt.log, gt.info, gt_overlap.log with
    ``pairs`` in every split, <root>/<scene>/cloud_bin_k.npy): every fragment a view of one room
    corner in its own random frame, gt.info built from the ground-truth correspondences in the
    source frame (RADIUS); returns {(i, j): T_gt (4, 4), fragment j -> i}."""
    from benchmarks._common import room_corner_pair

    rng = np.random.default_rng(seed)
    room, _ = room_corner_pair(seed=0, samples=60)
    poses = []
    for k in range(n_fragments):
        pose = np.eye(4)  # fragment k -> room frame
        pose[:3, :3] = Rotation.from_rotvec(rng.normal(0, 0.4, 3)).as_matrix()
        pose[:3, 3] = rng.normal(0, 0.5, 3)
        poses.append(pose)
        part = room[(room[:, 0] - 0.3 * k) < 1.2 + rng.uniform(0, 0.3)]
        (root / scene).mkdir(parents=True, exist_ok=True)
        np.save(root / scene / f"cloud_bin_{k}.npy", apply_transform(part, inverse_transform(pose)).astype(np.float32))
    log, info, gts = [], [], {}
    for i, j in pairs:
        T = inverse_transform(poses[i]) @ poses[j]    # fragment j -> fragment i
        src, tgt = (np.load(root / scene / f"cloud_bin_{k}.npy") for k in (j, i))
        s_idx, _ = gt_correspondences(src, tgt, T)
        log.append((i, j, n_fragments, T))
        info.append((i, j, n_fragments, _information(src[s_idx].astype(np.float64))))
        gts[(i, j)] = T
    for split in splits:
        write_gt_log(root / split / scene / "gt.log", log)
        write_gt_info(root / split / scene / "gt.info", info)
        write_gt_overlap(root / split / scene / "gt_overlap.log", [(i, j, 0.5) for i, j in pairs])
    return gts
