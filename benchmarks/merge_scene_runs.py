"""One split's table from runs that each scored some of its scenes (``rgm_scene.benchmark.merge``).

A run too long for one session (the rotation search on a full official list) is made scene by
scene: each scene's benchmark root links only that scene's official folder, each run's
results.json and pairs.jsonl are kept, and this script prints the split's table and per-scene table
as one run would, refusing runs that differ in a setting, overlap, or miss official pairs.

    python -m benchmarks.merge_scene_runs --split 3DLoMatch --benchmark-root <configs/benchmarks> \
        --runs benchmarks/records/held_out_search_turned/3DLoMatch/* [--allow-partial] [--out DIR]
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from rgm_scene.benchmark.merge import merge_scene_runs
from rgm_scene.protocol import SPLITS
from rgm_scene.report import format_scene_table, format_table, write_outputs


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="merge_scene_runs", description=__doc__.split("\n\n")[0])
    ap.add_argument("--split", required=True, choices=SPLITS)
    ap.add_argument("--benchmark-root", required=True, type=Path,
                    help="the official lists (<root>/<split>/<scene>/gt.log, gt.info)")
    ap.add_argument("--runs", required=True, nargs="+", type=Path,
                    help="run folders, each with results.json and pairs.jsonl (or per_checkpoint/*/pairs.jsonl)")
    ap.add_argument("--allow-partial", action="store_true",
                    help="summarise the scenes that have a run, and say which are missing")
    ap.add_argument("--out", type=Path, default=None, help="a new folder for the merged results.{json,csv,md}")
    return ap


def main(argv=None) -> int:
    ap = parser()
    a = ap.parse_args(argv)
    if a.out is not None and a.out.exists() and any(a.out.iterdir()):
        ap.error(f"--out {a.out} exists and is not empty: give a new folder")
    try:
        merged = merge_scene_runs(a.split, a.benchmark_root, a.runs, allow_partial=a.allow_partial)
    except (ValueError, FileNotFoundError) as exc:
        print(f"merge_scene_runs: error: {exc}", file=sys.stderr)
        return 1
    n_scenes = len(merged["checkpoint_per_scene"])
    if merged["scenes_missing"]:
        print(f"PARTIAL: {n_scenes} of {n_scenes + len(merged['scenes_missing'])} scenes; missing: "
              + ", ".join(merged["scenes_missing"]))
    print(format_table(merged))
    for k, summary in merged["per_num_corr"].items():
        print(format_scene_table(summary, f"{a.split}, top-{k}, per scene", markdown=False))
    print("checkpoints: " + json.dumps(merged["checkpoint_per_scene"]))
    if a.out is not None:
        write_outputs(a.out, merged)
        print(f"written: {a.out / 'results.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
