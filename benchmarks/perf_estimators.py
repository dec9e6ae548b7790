"""SC2-PCR vs RANSAC (our torch backend) on the same synthetic correspondences: seconds and success.

Cells: K correspondences (default 1000) x inlier ratios (default 2, 5, 10, 30 %), problems from
rgm_scene.synthetic.correspondence_problem (uniform points in a 3 m box, random rigid motion, 5 mm
noise, outliers uniform in the target's box). Per cell: SC2 (rgm_scene.sc2, the paper's settings),
RANSAC at the project's 50k hypotheses, and RANSAC at SC2's time budget (as many hypotheses as
RANSAC scores in SC2's mean time, from its measured rate). Success: rotation error < 2 deg and
translation error < 5 cm. Ratios are of mean times measured in this run, so a loaded machine slows
both alike; the 50 ms target is for 1000 correspondences on 2 threads. SC2's time is also given in
units of one float32 (K, K) @ (K, K) product timed in the same run (SC2 costs about 0.8 of them in
flops), so a figure from a loaded machine can be carried to another.

    OMP_NUM_THREADS=2 python -m benchmarks.perf_estimators [--threads 2] [--problems 3] [--json PATH]
"""
import argparse
import json
import platform
import time

import numpy as np
import torch

from rgm_scene.estimators import ransac
from rgm_scene.sc2 import sc2
from rgm_scene.synthetic import correspondence_problem, transform_errors

TARGET_S = 0.050


def _cell(run, problems):
    """Mean seconds and success rate (%) of ``run(X, Y, p) -> T`` over the problems."""
    times, ok = [], 0
    for p, (X, Y, T) in enumerate(problems):
        t0 = time.perf_counter()
        T_est = run(X, Y, p)
        times.append(time.perf_counter() - t0)
        rre, rte = transform_errors(T_est, T)
        ok += (rre < 2.0) and (rte < 0.05)
    return float(np.mean(times)), 100.0 * ok / len(problems)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--problems", type=int, default=3)
    ap.add_argument("--size", type=int, default=1000)
    ap.add_argument("--inliers", type=float, nargs="+", default=[0.02, 0.05, 0.10, 0.30])
    ap.add_argument("--max-iteration", type=int, default=50000, help="RANSAC's full budget")
    ap.add_argument("--json", help="write the results to this JSON file")
    args = ap.parse_args()
    if args.problems < 1 or args.threads < 1:
        raise ValueError("--problems and --threads must be >= 1")
    torch.set_num_threads(args.threads)
    X, Y, _ = correspondence_problem(args.size, 0.5, 0)
    sc2(X, Y)                                   # warm-up: one-time allocations
    ransac(X, Y, max_iteration=2000)

    A = torch.rand(args.size, args.size)
    t0 = time.perf_counter()
    for _ in range(5):
        A @ A
    t_mm = (time.perf_counter() - t0) / 5
    cells = []
    print(f"{'K':>5} {'inl%':>5} | {'sc2 s':>7} {'succ%':>6} | {'ransac s':>8} {'succ%':>6} | "
          f"{'ransac@sc2 hyp':>14} {'succ%':>6} | {'time ratio':>10} {'sc2/matmul':>10}")
    for ratio in args.inliers:
        problems = [correspondence_problem(args.size, 1.0 - ratio, seed=7_000 + 100 * int(round(ratio * 100)) + p)
                    for p in range(args.problems)]
        t_sc2, s_sc2 = _cell(lambda X, Y, p: sc2(X, Y), problems)
        t_r, s_r = _cell(lambda X, Y, p: ransac(X, Y, distance=0.05, max_iteration=args.max_iteration, seed=p),
                         problems)
        budget = max(1, int(args.max_iteration * t_sc2 / t_r))   # hypotheses RANSAC scores in SC2's time
        _, s_b = _cell(lambda X, Y, p: ransac(X, Y, distance=0.05, max_iteration=budget, seed=p), problems)
        cells.append({"correspondences": args.size, "inlier_ratio": ratio, "problems": args.problems,
                      "sc2_s": t_sc2, "sc2_success": s_sc2, "ransac_s": t_r, "ransac_success": s_r,
                      "ransac_at_sc2_time_hypotheses": budget, "ransac_at_sc2_time_success": s_b,
                      "ransac_over_sc2_time": t_r / t_sc2, "sc2_over_matmul": t_sc2 / t_mm})
        print(f"{args.size:>5} {100 * ratio:>5.1f} | {t_sc2:>7.3f} {s_sc2:>6.1f} | {t_r:>8.3f} {s_r:>6.1f} | "
              f"{budget:>14d} {s_b:>6.1f} | {t_r / t_sc2:>9.1f}x {t_sc2 / t_mm:>10.1f}", flush=True)
    worst = max(c["sc2_s"] for c in cells)
    met = worst <= TARGET_S
    print(f"slowest sc2 cell {1000 * worst:.1f} ms per pair: {1000 * TARGET_S:.0f} ms target "
          f"{'MET' if met else 'NOT met'} ({args.threads} torch threads, {args.problems} problems per cell; "
          f"one {args.size}^2 float32 matmul: {1000 * t_mm:.1f} ms)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"cells": cells, "slowest_sc2_s": worst, "target_met": met, "threads": args.threads,
                       "matmul_s": t_mm,
                       "torch": torch.__version__, "machine": platform.processor() or platform.machine()},
                      f, indent=2)


if __name__ == "__main__":
    main()
