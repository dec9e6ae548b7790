"""Open3D vs our batched torch RANSAC: time and success rate at the published 50k hypotheses.

Cells: 1000 and 5000 correspondences x 50 / 90 / 95 % outliers, on synthetic problems (uniform
points in a 3 m box, random rotation and translation, 5 mm noise, outliers uniform in the target's
box). Success: rotation error < 2 deg and translation error < 5 cm. Both backends run in this
process on the same problems; the speed-up is the ratio of their mean times per problem.

    python -m benchmarks.perf_ransac [--problems N] [--open3d-problems M] [--json PATH]
"""
import argparse
import json
import platform
import time

import numpy as np
import torch

from rgm_scene.estimators import ransac
from rgm_scene.synthetic import correspondence_problem, transform_errors


def run_cell(backend, K, outlier_ratio, n_problems, max_iteration, device):
    times, ok, rre_list, rte_list = [], 0, [], []
    for p in range(n_problems):
        X, Y, T = correspondence_problem(K, outlier_ratio, seed=10_000 * K + 100 * int(outlier_ratio * 100) + p)
        t0 = time.perf_counter()
        T_est = ransac(X, Y, distance=0.05, max_iteration=max_iteration, seed=p, backend=backend,
                       confidence=1.0, device=device if backend == "torch" else None)
        times.append(time.perf_counter() - t0)
        rre, rte = transform_errors(T_est, T)
        rre_list.append(rre)
        rte_list.append(rte)
        ok += (rre < 2.0) and (rte < 0.05)
    return {"backend": backend, "correspondences": K, "outlier_ratio": outlier_ratio,
            "problems": n_problems, "max_iteration": max_iteration,
            "mean_time_s": float(np.mean(times)), "min_time_s": float(np.min(times)),
            "success_rate": 100.0 * ok / n_problems,
            "median_rre_deg": float(np.median(rre_list)), "median_rte_m": float(np.median(rte_list))}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--problems", type=int, default=5, help="problems per cell for the torch backend")
    ap.add_argument("--open3d-problems", type=int, default=1,
                    help="problems per cell for Open3D (~9 s at 1000, ~57 s at 5000 correspondences)")
    ap.add_argument("--max-iteration", type=int, default=50000)
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000, 5000])
    ap.add_argument("--outliers", type=float, nargs="+", default=[0.5, 0.9, 0.95])
    ap.add_argument("--device", default="cpu", help="torch device for our backend")
    ap.add_argument("--json", help="write the results to this JSON file")
    args = ap.parse_args()
    if args.problems < 1 or args.open3d_problems < 1:
        raise ValueError("--problems and --open3d-problems must be >= 1")

    # Warm-up so that one-time allocations are not charged to the first cell.
    X, Y, _ = correspondence_problem(500, 0.5, 0)
    ransac(X, Y, max_iteration=2000, device=args.device)

    rows, summary = [], []
    print(f"{'K':>5} {'outl':>5} | {'open3d s':>9} {'succ%':>6} | {'torch s':>8} {'succ%':>6} | {'speed-up':>8}")
    for K in args.sizes:
        for o in args.outliers:
            r_o3d = run_cell("open3d", K, o, args.open3d_problems, args.max_iteration, None)
            r_t = run_cell("torch", K, o, args.problems, args.max_iteration, args.device)
            ratio = r_o3d["mean_time_s"] / r_t["mean_time_s"]
            rows += [r_o3d, r_t]
            summary.append({"correspondences": K, "outlier_ratio": o, "speedup": ratio,
                            "open3d_success": r_o3d["success_rate"], "torch_success": r_t["success_rate"]})
            print(f"{K:>5} {o:>5.2f} | {r_o3d['mean_time_s']:>9.2f} {r_o3d['success_rate']:>6.1f} | "
                  f"{r_t['mean_time_s']:>8.3f} {r_t['success_rate']:>6.1f} | {ratio:>7.1f}x", flush=True)
    worst = min(s["speedup"] for s in summary)
    met = worst >= 10.0
    print(f"slowest cell speed-up {worst:.1f}x: 10x target {'MET' if met else 'NOT met'} "
          f"(torch {args.problems} / Open3D {args.open3d_problems} problems per cell, "
          f"{torch.get_num_threads()} torch threads, device {args.device})")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"cells": rows, "summary": summary, "min_speedup": worst, "target_10x_met": met,
                       "torch_threads": torch.get_num_threads(), "device": args.device,
                       "torch": torch.__version__, "machine": platform.processor() or platform.machine()},
                      f, indent=2)


if __name__ == "__main__":
    main()
