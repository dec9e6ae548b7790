"""RGM (a checkpoint) or FPFH + RANSAC on the 7 real 3DMatch sample pairs in shared/data/3dmatch/pairs.

The figures per pair and seed, and the summary: rgm_scene.real_pairs.

    python -m benchmarks.real_pairs --method fpfh --voxel-size 0.025 --max-iteration 50000 --seeds 0 1 2
    python -m benchmarks.real_pairs --method rgm

``rgm+icp`` / ``fpfh+icp`` refine each RANSAC estimate with point-to-plane ICP (beyond the paper):
RGM on its voxelised clouds with its checkpoint config's matching.icp_distance_voxels, FPFH on the clouds
it voxelised with --icp-distances (default 2, 1, 0.5 x --voxel-size).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from tqdm import tqdm

from rgm_scene.config import default_icp_distances
from rgm_scene.paths import default_checkpoint, shared_3dmatch
from rgm_scene.protocol import METHODS, split_method
from rgm_scene.real_pairs import CORR_RADIUS, fpfh_registerer, load_real_pairs, rgm_registerer, score_real_pairs
from rgm_scene.report import format_scene_table, summarise


def main(argv=None, progress: bool = True) -> int:
    """The command; ``progress=False`` (or --no-progress) hides the bar, which is also hidden when
    stderr is not a terminal."""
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
    ap.add_argument("--corr-radius", type=float, default=CORR_RADIUS,
                    help="ground-truth correspondence radius of the correspondence RMSE (metres)")
    ap.add_argument("--icp-distances", type=float, nargs="+", default=None,
                    help="fpfh+icp: ICP correspondence distances in metres, coarse to fine "
                         "(default 2, 1, 0.5 x --voxel-size)")
    ap.add_argument("--icp-max-iteration", type=int, default=30, help="fpfh+icp: iterations per ICP stage")
    ap.add_argument("--json", type=Path, default=None, help="write per-pair rows here")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)
    progress = progress and not args.no_progress
    base, refine = split_method(args.method)
    if any(not d > 0 for d in args.icp_distances or ()) or args.icp_max_iteration < 1:
        ap.error("--icp-distances must be positive metres and --icp-max-iteration >= 1")

    try:
        pairs = load_real_pairs(args.root)
    except FileNotFoundError as exc:
        print(exc, file=sys.stderr)
        return 2
    if base == "rgm":
        register = rgm_registerer(args.checkpoint, args.device, refine)
    else:
        register = fpfh_registerer(args.voxel_size, args.max_iteration, not args.no_mutual, args.confidence,
                                   refine, args.icp_distances, args.icp_max_iteration)
    rows = score_real_pairs(pairs, register, args.method, args.seeds, args.corr_radius, log=tqdm.write,
                            progress=progress)
    summary = summarise(rows)
    setting = (f"method {args.method}" + (f" ({args.checkpoint})" if base == "rgm" else
               f", voxel {args.voxel_size} m, max_iteration {args.max_iteration}, confidence "
               f"{args.confidence}, mutual {not args.no_mutual}") + f", seeds {args.seeds}")
    if refine == "icp":
        setting += (", point-to-plane ICP at the checkpoint config's matching.icp_distance_voxels" if base == "rgm" else
                    ", point-to-plane ICP at " + ", ".join(
                        f"{d:g}" for d in args.icp_distances or default_icp_distances(args.voxel_size)) + " m")
    print()
    print(format_scene_table(summary, f"Real 3DMatch sample pairs: {setting} (one row per pair, "
                                      f"averaged over seeds; RR official, j-i>1 only)"))
    if args.json:
        args.json.write_text(json.dumps({"setting": setting, "summary": summary,
                                         "rows": [json.loads(r.to_json()) for r in rows]}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
