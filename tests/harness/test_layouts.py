"""3DMatch as users have it on disk: GeoTransformer's and Predator's layouts work in place.

Each layout is built in a temporary folder from the real metadata in shared/data/3dmatch (benchmark
gt.log / gt.info, the real val pair lists) with tiny random fragments saved as .pth; then
rgm-benchmark and one training step run on it without symlinks or pickle permissions.
"""
import pickle
import zlib
import shutil

import numpy as np
import pytest
import torch

from harness_utils import tiny_config_file
from rgm_scene.config import load_config
from rgm_scene.data.threedmatch import load_benchmark, load_pair_list
from rgm_scene.benchmark import BenchmarkRequest, run_benchmark
from rgm_scene.train import train

SCENE = "sun3d-hotel_umd-maryland_hotel3"
LAYOUTS = {  # benchmark metadata, test fragments, training root, val pair list (real) inside the layout
    "geotransformer": ("metadata/benchmarks", "data/test", "data", "metadata/val.pkl", "geotransformer/val.pkl"),
    "predator": ("configs/benchmarks", "data/indoor/test", "data/indoor", "configs/indoor/val_info.pkl",
                 "predator/val_info.pkl"),
}


def _fragment(path, seed):
    path.parent.mkdir(parents=True, exist_ok=True)
    pts = np.random.default_rng(seed).uniform(0, 3, (1500, 3)).astype(np.float32)
    torch.save(pts, path)


@pytest.fixture(scope="module")
def checkpoint(tiny_setup):
    root, ckpt, _ = tiny_setup
    return ckpt, root


@pytest.mark.parametrize("layout", sorted(LAYOUTS))
def test_layout_in_place(layout, shared_3dmatch, checkpoint, tmp_path):
    bench, frags, train_root, val_list, source = LAYOUTS[layout]
    ckpt, synth = checkpoint
    base = tmp_path / layout
    for split in ("3DMatch",):
        shutil.copytree(shared_3dmatch / "benchmarks" / split / SCENE, base / bench / split / SCENE)
    records = load_benchmark(base / bench, "3DMatch")[:2]
    for r in records:
        for k in (r.i, r.j):
            _fragment(base / frags / SCENE / f"cloud_bin_{k}.pth", k)
    out = tmp_path / "out"
    res = run_benchmark(BenchmarkRequest("3DMatch", None, out, checkpoint=ckpt, max_pairs=2, benchmark_root=base / bench,
                                         fragments_root=base / frags, progress=False, log=lambda *_: None))
    assert res["n_pairs_all"] == 2 and (out / "est_traj" / "3DMatch").is_dir()

    # one training step from the layout's own (real) val pair list, cut to its first pairs
    with open(shared_3dmatch / "metadata" / source, "rb") as fh:
        data = pickle.load(fh)
    data = {k: v[:2] for k, v in data.items()} if isinstance(data, dict) else data[:2]
    (base / val_list).parent.mkdir(parents=True, exist_ok=True)
    with open(base / val_list, "wb") as fh:
        pickle.dump(data, fh)
    pairs = load_pair_list(base / val_list)
    for r in pairs:
        for stored in (r.src_path, r.tgt_path):
            _fragment(base / train_root / stored, zlib.crc32(stored.encode()))
    cfg = load_config(tiny_config_file(tmp_path, synth, data={"root": str(base / train_root),
                                                               "train_list": str(base / val_list),
                                                               "val_list": str(base / val_list)}))
    res = train(cfg, max_steps=1, progress=False, log=lambda *_: None)
    assert res["step"] == 1
