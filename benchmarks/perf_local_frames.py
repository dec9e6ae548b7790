"""Speed of the KPConv local frames (kpconv.local_frames, KPFCNConfig.local_frames), in one run.

Rows:
  * the reference points of every level (torch), then the frames of every neighbour and pool table
    of a pair's pyramid: the Numba kernel (Jacobi
    eigenvectors, kpconv.cpu_kernels.local_frames_kernel) against the torch path built on
    torch.linalg.eigh, with the share of queries whose frames agree to 1e-6 (the axes of a repeated
    eigenvalue are arbitrary in both);
  * the KPFCN forward of that pair at one width, plain and in local frames (what the option costs).
Inputs: the real pair shared/data/3dmatch/pairs/redkitchen_0_5_regtr (a generated room-corner pair
stands in without it, and a line says which) at the first voxel given. Medians of --repeats runs
after a warm-up call, torch and Numba on --threads threads each.

    python -m benchmarks.perf_local_frames [--voxel 0.05] [--width 32] [--repeats 5] [--threads 1] [--json out.json]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numba
import numpy as np
import torch

from benchmarks._common import real_or_generated_pair, timed, write_json
from kpconv.config import KPFCNConfig
from kpconv.fcn import KPFCN
from kpconv.grid import grid_subsample
from kpconv.local_frames import local_frames, reference_points
from kpconv.pyramid import build_pyramid
from rgm_scene.paths import shared_3dmatch


def _tables(pyr):
    """(name, queries, supports, table, query lengths) of every KPConv's table."""
    out = [(f"neighbours L{l}", pyr.points[l], pyr.points[l], pyr.neighbors[l], pyr.lengths[l])
           for l in range(len(pyr.points))]
    out += [(f"pools L{l}->L{l + 1}", pyr.points[l + 1], pyr.points[l], pyr.pools[l], pyr.lengths[l + 1])
            for l in range(len(pyr.pools))]
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--voxel", type=float, default=0.05, help="first voxel, metres (0.05: the CPU models)")
    ap.add_argument("--width", type=int, default=32, help="KPFCN first_feats_dim for the forward rows")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--data", type=Path, default=shared_3dmatch())
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    if not args.voxel > 0 or args.width < 1 or args.repeats < 1 or args.threads < 1:
        ap.error("--voxel must be > 0 and --width, --repeats, --threads >= 1")
    torch.set_num_threads(args.threads)
    numba.set_num_threads(min(args.threads, numba.config.NUMBA_NUM_THREADS))
    src, tgt, desc = real_or_generated_pair(args.data, "redkitchen_0_5_regtr")
    pts, lengths = grid_subsample(np.concatenate([src, tgt]), np.array([len(src), len(tgt)]), args.voxel)
    pyr = build_pyramid(pts, lengths, 4, args.voxel, 2.5, [38, 36, 36, 38])
    print(f"data: {desc}, first voxel {args.voxel} m, {pts.shape[0]} points at level 0; "
          f"median of {args.repeats} after a warm-up, {args.threads} torch / Numba thread(s)")
    rows, total = [], {"numba": 0.0, "torch": 0.0}
    _, t_ref, _ = timed(lambda: [reference_points(p, n, pyr.points[-1], pyr.lengths[-1], 0.5)
                                 for p, n in zip(pyr.points, pyr.lengths)], args.repeats)
    print(f"reference points of all 4 levels (sigma 0.5 m, torch): {t_ref:.4f} s")
    print(f"{'table':22s} {'queries':>8s} {'numba s':>9s} {'torch s':>9s} {'ratio':>7s} {'agree':>7s}")
    for name, q, s, nb, ql in _tables(pyr):
        refs = reference_points(q, ql, pyr.points[-1], pyr.lengths[-1], 0.5)
        _, t_nb, a = timed(lambda: local_frames(q, s, nb, refs, cpu_kernels=True), args.repeats)
        _, t_th, b = timed(lambda: local_frames(q, s, nb, refs, cpu_kernels=False), args.repeats)
        agree = float(((a - b).abs().amax((1, 2)) < 1e-6).double().mean())
        total["numba"] += t_nb
        total["torch"] += t_th
        rows.append(dict(table=name, queries=int(q.shape[0]), numba_s=t_nb, torch_s=t_th, ratio=t_th / t_nb,
                         agree=agree))
        print(f"{name:22s} {q.shape[0]:8d} {t_nb:9.4f} {t_th:9.4f} {t_th / t_nb:6.2f}x {agree:7.4f}")
    print(f"{'all tables':22s} {'':8s} {total['numba']:9.4f} {total['torch']:9.4f} "
          f"{total['torch'] / total['numba']:6.2f}x")
    forward = {}
    for local in (False, True):
        cfg = KPFCNConfig(first_subsampling_dl=args.voxel, first_feats_dim=args.width, final_feats_dim=128,
                          group_norm_groups=8, local_frames=local)
        torch.manual_seed(0)
        net = KPFCN(cfg).eval()
        with torch.no_grad():
            _, forward[local], _ = timed(lambda: net(pyr), args.repeats)
    print(f"KPFCN forward (width {args.width}): plain {forward[False]:.3f} s, local frames {forward[True]:.3f} s "
          f"({forward[True] / forward[False]:.2f}x)")
    write_json(args.json, dict(data=desc, voxel=args.voxel, width=args.width, repeats=args.repeats,
                               threads=args.threads, tables=rows, frames_total=total, reference_points_s=t_ref,
                               forward_plain_s=forward[False], forward_local_frames_s=forward[True]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
