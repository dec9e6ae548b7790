"""What the reliability checks of issue 20 cost on a normal pair, against the registration itself,
in one run: CPU seconds (time.process_time, one thread) of each added step, median of --repeats,
and their sum as a fraction of one ``pipeline.register`` call on the same pair.

    OMP_NUM_THREADS=1 NUMBA_NUM_THREADS=1 python -m benchmarks.perf_reliability \
        --pair ../shared/data/3dmatch/pairs/redkitchen_0_5_regtr

The added steps on the path of rgm-register: the robust spread of scan_warnings (percentiles; the
old bounding box is subtracted), the superpoint count of both clouds, the evidence (one KD-tree on
the voxelised target and a query of the source), the flush-to-zero switch around every KD-tree
(a build and its queries) and the temporary-name writes with their renames.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np


from rgm_scene.checkpoint import load_model
from rgm_scene.confidence import evidence
from rgm_scene.outputs import OutputSet
from rgm_scene.paths import default_checkpoint
from rgm_scene.pipeline import register, superpoint_count
from rgm_scene.runtime import denormals_kept, flush_denormals


def cpu(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.process_time()
        fn()
        times.append(time.process_time() - t0)
    return statistics.median(times)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pair", required=True, help="folder with src.npy and tgt.npy (metres)")
    ap.add_argument("--checkpoint", default=str(default_checkpoint()))
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    flush_denormals()   # as the commands run
    src = np.load(Path(a.pair) / "src.npy").astype(np.float64)
    tgt = np.load(Path(a.pair) / "tgt.npy").astype(np.float64)
    model, cfg, dev, _ = load_model(a.checkpoint, "cpu")
    t0 = time.process_time()
    reg = register(model, src, tgt, cfg, dev, refine="icp")
    t_register = time.process_time() - t0
    corr, T = reg.correspondences, reg.transform

    def spread_old():
        return [float(np.ptp(x, axis=0).max()) for x in (src, tgt)]

    def spread_new():
        return [float(np.ptp(np.percentile(x, [1, 99], axis=0), axis=0).max()) for x in (src, tgt)]

    def switches():  # a tree build and two queries per KD-tree on the path; four trees
        for _ in range(12):
            with denormals_kept():
                pass

    with tempfile.TemporaryDirectory() as tmp:
        def writes():
            outs = OutputSet(Path(tmp), ("a.txt", "b.txt", "c.txt", "d.txt", "summary.json"))
            outs.clear_previous()
            with outs.writing():
                for n in outs.names:
                    outs.temp(n).write_text("x")

        steps = {
            "robust spread (percentiles) minus the bounding box": max(cpu(spread_new, a.repeats) - cpu(spread_old, a.repeats), 0.0),
            "superpoint count, src + tgt": cpu(lambda: [superpoint_count(x, cfg) for x in (reg.src, reg.tgt)], a.repeats),
            "evidence (inliers, fitness)": cpu(lambda: evidence(T, corr.src, corr.tgt, reg.src, reg.tgt,
                                                                cfg.matching.ransac_distance), a.repeats),
            "denormals switch around the KD-trees (12 switches)": cpu(switches, a.repeats),
            "temporary names + renames (5 files)": cpu(writes, a.repeats),
        }
    added = sum(steps.values())
    result = {"pair": str(a.pair), "register_cpu_s": t_register, "steps_cpu_s": steps, "added_cpu_s": added,
              "added_fraction": added / t_register, "threads": os.environ.get("OMP_NUM_THREADS")}
    for k, v in steps.items():
        print(f"{k:55s} {1000 * v:8.2f} ms")
    print(f"{'register() on the pair (network, RANSAC, ICP)':55s} {1000 * t_register:8.0f} ms")
    print(f"added: {1000 * added:.1f} ms = {100 * added / t_register:.2f} % of a registration")
    if a.json:
        Path(a.json).write_text(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
