"""Radius-neighbour backends side by side on the searches of one KPFCN pyramid, in one run.

Backends (all give the same (Nq, K) capped, shadow-padded array; checked here against Numba):
  numba        kpconv.neighbors.radius_neighbors (cell grid, CPU threads): the reference
  keops        kpconv.neighbors_keops.radius_neighbors_keops (block-sparse KeOps ranges)
  keops-dense  the same with block_sparse=False (every pair of one batch element, block-diagonal)
  torch        kpconv.neighbors._radius_neighbors_torch (chunked brute force, float64)
Searches: per level l, neighbours (l -> l, r_l, limit_l), pools (l+1 -> l, r_l, limit_l) and
upsamples (l -> l+1, 2 r_l, limit_{l+1}), the 10 calls of build_pyramid at the 3DMatch settings
(dl0 0.025 m, 4 levels, limits 38/36/36/38). Input: a real pair from shared/data/3dmatch/pairs
voxelised at 0.025 m; without it (a clone), a generated room scan of similar size and density.

Each timing is the median of --repeats runs (one if the warm-up took over 5 s) after one warm-up
run; the warm-up absorbs pykeops' module load (its compile, once per K bucket, is cached on disk; the cold compile into an empty
cache is timed separately in a subprocess). Numba always runs on CPU; with --device cuda the
keops and torch backends get CUDA tensors (timed with synchronisation).

    python -m benchmarks.perf_neighbors_backends [--device cpu|cuda] [--repeats 3] [--json out.json]
        [--data shared/data/3dmatch] [--pair redkitchen_0_5_regtr] [--skip torch] [--no-compile-time]

On a machine shared with other jobs, OpenMP's default busy waiting (torch and the KeOps CPU code
share libgomp) slows the keops backend several-fold; OMP_WAIT_POLICY=PASSIVE in the environment
shows what it does on an unloaded machine. The script prints the load average and these settings.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

from kpconv.grid import grid_subsample
from kpconv.neighbors import _radius_neighbors_torch, radius_neighbors
from kpconv.neighbors_keops import keops_available, radius_neighbors_keops
from benchmarks._common import timed
from rgm_scene.paths import shared_3dmatch

REPO = Path(__file__).resolve().parents[1]

DL0 = 0.025
RADIUS_RATIO = 2.5
LIMITS = [38, 36, 36, 38]
BACKENDS = ("numba", "keops", "keops-dense", "torch")


def generated_pair(seed=0):
    """Two overlapping scans of a procedural room (floor, three walls, boxes), each (N, 3) float32
    metres, about 20k points after voxelisation at 0.025 m: a stand-in of a 3DMatch pair."""
    rng = np.random.default_rng(seed)

    def plane(origin, u, v):
        u, v = np.asarray(u, float), np.asarray(v, float)
        n = int(np.linalg.norm(np.cross(u, v)) * 5000)  # about 3 points per 2.5 cm voxel
        return np.asarray(origin, float) + rng.random((n, 1)) * u + rng.random((n, 1)) * v

    w, d, h = 2.6, 1.8, 1.3
    room = [plane([0, 0, 0], [w, 0, 0], [0, d, 0]), plane([0, 0, 0], [w, 0, 0], [0, 0, h]),
            plane([0, 0, 0], [0, d, 0], [0, 0, h]), plane([w, 0, 0], [0, d, 0], [0, 0, h])]
    for _ in range(4):  # boxes on the floor
        o = np.array([rng.uniform(0.2, w - 0.8), rng.uniform(0.2, d - 0.8), 0.0])
        bw, bd, bh = rng.uniform(0.2, 0.6, 3)
        room += [plane(o + [0, 0, bh], [bw, 0, 0], [0, bd, 0]), plane(o, [bw, 0, 0], [0, 0, bh]),
                 plane(o, [0, bd, 0], [0, 0, bh])]
    pts = np.concatenate(room)
    pts += rng.normal(0, 0.003, pts.shape)
    return pts[pts[:, 0] < 0.6 * w].astype(np.float32), pts[pts[:, 0] > 0.4 * w].astype(np.float32)


def load_pair(args):
    d = Path(args.data) / "pairs" / args.pair
    if (d / "src.npy").exists():
        return (np.load(d / "src.npy").astype(np.float32), np.load(d / "tgt.npy").astype(np.float32),
                f"real pair {args.pair}")
    src, tgt = generated_pair()
    return src, tgt, f"generated room scan ({d} not found)"


def pyramid_searches(points, lengths):
    """The 10 radius searches of build_pyramid: list of (name, q, s, ql, sl, r, limit)."""
    pts, lens = [points], [lengths]
    for l in range(1, 4):
        p, n = grid_subsample(pts[-1], lens[-1], DL0 * 2 ** l)
        pts.append(p)
        lens.append(n)
    out = []
    for l in range(4):
        r = RADIUS_RATIO * DL0 * 2 ** l
        out.append((f"neighbors L{l}", pts[l], pts[l], lens[l], lens[l], r, LIMITS[l]))
        if l < 3:
            out.append((f"pools L{l + 1}->{l}", pts[l + 1], pts[l], lens[l + 1], lens[l], r, LIMITS[l]))
            out.append((f"upsamples L{l}->{l + 1}", pts[l], pts[l + 1], lens[l], lens[l + 1],
                        RADIUS_RATIO * DL0 * 2 ** (l + 1), LIMITS[l + 1]))
    return out


def compare(out, ref, q, s):
    """'' when out equals ref; else how many rows differ and whether only ties at equal distance do
    (the rows' sorted neighbour distances are equal: a tie rule, not a wrong neighbour)."""
    if out.shape == ref.shape and np.array_equal(out, ref):
        return ""
    if out.shape != ref.shape:
        return f"shape {out.shape} != {ref.shape}"
    rows = np.flatnonzero((out != ref).any(axis=1))
    sp = np.concatenate([s, np.full((1, 3), np.nan, np.float32)]).astype(np.float64)
    dist = lambda a: np.sort(((sp[a[rows]] - q[rows, None].astype(np.float64)) ** 2).sum(-1), axis=1)  # noqa: E731
    tie_only = np.array_equal(dist(out), dist(ref), equal_nan=True)
    return f"{len(rows)} rows differ" + (" (tie order at the cap only)" if tie_only else " (DIFFERENT NEIGHBOURS)")


def runner(backend, q, s, ql, sl, r, limit, device):
    if backend == "numba":
        return lambda: radius_neighbors(q, s, ql, sl, r, limit, backend="numba")
    qt, st = torch.from_numpy(q).to(device), torch.from_numpy(s).to(device)
    if backend == "keops":
        return lambda: radius_neighbors_keops(qt, st, ql, sl, r, limit)
    if backend == "keops-dense":
        return lambda: radius_neighbors_keops(qt, st, ql, sl, r, limit, block_sparse=False)
    return lambda: _radius_neighbors_torch(qt, st, ql, sl, r, limit)


_COMPILE_SNIPPET = r"""
import sys, time, numpy as np, pykeops
pykeops.set_build_folder(sys.argv[1])
from kpconv.neighbors_keops import radius_neighbors_keops
rng = np.random.default_rng(0)
p = rng.random((2000, 3)).astype(np.float32)
t = time.perf_counter()
radius_neighbors_keops(p, p, [2000], [2000], 0.1, 38)  # one K bucket (48): one Kmin_argKmin module
print(time.perf_counter() - t)
"""


def cold_compile_seconds():
    """Seconds of a first capped pykeops search into an empty build folder (subprocess)."""
    with tempfile.TemporaryDirectory() as tmp:
        # the checkout on the child's path, where this script's kpconv comes from
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")])))
        res = subprocess.run([sys.executable, "-c", _COMPILE_SNIPPET, tmp], capture_output=True,
                             text=True, timeout=900, env=env)
    if res.returncode != 0:
        return None, res.stderr.strip().splitlines()[-1:] or ["failed"]
    return float(res.stdout.strip().splitlines()[-1]), None


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--device", default="cpu", help="device of the keops and torch backends (cpu, cuda)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--data", default=str(shared_3dmatch()),
                    help="shared/data/3dmatch folder (default: $RGM_SHARED_3DMATCH or ../shared beside the checkout)")
    ap.add_argument("--pair", default="redkitchen_0_5_regtr")
    ap.add_argument("--skip", nargs="*", default=[], choices=BACKENDS[1:], help="backends to leave out")
    ap.add_argument("--no-compile-time", action="store_true", help="skip the cold pykeops compile timing")
    ap.add_argument("--json", help="write the table as JSON here")
    args = ap.parse_args()
    device = torch.device(args.device)
    sync = (lambda: torch.cuda.synchronize(device)) if device.type == "cuda" else (lambda: None)
    backends = [b for b in BACKENDS if b not in args.skip]
    ok, why = keops_available()
    if not ok:
        print(f"pykeops unusable here ({why}): keops backends skipped")
        backends = [b for b in backends if not b.startswith("keops")]

    src, tgt, what = load_pair(args)
    points, lengths = grid_subsample(np.concatenate([src, tgt]), np.array([len(src), len(tgt)]), DL0)
    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    env = {k: os.environ.get(k) for k in ("OMP_NUM_THREADS", "OMP_WAIT_POLICY")}
    print(f"input: {what}, {lengths.tolist()} points at {DL0} m; device {device}; {os.cpu_count()} CPUs, "
          f"torch threads {torch.get_num_threads()}, {env}, load average {load}")
    print(f"python {platform.python_version()}, torch {torch.__version__}, "
          f"pykeops {__import__('pykeops').__version__ if ok else '-'}")

    rows = []
    header = (f"{'search':<22}{'Nq':>7}{'Ns':>7}{'lim':>5}" + "".join(f"{b + ' ms':>15}" for b in backends)
              + "".join(f"{b + '/numba':>18}" for b in backends[1:]))
    print(header)
    totals = {b: 0.0 for b in backends}
    for name, q, s, ql, sl, r, limit in pyramid_searches(points, lengths):
        row = {"search": name, "nq": int(q.shape[0]), "ns": int(s.shape[0]), "radius": r, "limit": limit}
        ref = None
        for b in backends:
            # a search whose warm-up took over 5 s is timed once
            _, sec, out = timed(runner(b, q, s, ql, sl, r, limit, device), args.repeats,
                                sync if b != "numba" else (lambda: None), slow_s=5.0)
            out = out.cpu().numpy() if torch.is_tensor(out) else np.asarray(out)
            if ref is None:
                ref = out
            row[b + "_s"] = sec
            row[b + "_diff"] = compare(out, ref, q, s)
            row[b + "_agrees"] = not row[b + "_diff"]
            totals[b] += sec
        rows.append(row)
        cells = "".join(f"{row[b + '_s'] * 1e3:>12.1f}{'' if row[b + '_agrees'] else ' !='}"
                        f"{'   ' if row[b + '_agrees'] else ''}" for b in backends)
        ratios = "".join(f"{row[b + '_s'] / row['numba_s']:>18.1f}" for b in backends[1:])
        print(f"{name:<22}{row['nq']:>7}{row['ns']:>7}{limit:>5}{cells}{ratios}")
    print(f"{'pyramid (10 searches)':<41}" + "".join(f"{totals[b] * 1e3:>15.1f}" for b in backends)
          + "".join(f"{totals[b] / totals['numba']:>18.1f}" for b in backends[1:]))
    if "keops" in backends and "torch" in backends:
        print(f"torch brute force / keops block-sparse (pyramid): {totals['torch'] / totals['keops']:.1f}")
    disagree = [(r["search"], b, r[b + "_diff"]) for r in rows for b in backends if not r[b + "_agrees"]]
    print("all backends equal to numba" if not disagree else "differences from numba (!= above):")
    for name, b, why in disagree:
        print(f"  {name}, {b}: {why}")
    compile_s = None
    if ok and "keops" in backends and not args.no_compile_time:
        compile_s, err = cold_compile_seconds()
        print("pykeops cold compile of one K bucket (empty cache, subprocess): "
              + (f"{compile_s:.1f} s" if compile_s is not None else f"failed {err}"))
    if args.json:
        Path(args.json).write_text(json.dumps({"input": what, "device": str(device), "load_average": load,
                                               "env": env, "rows": rows, "totals_s": totals,
                                               "keops_cold_compile_s": compile_s}, indent=1))
    return 1 if any("DIFFERENT" in why or "shape" in why for _, _, why in disagree) else 0


if __name__ == "__main__":
    sys.exit(main())
