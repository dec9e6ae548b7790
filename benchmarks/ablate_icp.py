"""Ablate ICP's coarse-to-fine correspondence distances (matching.icp_distance_voxels) from ONE inference
cache: RGM's RANSAC estimates refined by each schedule, scored with the benchmark's protocol.

Schedules are given in input voxels (the checkpoint's data.voxel_size), so one command serves both
configs. Choose on the val split (benchmarks/val_benchmark.py writes it as benchmark folders):

    python -m benchmarks.val_benchmark --out out/val_bench
    python -m benchmarks.ablate_icp --split Synth3DLoMatch --benchmark-root out/val_bench \\
        --fragments-root data/synthmatch --out out/ablate_icp/val_Synth3DLoMatch
"""
import argparse
import dataclasses
import json
import sys
from pathlib import Path

from rgm_scene.checkpoint import config_from_checkpoint, load_checkpoint
from rgm_scene.benchmark import BenchmarkRequest, run_benchmark
from rgm_scene.paths import default_checkpoint, default_synth_root
from rgm_scene.protocol import SPLITS
from rgm_scene.report import interval_note, pct_ci

DEFAULT_SCHEDULES = ["6,3,1.5", "3,1.5", "2,1,0.5", "2,1", "1.5"]


def parse_schedule(text: str):
    """'2,1,0.5' -> [2.0, 1.0, 0.5]: positive, coarse to fine (non-increasing)."""
    try:
        values = [float(x) for x in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"schedule {text!r}: expected voxel multiples such as 2,1,0.5") from None
    if not values or not all(v > 0 for v in values) or any(b > a for a, b in zip(values, values[1:])):
        raise argparse.ArgumentTypeError(f"schedule {text!r}: positive voxel multiples, coarse to fine")
    return values


def _row(label, res, k):
    r = res["per_num_corr"][str(k)]
    return {"schedule": label, "distances_m": res["refine"]["distances"] if res.get("refine") else None,
            "RR": r["RR"], "RR_ci": r["RR_ci"], "bootstrap": r["bootstrap"], "RR_pair_averaged": r["RR_pair_averaged"],
            "RRE": r["RRE"], "RTE": r["RTE"], "icp_s": res["timing_s_per_pair"].get("icp")}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--split", default="Synth3DLoMatch", choices=SPLITS)
    p.add_argument("--data-root", default=str(default_synth_root()))
    p.add_argument("--benchmark-root", default=None, help="<split>/<scene>/gt.log, gt.info (default: --data-root)")
    p.add_argument("--fragments-root", default=None, help="<scene>/cloud_bin_<k>.* (default: --data-root)")
    p.add_argument("--checkpoint", default=str(default_checkpoint()))
    p.add_argument("--out", required=True)
    p.add_argument("--schedules", type=parse_schedule, nargs="+", default=[parse_schedule(s) for s in DEFAULT_SCHEDULES],
                   help="ICP distances in input voxels, coarse to fine, e.g. 6,3,1.5 2,1,0.5")
    p.add_argument("--num-corr", type=int, default=5000, help="one top-k setting for the comparison")
    p.add_argument("--device", default="auto")
    p.add_argument("--max-pairs", type=int, default=None)
    a = p.parse_args(argv)
    if not Path(a.checkpoint).is_file():
        p.error(f"argument --checkpoint: file not found: {a.checkpoint}")
    cfg = config_from_checkpoint(load_checkpoint(a.checkpoint), a.checkpoint)
    voxel = cfg.data.voxel_size
    base = BenchmarkRequest(a.split, a.data_root, a.out, checkpoint=a.checkpoint, num_corr=[a.num_corr],
                            device=a.device, max_pairs=a.max_pairs, progress=False, log=lambda *_: None,
                            benchmark_root=a.benchmark_root, fragments_root=a.fragments_root)
    rows = [_row("RANSAC only (rgm)", run_benchmark(base), a.num_corr)]
    for sched in a.schedules:
        m = dataclasses.replace(cfg.matching, icp_distance_voxels=list(sched))
        res = run_benchmark(dataclasses.replace(base, method="rgm+icp", cfg=dataclasses.replace(cfg, matching=m)))
        rows.append(_row(",".join(f"{f:g}" for f in sched), res, a.num_corr))
    out = Path(a.out)
    (out / "ablate_icp.json").write_text(json.dumps(rows, indent=2))
    root = a.benchmark_root or a.data_root
    lines = [f"ICP schedule ablation on {a.split} from {root}, top-{a.num_corr}, voxel {voxel:g} m, one inference "
             f"cache; RRE / RTE: mean over successes; {interval_note(rows)}",
             "| ICP distances (voxels) | metres | RR % (scene-avg) | RR % (pair-avg) | RRE deg | RTE cm | ICP s / pair |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        metres = "-" if r["distances_m"] is None else " / ".join(f"{d:g}" for d in r["distances_m"])
        pair = "n/a" if r["RR_pair_averaged"] is None else f"{100 * r['RR_pair_averaged']:.1f}"
        rre = "n/a" if r["RRE"] is None else f"{r['RRE']:.2f}"
        rte = "n/a" if r["RTE"] is None else f"{100 * r['RTE']:.1f}"
        icp = "-" if r["icp_s"] is None else f"{r['icp_s']:.3f}"
        lines.append(f"| {r['schedule']} | {metres} | {pct_ci(r, 'RR').strip()} | {pair} | {rre} | {rte} | {icp} |")
    table = "\n".join(lines) + "\n"
    (out / "ablate_icp.md").write_text(table)
    print(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
