"""The 7 real 3DMatch sample pairs (shared/data/3dmatch/pairs) and their scoring, for
``python -m benchmarks.real_pairs`` and the loss ablation (benchmarks/ablate_loss.py).

Per pair and seed: rotation / translation error (gt rotation orthonormalised), official gt.info RMSE
(counted by the official RR only when j - i > 1), correspondence RMSE (the seed paper's RR,
< 0.2 m), inlier ratio of the correspondences (mutual FPFH matches, or RGM's hard superpoint
matches), seconds. The summary is the benchmark's (rgm_scene.report), one "scene" per pair.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, List, Optional, Sequence

import numpy as np
from tqdm import tqdm

from rgm_scene.config import default_icp_distances
from rgm_scene.data.threedmatch import PairRecord, load_benchmark
from rgm_scene.fpfh import register_fpfh
from rgm_scene.logs import bar_disable
from rgm_scene.metrics import correspondence_rmse, inlier_ratio
from rgm_scene.refine import refine_icp
from rgm_scene.report import PairRow, score_pair

CORR_RADIUS = 0.0375  # metres: ground-truth correspondence radius of the correspondence RMSE

# register(src (N, 3), tgt (M, 3), seed) -> (T (4, 4) src -> tgt or None, src_corr (K, 3), tgt_corr (K, 3), seconds,
#                                           the RGM test-time pass kept, or None)
Register = Callable[[np.ndarray, np.ndarray, int], tuple]


@dataclass
class RealPair:
    """One sample pair as its files hold it: src (N, 3) and tgt (M, 3) metres, T_gt (4, 4) mapping
    src into tgt in those frames, D (4, 4) with gt.txt = D @ gt.log (the identity except for the
    displaced 3DSmoothNet pair), rec: its gt.log / gt.info record."""
    name: str
    src: np.ndarray
    tgt: np.ndarray
    T_gt: np.ndarray
    D: np.ndarray
    rec: PairRecord


def load_real_pairs(root: Path) -> List[RealPair]:
    """The pairs of <root>/pairs (sorted by folder) with their records from <root>/benchmarks;
    FileNotFoundError naming the folder when the data is absent."""
    pairs_dir = Path(root) / "pairs"
    if not pairs_dir.is_dir():
        raise FileNotFoundError(f"real pairs not found at {pairs_dir} (set --root or RGM_SHARED_3DMATCH)")
    records = {}
    for split in ("3DMatch", "3DLoMatch"):
        for r in load_benchmark(Path(root) / "benchmarks", split):
            records[(split, r.scene, r.i, r.j)] = r
    pairs = []
    for d in sorted(p for p in pairs_dir.iterdir() if (p / "info.json").is_file()):
        info = json.loads((d / "info.json").read_text())
        i, j = info["gt_log_entry"]
        # The 3DSmoothNet pair's tgt was displaced after publication: gt.txt = D @ gt.log, so an
        # estimate maps back to the gt.log frame through inv(D).
        disp_path = d / "T_displacement.txt"
        pairs.append(RealPair(d.name, np.load(d / "src.npy"), np.load(d / "tgt.npy"), np.loadtxt(d / "gt.txt"),
                              np.loadtxt(disp_path) if disp_path.is_file() else np.eye(4),
                              records[(info["benchmark"], info["scene"], i, j)]))
    return pairs


def fpfh_registerer(voxel_size: float, max_iteration: int, mutual: bool = True, confidence: float = 0.999,
                    refine: str = "none", icp_distances: Optional[Sequence[float]] = None,
                    icp_max_iteration: int = 30) -> Register:
    """FPFH + RANSAC as a register function (voxel metres); ``refine='icp'``: point-to-plane ICP from
    the estimate on the voxelised clouds (distances in metres, default 2, 1, 0.5 voxels)."""
    distances = list(icp_distances or default_icp_distances(voxel_size))

    def register(src, tgt, seed):
        res = register_fpfh(src, tgt, voxel_size=voxel_size, seed=seed, max_iteration=max_iteration,
                            mutual_filter=mutual, confidence=confidence)
        T, seconds = res["transform"], res["seconds"]
        if refine == "icp":
            t0 = time.perf_counter()
            T = refine_icp(res["src_down"], res["tgt_down"], T, distances, icp_max_iteration, voxel_size)
            seconds += time.perf_counter() - t0
        return T, res["src_corr"], res["tgt_corr"], seconds, None
    return register


def rgm_registerer(checkpoint, device="auto", refine: str = "none") -> Register:
    """RGM (the checkpoint's config: voxel, tau, test-time passes, RANSAC; ``refine='icp'``: its
    icp_distances) as a register function."""
    from rgm_scene.checkpoint import load_model
    from rgm_scene.pipeline import register as rgm_register

    model, cfg, dev, _ = load_model(checkpoint, device)

    def register(src, tgt, seed):
        t0 = time.perf_counter()
        reg = rgm_register(model, src, tgt, cfg, dev, seed=seed, refine=refine)
        return (reg.transform, reg.correspondences.src, reg.correspondences.tgt, time.perf_counter() - t0,
                reg.pair.pass_kept)
    return register


def score_real_pairs(pairs: Sequence[RealPair], register: Register, method: str, seeds: Sequence[int] = (0,),
                     corr_radius: float = CORR_RADIUS, log: Optional[Callable[[str], None]] = None,
                     progress: bool = True) -> List[PairRow]:
    """One row per pair and seed, its scene the pair's name (the summary's "scenes" are pairs):
    official RR against gt.log / gt.info, IR in the files' frames, correspondence RMSE (metres)."""
    rows = []
    for p in tqdm(pairs, desc="real pairs", disable=bar_disable(progress), leave=False):
        for seed in seeds:
            T, src_c, tgt_c, seconds, pass_kept = register(p.src, p.tgt, seed)
            corr_rmse = correspondence_rmse(p.src, p.tgt, np.eye(4) if T is None else T, p.T_gt, corr_radius)
            T_log = None if T is None else np.linalg.inv(p.D) @ T
            row = score_pair(p.rec, method, None, "all", T_log, src_c, tgt_c, {"total": seconds}, corr_rmse,
                             pass_kept=pass_kept)
            row.IR = inlier_ratio(src_c, tgt_c, p.T_gt)  # the correspondences live in the files' frames
            row.scene = p.name
            rows.append(row)
            if log:
                log(f"{p.name:34s} seed {seed}: RRE {_f(row.RRE, '7.2f')} deg  RTE {_f(row.RTE, '.3f')} m  "
                    f"official RMSE {_f(row.rmse, '.3f')} m ({row.rr})  corr RMSE {corr_rmse:.3f} m  "
                    f"IR {row.IR:.3f}  {row.n_corr} corr  {seconds:.1f} s")
    return rows


def _f(v, spec: str) -> str:
    return "n/a" if v is None else format(v, spec)
