"""RGM (a checkpoint) or FPFH + RANSAC on the 7 real 3DMatch sample pairs in shared/data/3dmatch/pairs.

Per pair and seed: rotation / translation error (gt rotation orthonormalised), official gt.info RMSE
(counted by the official RR only when j - i > 1), correspondence RMSE (the seed paper's RR,
< 0.2 m), inlier ratio of the correspondences (mutual FPFH matches, or RGM's hard superpoint
matches), seconds. The summary is the benchmark's (rgm_scene.report), one "scene" per pair.

    python benchmarks/real_pairs.py --method fpfh --voxel-size 0.025 --max-iteration 50000 --seeds 0 1 2
    python benchmarks/real_pairs.py --method rgm

``rgm+icp`` / ``fpfh+icp`` refine each RANSAC estimate with point-to-plane ICP (beyond the paper):
RGM on its voxelised clouds with its checkpoint config's matching.icp_distances, FPFH on the clouds
it voxelised with --icp-distances (default 6, 3, 1.5 x --voxel-size).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from rgm_scene.config import default_icp_distances
from rgm_scene.data.threedmatch import load_benchmark
from rgm_scene.fpfh import register_fpfh
from rgm_scene.metrics import correspondence_rmse, inlier_ratio
from rgm_scene.paths import default_checkpoint, shared_3dmatch
from rgm_scene.protocol import METHODS, split_method
from rgm_scene.refine import refine_icp
from rgm_scene.report import format_scene_table, score_pair, summarise


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", type=Path, default=shared_3dmatch(),
                    help="shared/data/3dmatch folder (default: $RGM_SHARED_3DMATCH or ../shared beside the checkout)")
    ap.add_argument("--method", choices=METHODS, default="fpfh")
    ap.add_argument("--checkpoint", default=str(default_checkpoint()), help="for --method rgm / rgm+icp")
    ap.add_argument("--device", default="auto", help="for --method rgm / rgm+icp")
    ap.add_argument("--voxel-size", type=float, default=0.025, help="FPFH voxel (RGM uses its config's)")
    ap.add_argument("--max-iteration", type=int, default=50000, help="FPFH RANSAC iterations")
    ap.add_argument("--confidence", type=float, default=0.999)
    ap.add_argument("--no-mutual", action="store_true")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--corr-radius", type=float, default=0.0375,
                    help="ground-truth correspondence radius of the correspondence RMSE (metres)")
    ap.add_argument("--icp-distances", type=float, nargs="+", default=None,
                    help="fpfh+icp: ICP correspondence distances in metres, coarse to fine "
                         "(default 6, 3, 1.5 x --voxel-size)")
    ap.add_argument("--icp-max-iteration", type=int, default=30, help="fpfh+icp: iterations per ICP stage")
    ap.add_argument("--json", type=Path, default=None, help="write per-pair rows here")
    args = ap.parse_args(argv)
    base, refine = split_method(args.method)
    icp_distances = args.icp_distances or default_icp_distances(args.voxel_size)
    if any(not d > 0 for d in icp_distances) or args.icp_max_iteration < 1:
        ap.error("--icp-distances must be positive metres and --icp-max-iteration >= 1")

    pairs_dir = args.root / "pairs"
    if not pairs_dir.is_dir():
        print(f"real pairs not found at {pairs_dir} (set --root or RGM_SHARED_3DMATCH)", file=sys.stderr)
        return 2
    records = {}
    for split in ("3DMatch", "3DLoMatch"):
        for r in load_benchmark(args.root / "benchmarks", split):
            records[(split, r.scene, r.i, r.j)] = r

    if base == "rgm":
        from rgm_scene.checkpoint import load_model
        from rgm_scene.pipeline import register as rgm_register
        model, cfg, dev = load_model(args.checkpoint, args.device)

    def register(src, tgt, seed):
        """(T (4, 4) or None, src_corr (K, 3), tgt_corr (K, 3), seconds, pass kept or None)."""
        t0 = time.perf_counter()
        if base == "fpfh":
            res = register_fpfh(src, tgt, voxel_size=args.voxel_size, seed=seed,
                                max_iteration=args.max_iteration, mutual_filter=not args.no_mutual,
                                confidence=args.confidence)
            T, seconds = res["transform"], res["seconds"]
            if refine == "icp":
                t1 = time.perf_counter()
                T = refine_icp(res["src_down"], res["tgt_down"], T, icp_distances, args.icp_max_iteration,
                               args.voxel_size)
                seconds += time.perf_counter() - t1
            return T, res["src_corr"], res["tgt_corr"], seconds, None
        reg = rgm_register(model, src, tgt, cfg, dev, seed=seed, refine=refine)
        return (reg.transform, reg.correspondences.src, reg.correspondences.tgt, time.perf_counter() - t0,
                reg.pair.pass_kept)

    rows = []
    dirs = sorted(p for p in pairs_dir.iterdir() if (p / "info.json").is_file())
    for d in tqdm(dirs, desc="real pairs"):
        info = json.loads((d / "info.json").read_text())
        src = np.load(d / "src.npy")
        tgt = np.load(d / "tgt.npy")
        T_gt = np.loadtxt(d / "gt.txt")
        i, j = info["gt_log_entry"]
        rec = records[(info["benchmark"], info["scene"], i, j)]
        # The 3DSmoothNet pair's tgt was displaced after publication: gt.txt = D @ gt.log, so an
        # estimate maps back to the gt.log frame through inv(D).
        disp_path = d / "T_displacement.txt"
        D = np.loadtxt(disp_path) if disp_path.is_file() else np.eye(4)
        for seed in args.seeds:
            T, src_c, tgt_c, seconds, pass_kept = register(src, tgt, seed)
            corr_rmse = correspondence_rmse(src, tgt, np.eye(4) if T is None else T, T_gt, args.corr_radius)
            T_log = None if T is None else np.linalg.inv(D) @ T
            row = score_pair(rec, args.method, None, "all", T_log, src_c, tgt_c, {"total": seconds}, corr_rmse,
                             pass_kept=pass_kept)
            row.IR = inlier_ratio(src_c, tgt_c, T_gt)  # the correspondences live in the files' frames
            row.scene = d.name
            rows.append(row)
            tqdm.write(f"{d.name:34s} seed {seed}: RRE {_f(row.RRE, '7.2f')} deg  RTE {_f(row.RTE, '.3f')} m  "
                       f"official RMSE {_f(row.rmse, '.3f')} m ({row.rr})  corr RMSE {corr_rmse:.3f} m  "
                       f"IR {row.IR:.3f}  {row.n_corr} corr  {seconds:.1f} s")
    summary = summarise(rows)
    setting = (f"method {args.method}" + (f" ({args.checkpoint})" if base == "rgm" else
               f", voxel {args.voxel_size} m, max_iteration {args.max_iteration}, confidence "
               f"{args.confidence}, mutual {not args.no_mutual}") + f", seeds {args.seeds}")
    if refine == "icp":
        dists = cfg.matching.icp_distances if base == "rgm" else icp_distances
        setting += f", point-to-plane ICP at {dists} m (beyond the paper)"
    print()
    print(format_scene_table(summary, f"Real 3DMatch sample pairs: {setting} (one row per pair, "
                                      f"averaged over seeds; RR official, j-i>1 only)"))
    if args.json:
        args.json.write_text(json.dumps({"setting": setting, "summary": summary,
                                         "rows": [json.loads(r.to_json()) for r in rows]}, indent=1))
    return 0


def _f(v, spec: str) -> str:
    return "n/a" if v is None else format(v, spec)


if __name__ == "__main__":
    sys.exit(main())
