"""Does a checkpoint depend on the clouds' absolute orientation, beyond their relative pose?

For every ``--every``-th counted pair of a val benchmark split (``python -m benchmarks.val_benchmark``),
the pipeline (pipeline.infer and its kept pass's own estimate, test-time passes as configured, no
rotation search) runs three times: on the pair as given; with both clouds turned by one random
rotation (seeded by the pair's index), so that their relative pose is unchanged; and with both
turned 90 degrees about the camera's y axis. A rotation-invariant model scores the same on all
three. Prints the official RR (gt.info RMSE <= 0.2 m) of each and writes ``<out>/orientation.md``.

    python -m benchmarks.orientation_dependence --benchmark-root out/val_bench \\
        --fragments-root data/synthmatch --split Synth3DLoMatch --every 4 --out out/orientation
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from rgm_scene.benchmark.context import load_pair
from rgm_scene.checkpoint import load_model
from rgm_scene.data.threedmatch import load_benchmark
from rgm_scene.geometry import apply_transform, voxelize
from rgm_scene.metrics import pair_registration
from rgm_scene.paths import default_checkpoint
from rgm_scene.pipeline import infer, score_pass


def turns(n: int) -> dict:
    """The three poses of pair ``n``: rotations (3, 3) applied to both clouds about the origin."""
    return {"as given": np.eye(3), "both turned at random": Rotation.random(random_state=n).as_matrix(),
            "both turned 90 deg about the camera's y axis": Rotation.from_euler("y", 90, degrees=True).as_matrix()}


def registered(model, cfg, rec, src, tgt, R: np.ndarray) -> bool:
    """Whether the pipeline's kept-pass estimate on (R src, R tgt), taken back to the original
    frames, registers ``rec`` by the official criterion."""
    M = np.eye(4)
    M[:3, :3] = R
    out = infer(model, apply_transform(src, M), apply_transform(tgt, M), cfg, "cpu")
    # with a guard (test_time_iterations > 1) infer has already made the kept pass's estimate
    T = out.estimate.transform if out.estimate is not None else score_pass(out, cfg.matching, 0, "cpu")[1]
    return bool(pair_registration(rec, None if T is None else np.linalg.inv(M) @ T @ M)[2])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--benchmark-root", required=True, help="val benchmark lists (benchmarks.val_benchmark)")
    ap.add_argument("--fragments-root", required=True, help="the val fragments (data/synthmatch)")
    ap.add_argument("--split", required=True, choices=("Synth3DMatch", "Synth3DLoMatch"))
    ap.add_argument("--every", type=int, default=1, help="every Nth pair of the split (gt.log order)")
    ap.add_argument("--checkpoint", default=str(default_checkpoint()))
    ap.add_argument("--out", required=True, type=Path)
    a = ap.parse_args(argv)
    if a.every < 1:
        ap.error(f"--every must be >= 1, got {a.every}")
    for flag, path in (("--benchmark-root", a.benchmark_root), ("--fragments-root", a.fragments_root),
                       ("--checkpoint", a.checkpoint)):
        if not Path(path).exists():
            ap.error(f"{flag}: not found: {path}")
    page = a.out / "orientation.md"
    if page.exists():
        ap.error(f"--out: {page} exists (choose another folder)")
    model, cfg, _, _ = load_model(a.checkpoint, "cpu")
    records = [(n, rec) for n, rec in enumerate(load_benchmark(a.benchmark_root, a.split)[::a.every])
               if pair_registration(rec, None)[0] == "counted"]
    if not records:
        ap.error(f"no counted pairs (j - i > 1) in every {a.every}th pair of {a.split}")
    hits = {name: 0 for name in turns(0)}
    for n, rec in records:
        src, tgt = (voxelize(x, cfg.data.voxel_size) for x in load_pair(a.fragments_root, rec))
        for name, R in turns(n).items():
            hits[name] += registered(model, cfg, rec, src, tgt, R)
    lines = [f"# Absolute orientation: {a.split}, every {a.every}th val pair ({len(records)} counted), "
             f"checkpoint {a.checkpoint}", "", "| both clouds | RR % |", "|---|---|"]
    lines += [f"| {name} | {100.0 * k / len(records):.1f} |" for name, k in hits.items()]
    a.out.mkdir(parents=True, exist_ok=True)
    page.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
