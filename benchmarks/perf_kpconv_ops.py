"""Speed of kpconv grid subsampling, radius neighbours and the pyramid, against the references a user
has after `pip install open3d scipy`, on the same inputs in one run.

References: open3d.ml.contrib.subsample_batch (KPConv's C++ grid subsampling), legacy Open3D
voxel_down_sample, open3d.core.nns.NearestNeighborSearch (fixed_radius_search, hybrid_search; index
build included) and scipy cKDTree (query_ball_point / query, workers=-1; tree build included).
Batches are handled per element for the references that have no batch support.

Inputs: a batch of 4 uniform clouds totalling 1M points; the two largest real full-resolution
fragments in shared/data/3dmatch/pairs as one batch; the 4-level pyramid of a real pair voxelised at
0.025 m. Without the real pairs (a clone without ../shared; rgm_scene.paths.shared_3dmatch() says
where they are looked for), generated room-corner clouds of similar sizes stand in for both
(benchmarks/_common.py), and a line says which data was used. --scale shrinks every input (a smoke
run: --quick --repeats 1 --scale 0.005). Each timing is the median of >= 5 runs after a warm-up
(fewer with --quick); the Numba compile time is measured separately in a subprocess with an empty
cache.

    python -m benchmarks.perf_kpconv_ops [--quick] [--json out.json] [--data shared/data/3dmatch] [--scale 1]
"""
from __future__ import annotations

import argparse
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks._common import (FULL_RES_SAMPLES, PAIR_SAMPLES, real_or_generated_pair,
                               room_corner_pair, write_json)
from kpconv.grid import grid_subsample
from kpconv.neighbors import radius_neighbors
from kpconv.pyramid import build_pyramid
from rgm_scene.paths import shared_3dmatch

REPO = Path(__file__).resolve().parents[1]

DL0 = 0.025
RADIUS_RATIO = 2.5
LIMITS = [38, 36, 36, 38]  # the 3DMatch neighbour limits (DESIGN.md section 6)
TARGETS = {"grid_real": 1.5, "grid_1m": 2.5, "radius": 2.0, "pyramid_s": 0.15}


def timeit(fn, repeats, warmup=1):
    """Median wall time (s) of fn() over `repeats` runs after `warmup` runs; also returns the last result."""
    out = None
    for _ in range(warmup):
        out = fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times), out


def starts_of(lengths):
    return np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)


# ---------------------------------------------------------------- references
def ref_subsample_batch(points, lengths, voxel):
    import open3d.ml.contrib as o3c
    p, n = o3c.subsample_batch(points, lengths.astype(np.int32), sampleDl=voxel)
    return p, np.asarray(n)


def ref_voxel_down_sample(points, lengths, voxel):
    import open3d as o3d
    s = starts_of(lengths)
    counts = []
    for b in range(len(lengths)):
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points[s[b]:s[b + 1]].astype(np.float64)))
        counts.append(len(pc.voxel_down_sample(voxel).points))
    return np.array(counts)


def _o3d_tensor(a):
    import open3d as o3d
    return o3d.core.Tensor.from_numpy(np.ascontiguousarray(a))


def ref_o3d_fixed_radius(q, s, ql, sl, r):
    """Per element: index build + fixed_radius_search(sort=True). Returns list of (indices, splits)."""
    import open3d as o3d
    qs, ss = starts_of(ql), starts_of(sl)
    out = []
    for b in range(len(ql)):
        nns = o3d.core.nns.NearestNeighborSearch(_o3d_tensor(s[ss[b]:ss[b + 1]]))
        nns.fixed_radius_index(r)
        idx, _, splits = nns.fixed_radius_search(_o3d_tensor(q[qs[b]:qs[b + 1]]), r, True)
        out.append((idx.numpy() + ss[b], splits.numpy()))
    return out


def ref_o3d_hybrid(q, s, ql, sl, r, k):
    import open3d as o3d
    qs, ss = starts_of(ql), starts_of(sl)
    out = []
    for b in range(len(ql)):
        nns = o3d.core.nns.NearestNeighborSearch(_o3d_tensor(s[ss[b]:ss[b + 1]]))
        nns.hybrid_index(r)
        idx, _, cnt = nns.hybrid_search(_o3d_tensor(q[qs[b]:qs[b + 1]]), r, k)
        idx = idx.numpy().astype(np.int64)
        cnt = cnt.numpy()
        idx = np.where(np.arange(idx.shape[1])[None, :] < cnt[:, None], idx + ss[b], -1)
        out.append(idx)
    return out


def ref_ckdtree_ball(q, s, ql, sl, r):
    from rgm_scene.spatial import kdtree
    qs, ss = starts_of(ql), starts_of(sl)
    out = []
    for b in range(len(ql)):
        tree = kdtree(s[ss[b]:ss[b + 1]])
        out.append(tree.query_ball_point(q[qs[b]:qs[b + 1]], r, workers=-1))
    return out


def ref_ckdtree_knn(q, s, ql, sl, r, k):
    from rgm_scene.spatial import kdtree
    qs, ss = starts_of(ql), starts_of(sl)
    out = []
    for b in range(len(ql)):
        tree = kdtree(s[ss[b]:ss[b + 1]])
        d, i = tree.query(q[qs[b]:qs[b + 1]], k=k, distance_upper_bound=r, workers=-1)
        out.append(np.where(np.isfinite(d), i + ss[b], -1))
    return out


# ---------------------------------------------------------------- agreement
def agree_sets(ours, ns, ql, sl, ref_kind, ref, sample):
    """Fraction of sampled queries whose neighbour set (ours: shadow = ns) equals the reference's."""
    qs, ss = starts_of(ql), starts_of(sl)
    same = rows = 0
    for b in range(len(ql)):
        for i in sample[(sample >= qs[b]) & (sample < qs[b + 1])]:
            loc = i - qs[b]
            if ref_kind == "o3d_fixed":
                idx, splits = ref[b]
                theirs = set(idx[splits[loc]:splits[loc + 1]].tolist())
            elif ref_kind == "ckdtree_ball":
                theirs = set((np.asarray(ref[b][loc], np.int64) + ss[b]).tolist())
            else:  # capped references: rows padded with -1
                theirs = set(ref[b][loc][ref[b][loc] >= 0].tolist())
            same += set(ours[i][ours[i] != ns].tolist()) == theirs
            rows += 1
    return same / max(rows, 1)


def neighbour_rows(name, q, s, ql, sl, r, limit, repeats, rng):
    """Time ours vs references for one (queries, supports, radius) in both modes; returns table rows."""
    sample = rng.choice(q.shape[0], min(2000, q.shape[0]), replace=False)
    rows = []
    t_ours, ours = timeit(lambda: radius_neighbors(q, s, ql, sl, r), repeats)
    refs, agree = {}, {}
    t, ref = timeit(lambda: ref_o3d_fixed_radius(q, s, ql, sl, r), repeats)
    refs["o3d fixed_radius_search"] = t
    agree["o3d fixed_radius_search"] = agree_sets(ours, s.shape[0], ql, sl, "o3d_fixed", ref, sample)
    t, ref = timeit(lambda: ref_ckdtree_ball(q, s, ql, sl, r), repeats)
    refs["cKDTree query_ball_point"] = t
    agree["cKDTree query_ball_point"] = agree_sets(ours, s.shape[0], ql, sl, "ckdtree_ball", ref, sample)
    rows.append(dict(name=f"radius {name} uncapped (K={ours.shape[1]})", kind="radius", ours=t_ours, refs=refs,
                     agreement=agree))
    t_ours, ours = timeit(lambda: radius_neighbors(q, s, ql, sl, r, limit), repeats)
    refs, agree = {}, {}
    t, ref = timeit(lambda: ref_o3d_hybrid(q, s, ql, sl, r, limit), repeats)
    refs["o3d hybrid_search"] = t
    agree["o3d hybrid_search"] = agree_sets(ours, s.shape[0], ql, sl, "capped", ref, sample)
    t, ref = timeit(lambda: ref_ckdtree_knn(q, s, ql, sl, r, limit), repeats)
    refs["cKDTree query(k, upper_bound)"] = t
    agree["cKDTree query(k, upper_bound)"] = agree_sets(ours, s.shape[0], ql, sl, "capped", ref, sample)
    rows.append(dict(name=f"radius {name} capped (K={limit})", kind="radius", ours=t_ours, refs=refs,
                     agreement=agree))
    return rows


def grid_row(name, points, lengths, voxel, repeats, target_key):
    t_ours, (p, n) = timeit(lambda: grid_subsample(points, lengths, voxel), repeats)
    refs, agree = {}, {}
    t, (rp, rn) = timeit(lambda: ref_subsample_batch(points, lengths, voxel), repeats)
    refs["o3d.ml subsample_batch"] = t
    agree["o3d.ml subsample_batch voxel counts"] = f"{rn.tolist()} vs ours {n.tolist()}"
    agree["o3d.ml subsample_batch count rel. diff"] = float(np.abs(rn - n).sum() / max(n.sum(), 1))
    t, vn = timeit(lambda: ref_voxel_down_sample(points, lengths, voxel), repeats)
    refs["o3d voxel_down_sample"] = t
    agree["voxel_down_sample counts (grid anchored differently)"] = vn.tolist()
    return dict(name=name, kind=target_key, ours=t_ours, refs=refs, agreement=agree)


# ---------------------------------------------------------------- inputs
def uniform_batch(rng, total=1_000_000, parts=4, side=2.0):
    """(points (total, 3) float32 in a cube of ``side`` metres, lengths (parts,)): ``parts`` equal
    clouds, uniform."""
    total -= total % parts
    pts = (rng.random((total, 3)) * side).astype(np.float32)
    return pts, np.full(parts, total // parts, np.int64)


def largest_full_fragments(data):
    """The two largest distinct full-resolution fragments (by point count) among the pairs:
    (names, points (N, 3) float32 metres, lengths (2,)), or None when there are fewer than two."""
    frags = {}
    pairs = data / "pairs"
    for d in sorted(pairs.iterdir()) if pairs.is_dir() else ():
        for which in ("src", "tgt"):
            f = d / f"{which}.npy"
            if f.exists():
                a = np.load(f, mmap_mode="r")
                if a.shape[0] > 100_000:  # the vox fragments have 15-25k points
                    frags.setdefault(a.shape[0], (f"{d.name}/{which}", f))
    if len(frags) < 2:
        return None
    top = [frags[k] for k in sorted(frags, reverse=True)[:2]]
    arrs = [np.load(f).astype(np.float32) for _, f in top]
    return [n for n, _ in top], np.concatenate(arrs), np.array([len(a) for a in arrs], np.int64)


def _scaled(samples: int, scale: float) -> int:
    # room_corner_pair's points grow with samples squared
    return max(8, round(samples * scale ** 0.5))


def full_res_input(data: Path, scale: float):
    """(names, points (N, 3) float32 metres, lengths (2,), which data): the two largest real
    full-resolution fragments, or a generated room-corner pair of about the same size (616k points
    at scale 1) when the real ones are absent. The real fragments are never scaled."""
    real = largest_full_fragments(data)
    if real is not None:
        names, pts, lengths = real
        return names, pts, lengths, f"real full-resolution fragments {' + '.join(names)}"
    samples = _scaled(FULL_RES_SAMPLES, scale)
    src, tgt = room_corner_pair(seed=1, samples=samples)
    return (["room-corner src", "room-corner tgt"], np.concatenate([src, tgt]), np.array([len(src), len(tgt)]),
            f"generated full-resolution room-corner pair ({samples} samples per side; no real fragments "
            f"over 100k points under {data / 'pairs'})")


def compile_time():
    """Seconds for the first calls in a fresh process with an empty Numba cache (pure JIT compile)."""
    code = ("import time,numpy as np;t=time.perf_counter();"
            "from kpconv.grid import grid_subsample;from kpconv.neighbors import radius_neighbors;"
            "p=np.random.default_rng(0).random((1000,3)).astype(np.float32);l=np.array([1000]);"
            "grid_subsample(p,l,0.1);radius_neighbors(p,p,l,l,0.1);radius_neighbors(p,p,l,l,0.1,5);"
            "print(time.perf_counter()-t)")
    with tempfile.TemporaryDirectory() as tmp:
        env = dict(os.environ, NUMBA_CACHE_DIR=tmp, PYTHONPATH=str(REPO))
        res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    return float(res.stdout.strip().splitlines()[-1])


def kpfcn_forward(pyramid, repeats):
    try:
        import torch
        from kpconv.config import KPFCNConfig
        from kpconv.fcn import KPFCN
    except Exception as e:  # noqa: BLE001 - report whatever keeps it from loading
        return None, f"not available ({type(e).__name__}: {e})"
    torch.manual_seed(0)
    model = KPFCN(KPFCNConfig()).eval()
    with torch.no_grad():
        t, out = timeit(lambda: model(pyramid), repeats)
    return t, f"output {tuple(out.shape)}"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="2 repeats instead of 5, no compile-time run")
    ap.add_argument("--repeats", type=int, default=None)
    ap.add_argument("--json", type=Path, default=None, help="write timings and ratios to this file")
    ap.add_argument("--data", type=Path, default=shared_3dmatch(),
                    help="shared/data/3dmatch folder (default: $RGM_SHARED_3DMATCH or ../shared beside the "
                         "checkout); generated clouds stand in when it has no pairs")
    ap.add_argument("--scale", type=float, default=1.0,
                    help="point counts of the uniform batch and of the generated clouds, times this")
    args = ap.parse_args(argv)
    repeats = args.repeats or (2 if args.quick else 5)
    if not 0 < args.scale <= 1:
        ap.error(f"--scale must be in (0, 1], got {args.scale}")
    rng = np.random.default_rng(0)
    names, f_pts, f_len, full_desc = full_res_input(args.data, args.scale)
    src, tgt, pair_desc = real_or_generated_pair(args.data, "redkitchen_0_5_regtr",
                                                 _scaled(PAIR_SAMPLES, args.scale))
    print(f"data: {full_desc}; pyramid input: {pair_desc}", flush=True)

    # first call in this process (cache load or JIT), then the cold compile in a subprocess
    t0 = time.perf_counter()
    p = rng.random((1000, 3)).astype(np.float32)
    grid_subsample(p, np.array([1000]), 0.1)
    radius_neighbors(p, p, [1000], [1000], 0.1)
    radius_neighbors(p, p, [1000], [1000], 0.1, 5)
    first_call = time.perf_counter() - t0
    cold = None if args.quick else compile_time()

    rows = []
    u_pts, u_len = uniform_batch(rng, total=round(1_000_000 * args.scale))
    u_name = f"{u_pts.shape[0] / 1e6:g}M uniform"
    rows.append(grid_row(f"grid {u_name} ({len(u_len)} x {u_len[0]}, 2 m cube) @ {DL0} m", u_pts, u_len, DL0,
                         repeats, "grid_1m"))
    rows.append(grid_row(f"grid full-res {'+'.join(names)} ({f_pts.shape[0]} pts) @ {DL0} m", f_pts, f_len,
                         DL0, repeats, "grid_real"))
    rows += neighbour_rows(f"{u_name} r={RADIUS_RATIO * DL0}", u_pts, u_pts, u_len, u_len, RADIUS_RATIO * DL0,
                           LIMITS[0], repeats, rng)

    p0, l0 = grid_subsample(np.concatenate([src, tgt]), np.array([len(src), len(tgt)]), DL0)
    t_pyr, pyr = timeit(lambda: build_pyramid(p0, l0, 4, DL0, RADIUS_RATIO, LIMITS), repeats)
    for l in range(4):
        pts, lens = pyr.points[l].numpy(), pyr.lengths[l].numpy()
        rows += neighbour_rows(f"pyramid L{l} ({pts.shape[0]} pts) r={RADIUS_RATIO * DL0 * 2 ** l:g}", pts, pts, lens,
                               lens, RADIUS_RATIO * DL0 * 2 ** l, LIMITS[l], repeats, rng)
    t_fcn, fcn_note = kpfcn_forward(pyr, max(2, repeats // 2))

    # ratios and targets
    print(f"\nkpconv ops benchmark: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
          f"median of {repeats} runs after a warm-up")
    print(f"{'row':74s} {'ours s':>9s} {'fastest ref':>30s} {'ref s':>9s} {'ratio':>7s} target")
    all_met = True
    for row in rows:
        best = min(row["refs"], key=row["refs"].get)
        row["ratios"] = {k: v / row["ours"] for k, v in row["refs"].items()}
        row["fastest_ref"] = best
        row["ratio_vs_fastest"] = row["refs"][best] / row["ours"]
        goal = TARGETS[row["kind"]]
        row["target"] = goal
        row["met"] = bool(row["ratio_vs_fastest"] >= goal)
        all_met &= row["met"]
        print(f"{row['name']:74s} {row['ours']:9.4f} {best:>30s} {row['refs'][best]:9.4f} "
              f"{row['ratio_vs_fastest']:6.2f}x >={goal}x {'MET' if row['met'] else 'MISSED'}")
        for k, v in row["agreement"].items():
            print(f"    agreement {k}: {v if isinstance(v, (str, list)) else f'{v:.4f}'}")
    pyr_met = t_pyr < TARGETS["pyramid_s"]
    all_met &= pyr_met
    print(f"whole 4-level pyramid of the {pair_desc} ({p0.shape[0]} pts, limits {LIMITS}): {t_pyr:.4f} s "
          f"(target < {TARGETS['pyramid_s']} s) {'MET' if pyr_met else 'MISSED'}")
    print(f"first call in this process (Numba cache load or JIT): {first_call:.2f} s; "
          f"cold JIT compile (empty cache): {'skipped (--quick)' if cold is None else f'{cold:.2f} s'}")
    print(f"KPFCN forward, one pair on CPU: "
          f"{'not available' if t_fcn is None else f'{t_fcn:.3f} s'} ({fcn_note})")
    print(f"all targets met: {all_met}")
    write_json(args.json, dict(
        repeats=repeats, cpus=os.cpu_count(), data=full_desc, pyramid_data=pair_desc, scale=args.scale,
        rows=rows, pyramid_s=t_pyr, pyramid_met=pyr_met, pyramid_points=int(p0.shape[0]),
        first_call_s=first_call, jit_compile_s=cold, kpfcn_forward_s=t_fcn, kpfcn_note=fcn_note,
        targets=TARGETS, all_met=all_met))
    return 0


if __name__ == "__main__":
    sys.exit(main())
