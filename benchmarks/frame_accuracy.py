"""How close the Manhattan-frame rotation hypotheses come to the ground truth (no network).

For every ``--every``-th pair of a benchmark split (SynthMatch val lists from
``python -m benchmarks.val_benchmark``, or any 3DMatch-layout root), both fragments are voxelised
at ``--voxel`` and their Manhattan frames estimated (rgm_scene.manhattan, normals within
``--normal-radius``, axes fitted within ``--angle``); the best of the 24 hypotheses M_tgt G M_src^T
is compared with the gt.log rotation. Prints the share of pairs within 2 / 5 / 10 / 20 degrees and
the median error. The hypotheses turn with either cloud, so the figure holds for turned pairs too.

    python -m benchmarks.frame_accuracy --benchmark-root out/val_bench --fragments-root data/synthmatch \\
        --split Synth3DLoMatch --normal-radius 0.25 --angle 10
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from rgm_scene.data.threedmatch import fragment_path, load_benchmark, load_fragment
from rgm_scene.geometry import rotation_error_deg, voxelize
from rgm_scene.manhattan import cloud_frame, frame_turns

THRESHOLDS_DEG = (2, 5, 10, 20)


def best_errors(records, fragments_root, voxel: float, radius: float, angle: float) -> np.ndarray:
    """(P,) degrees from each record's gt rotation to the nearest of its 24 frame hypotheses
    (src = fragment j, tgt = fragment i; each fragment's frame estimated once)."""
    frames = {}

    def frame(scene, k):
        if (scene, k) not in frames:
            pts = voxelize(load_fragment(fragment_path(fragments_root, scene, k)), voxel)
            frames[(scene, k)] = cloud_frame(pts, radius, angle).R
        return frames[(scene, k)]
    return np.array([min(rotation_error_deg(H, r.transform[:3, :3])
                         for H in frame_turns(frame(r.scene, r.j), frame(r.scene, r.i))) for r in records])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--benchmark-root", required=True)
    ap.add_argument("--fragments-root", required=True)
    ap.add_argument("--split", required=True)
    ap.add_argument("--every", type=int, default=1, help="every Nth pair of the split (gt.log order)")
    ap.add_argument("--voxel", type=float, default=0.05, help="metres (the shipped config's data.voxel_size)")
    ap.add_argument("--normal-radius", type=float, default=0.25, help="metres (matching.frame_normal_radius)")
    ap.add_argument("--angle", type=float, default=10.0, help="degrees (matching.frame_angle_deg)")
    a = ap.parse_args(argv)
    if a.every < 1 or not (a.voxel > 0 and a.normal_radius > 0 and 0 < a.angle < 45):
        ap.error("--every must be >= 1, --voxel and --normal-radius > 0, --angle in (0, 45)")
    for flag, path in (("--benchmark-root", a.benchmark_root), ("--fragments-root", a.fragments_root)):
        if not Path(path).is_dir():
            ap.error(f"{flag}: not a folder: {path}")
    records = load_benchmark(a.benchmark_root, a.split)[::a.every]
    if not records:
        ap.error(f"no pairs in every {a.every}th pair of {a.split}")
    err = best_errors(records, a.fragments_root, a.voxel, a.normal_radius, a.angle)
    print(f"{a.split}: {len(err)} pairs, normal radius {a.normal_radius:g} m, angle {a.angle:g} deg: "
          + ", ".join(f"{100.0 * (err < t).mean():.1f} % within {t} deg" for t in THRESHOLDS_DEG)
          + f"; median {np.median(err):.2f} deg")
    return 0


if __name__ == "__main__":
    sys.exit(main())
