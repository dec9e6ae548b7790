"""SynthMatch next to the real 3DMatch: overlap histograms and per-fragment point counts.

Usage: python -m benchmarks.synthmatch_stats --root data/synthmatch [--real ../shared/data/3dmatch]

Overlaps: for each benchmark (Synth3DMatch vs 3DMatch, Synth3DLoMatch vs 3DLoMatch) the
gt_overlap.log value of every gt.log pair, plus all pairs of gt_overlap.log. Point counts: every
generated test fragment vs the real 2.5 cm voxelised fragments in pairs/ (unique fragments).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from rgm_scene.data.gt_files import read_gt_log, read_gt_overlap

REPO = Path(__file__).resolve().parents[1]
BINS = [0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 1.0]
_FULL_RES = 100_000   # real fragments above this are the raw full-resolution ones, not vox


def benchmark_overlaps(bench_dir: Path):
    """(overlaps of the gt.log pairs, overlaps of every gt_overlap.log pair) over all scenes."""
    listed, every = [], []
    scenes = sorted(d for d in bench_dir.iterdir() if d.is_dir())
    if not scenes:
        raise FileNotFoundError(f"no scene folders under {bench_dir}")
    for scene in scenes:
        ov = {(i, j): o for i, j, o in read_gt_overlap(scene / "gt_overlap.log")}
        every += list(ov.values())
        for i, j, _, _ in read_gt_log(scene / "gt.log"):
            if (i, j) not in ov:
                raise ValueError(f"{scene / 'gt_overlap.log'}: no line for gt.log pair ({i}, {j})")
            listed.append(ov[(i, j)])
    return np.array(listed), np.array(every)


def real_vox_counts(pairs_dir: Path) -> np.ndarray:
    seen = {}
    for e in json.loads((pairs_dir / "pairs_index.json").read_text()):
        for side in ("src", "tgt"):
            n = int(e[f"{side}_points"])
            if n < _FULL_RES:
                seen[(e["scene"], e[f"{side}_fragment"])] = n
    return np.array(sorted(seen.values()))


def synth_counts(root: Path, split: str = "test") -> np.ndarray:
    counts = [np.load(f, mmap_mode="r").shape[0]
              for f in sorted(root.glob(f"synth-{split}-*/cloud_bin_*.npy"))]
    if not counts:
        raise FileNotFoundError(f"no synth-{split}-*/cloud_bin_*.npy under {root}")
    return np.array(counts)


def _hist(x: np.ndarray) -> list:
    h, _ = np.histogram(x, bins=BINS)
    return [100.0 * v / max(len(x), 1) for v in h]


def _stats(x: np.ndarray) -> str:
    return (f"{len(x):6d} {x.min():8.3f} {np.percentile(x, 25):8.3f} {np.median(x):8.3f} "
            f"{np.percentile(x, 75):8.3f} {x.max():8.3f}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--root", default=str(REPO / "data" / "synthmatch"))
    ap.add_argument("--real", default=str(REPO.parent / "shared" / "data" / "3dmatch"))
    args = ap.parse_args(argv)
    root, real = Path(args.root), Path(args.real)
    rows = []
    for synth, official in (("Synth3DMatch", "3DMatch"), ("Synth3DLoMatch", "3DLoMatch")):
        s_listed, s_all = benchmark_overlaps(root / synth)
        rows.append((synth + " pairs", s_listed))
        if (real / "benchmarks" / official).is_dir():
            r_listed, r_all = benchmark_overlaps(real / "benchmarks" / official)
            rows.append((official + " pairs (real)", r_listed))
    rows.append(("Synth all i<j", s_all))
    if (real / "benchmarks").is_dir():
        rows.append(("3DMatch all i<j (real)", r_all))
    else:
        print(f"(real data not found at {real}: synthetic numbers only)")

    head = "".join(f"{BINS[k]:.1f}-{BINS[k + 1]:.1f} ".rjust(9) for k in range(len(BINS) - 1))
    print("Overlap (fraction of src within 3.75 cm), % of pairs per bin")
    print(f"{'set':26s}{'n':>6s} {head}  median")
    for name, x in rows:
        print(f"{name:26s}{len(x):6d} " + "".join(f"{v:8.1f} " for v in _hist(x)) + f"  {np.median(x):.3f}")

    print("\nOverlap summary: n, min, q25, median, q75, max")
    for name, x in rows:
        print(f"{name:26s}{_stats(x)}")

    print("\nPoints per fragment (2.5 cm voxels): n, min, q25, median, q75, max")
    s = synth_counts(root)
    print(f"{'SynthMatch test':26s}{len(s):6d} {s.min():8d} {np.percentile(s, 25):8.0f} {np.median(s):8.0f} "
          f"{np.percentile(s, 75):8.0f} {s.max():8d}   in 15-25k: {100 * np.mean((s >= 15000) & (s <= 25000)):.0f} %")
    if (real / "pairs").is_dir():
        r = real_vox_counts(real / "pairs")
        print(f"{'3DMatch vox (real pairs/)':26s}{len(r):6d} {r.min():8d} {np.percentile(r, 25):8.0f} "
              f"{np.median(r):8.0f} {np.percentile(r, 75):8.0f} {r.max():8d}   values: {r.tolist()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
