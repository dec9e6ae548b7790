"""Write the SynthMatch val split as benchmark folders, so settings are chosen with the benchmark's
own protocol (official RR from gt.info, FMR, IR) on val rather than on the test splits.

    python -m benchmarks.val_benchmark --data-root data/synthmatch --out out/val_bench
    rgm-benchmark --split Synth3DLoMatch --benchmark-root out/val_bench \\
        --fragments-root data/synthmatch --method fpfh --out out/val/fpfh

Pairs come from <data-root>/val.pkl (tgt = rot @ src + trans), split into Synth3DMatch (overlap >
0.3) and Synth3DLoMatch (0.1-0.3) as the test split is; gt.info uses the manifest's overlap radius and
correspondence cap, the same function as the test split's. The split names say which overlap band
a folder holds; the scenes in it are val rooms (synth-val-NNN).
"""
from __future__ import annotations

import argparse
import json
import pickle
import re
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

from rgm_scene import paths
from rgm_scene.synthmatch.pairs import pair_information
from rgm_scene.synthmatch.split import BENCHMARKS, write_benchmark_files

FRAGMENT = re.compile(r"(synth-val-\d{3})/cloud_bin_(\d+)\.npy")


def val_entries(root: Path):
    """(scene, i, j, T (4, 4) mapping fragment j into i, overlap) per val.pkl pair."""
    with open(root / "val.pkl", "rb") as fh:
        data = pickle.load(fh)
    out = []
    for k, (s, t) in enumerate(zip(data["src"], data["tgt"])):
        ms, mt = FRAGMENT.fullmatch(s), FRAGMENT.fullmatch(t)
        if not ms or not mt or ms.group(1) != mt.group(1):
            raise ValueError(f"val.pkl pair {k}: expected synth-val-NNN/cloud_bin_K.npy in one scene, got {s}, {t}")
        T = np.eye(4)
        T[:3, :3] = np.asarray(data["rot"][k], dtype=np.float64)
        T[:3, 3] = np.asarray(data["trans"][k], dtype=np.float64).reshape(3)
        out.append((ms.group(1), int(mt.group(2)), int(ms.group(2)), T, float(data["overlap"][k])))
    return out


def write_val_benchmark(root: Path, out: Path) -> dict:
    """Write <out>/<benchmark>/<scene>/gt.log, gt.info, gt_overlap.log; returns pair counts."""
    manifest = json.loads((root / "manifest.json").read_text())
    val = manifest.get("splits", {}).get("val")
    if not isinstance(val, dict) or "params" not in val:
        raise ValueError(f"{root / 'manifest.json'} has no val split (run rgm-synthmatch --split val)")
    params = val["params"]
    by_scene = defaultdict(list)
    for e in val_entries(root):
        by_scene[e[0]].append(e)
    counts = {b: 0 for b in BENCHMARKS}
    for scene, entries in sorted(by_scene.items()):
        frags = {k: np.load(root / scene / f"cloud_bin_{k}.npy") for k in
                 sorted({e[1] for e in entries} | {e[2] for e in entries})}
        n = len(list((root / scene).glob("cloud_bin_*.npy")))
        pairs = [(i, j, ov, T, pair_information(frags[j], frags[i], T, params["overlap_radius"],
                                                params["max_info_correspondences"]))
                 for _, i, j, T, ov in entries]
        for b, c in write_benchmark_files(out, scene, n, pairs).items():
            counts[b] += c
    return counts


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data-root", type=Path, default=paths.default_synth_root())
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    if not (args.data_root / "val.pkl").is_file():
        ap.error(f"{args.data_root / 'val.pkl'} not found (run rgm-synthmatch --split val)")
    if args.out.exists() and any(args.out.iterdir()):
        ap.error(f"{args.out} exists and is not empty; choose a new folder")
    counts = write_val_benchmark(args.data_root, args.out)
    print(" ".join(f"{b}: {c} pairs" for b, c in counts.items()), f"-> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
