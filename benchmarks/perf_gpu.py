"""The GPU check, to run once when a GPU is lent: what the `--device cuda` path costs, in one run.

    python -m benchmarks.perf_gpu --device cuda --json out/perf_gpu.json
    python -m benchmarks.perf_gpu --device cpu --quick          # smoke run on a tiny pair, seconds

It prints the device (torch.cuda.get_device_name on CUDA) and measures, CUDA synchronised:
 1. training: steps per second of configs/synthmatch.yaml and configs/3dmatch.yaml from a fresh
    initialisation on one pair (the step on a batch built beforehand on CPU, as the loader's
    workers hand it over), and the seconds to build that batch on CPU (Numba) and on the device
    (the config's backbone.neighbor_backend there);
 2. the benchmark's seconds per pair at the paper's width (configs/3dmatch.yaml, random weights):
    the network's two test-time passes (the guard's Soft2Hard + RANSAC between them counted
    apart), the KPFCN forward alone, Soft2Hard at top-5000, and the torch RANSAC on the device
    with the same RANSAC on CPU beside it;
 3. radius neighbours over the pair's 4-level pyramid at the 3DMatch settings (the 10 searches of
    build_pyramid, then whole pyramids): pykeops and the torch brute force on the device, Numba on
    CPU, each table checked against Numba's (they must be equal: kpconv.neighbors).
The pair is redkitchen_0_5_regtr of rgm_scene.paths.shared_3dmatch() (its gt.txt is the training
target), else the generated room-corner stand-in of benchmarks/_common.py (target: identity);
--quick always takes a tiny stand-in and one repeat. Each timing is the median over the repeats
after a warm-up call, whose seconds are reported too (on a fresh machine they include pykeops'
compile and Numba's, both cached on disk afterwards). A part that fails is reported and the next
one runs. Exit status: 0; 1 when a part failed or a backend's table differs from Numba's; 2 when
the device is refused (`--device cuda` without CUDA: one line, before any work).
"""
from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import tempfile
import time
import traceback
from pathlib import Path

import numpy as np
import torch


from benchmarks._common import real_or_generated_pair, room_corner_pair, timed, write_json
from benchmarks.perf_neighbors_backends import DL0, LIMITS, RADIUS_RATIO, compare, pyramid_searches
from rgm_scene.paths import CHECKOUT_DIR, shared_3dmatch
from rgm_scene.runtime import flush_denormals, resolve_device

CONFIGS = CHECKOUT_DIR / "configs"
QUICK_SAMPLES = 8   # room-corner samples per side for --quick: about 170 + 150 points, ~1 s per step
PROG = "perf_gpu.py"


def load_pair(args):
    """(src (N, 3), tgt (M, 3) float32 metres raw, T (4, 4) float64 src -> tgt, what it is)."""
    if args.quick:
        src, tgt = room_corner_pair(samples=QUICK_SAMPLES)
        return src, tgt, np.eye(4), f"generated room-corner pair (--quick, {QUICK_SAMPLES} samples per side)"
    src, tgt, what = real_or_generated_pair(Path(args.data), args.pair)
    gt = Path(args.data) / "pairs" / args.pair / "gt.txt"
    T = np.loadtxt(gt) if what.startswith("real") and gt.is_file() else np.eye(4)
    return src, tgt, T, what


def bench_training(config: Path, src, tgt, T, device, steps: int, repeats: int, sync) -> dict:
    """Steps per second of `config` from a fresh initialisation, on the one pair (src, tgt, T)."""
    from rgm_scene.config import load_config
    from rgm_scene.geometry import voxelize
    from rgm_scene.network import collate_pairs
    from rgm_scene.train import start_state, train_step

    cfg = load_config(config, {"train": {"device": str(device), "out_dir": tempfile.mkdtemp(prefix="perf_gpu_")}})
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    state = start_state(cfg, resume=False, log=lambda *_: None)
    item = {"src": voxelize(src, cfg.data.voxel_size), "tgt": voxelize(tgt, cfg.data.voxel_size), "T": T}
    first_cpu, cpu_s, batch = timed(lambda: collate_pairs([item], cfg, "cpu"), repeats, lambda: None)
    first_dev, dev_s, on_dev = timed(lambda: collate_pairs([item], cfg, device), repeats, sync)
    t = time.perf_counter()
    train_step(state, batch, cfg)  # warm-up: kernels, allocator, Numba
    sync()
    warm = time.perf_counter() - t
    times = []
    for _ in range(steps):
        t = time.perf_counter()
        train_step(state, batch, cfg)
        sync()
        times.append(time.perf_counter() - t)
    med = statistics.median(times)
    level = len(batch.pyramid.points) - 2
    return {"config": config.name, "points": [len(item["src"]), len(item["tgt"])],
            "superpoints": [int(v) for v in batch.pyramid.lengths[level].tolist()],
            "s_per_step": med, "steps_per_s": 1.0 / med, "steps": steps, "first_step_s": warm,
            "batch_cpu_numba_s": cpu_s, "batch_on_device_s": dev_s, "batch_on_device_first_s": first_dev,
            "neighbor_backend_on_device": on_dev.pyramid.neighbor_backend,
            "deterministic": cfg.train.deterministic,
            "peak_gpu_memory_gb": (torch.cuda.max_memory_allocated(device) / 2 ** 30) if device.type == "cuda"
            else None}


def bench_pair(src, tgt, device, repeats: int, quick: bool, sync) -> dict:
    """The benchmark's stages for one pair at the paper's width (random weights, seed 0)."""
    from rgm_scene.config import load_config
    from rgm_scene.geometry import voxelize
    from rgm_scene.network import RGMNetwork, collate_pairs
    from rgm_scene.pipeline import estimate, infer, match

    cfg = load_config(CONFIGS / "3dmatch.yaml", {"matching": {"ransac_max_iteration": 1000}} if quick else None)
    torch.manual_seed(0)
    model = RGMNetwork(cfg).to(device).eval()
    src, tgt = voxelize(src, cfg.data.voxel_size), voxelize(tgt, cfg.data.voxel_size)
    out = {"points": [len(src), len(tgt)], "ransac_max_iteration": cfg.matching.ransac_max_iteration}
    with torch.no_grad():
        batch = collate_pairs([{"src": src, "tgt": tgt}], cfg, device)
        out["kpfcn_forward_first_s"], out["kpfcn_forward_s"], _ = timed(lambda: model.backbone(batch.pyramid),
                                                                       repeats, sync)
        first, _, pair = timed(lambda: infer(model, src, tgt, cfg, device, seed=0), 0, sync)
        pairs = [infer(model, src, tgt, cfg, device, seed=0) for _ in range(repeats)]
    out["infer_first_s"] = first
    out["passes"], out["pass_kept"] = pairs[-1].passes, pairs[-1].pass_kept
    out["network_s"] = statistics.median(p.t_network for p in pairs)       # every pass, pyramids included
    out["prealign_s"] = statistics.median(p.t_prealign for p in pairs)     # the guard's Soft2Hard + RANSAC
    _, out["soft2hard_s"], corr = timed(lambda: match(pairs[-1], cfg.matching, top_k=5000), repeats, lambda: None)
    out["n_correspondences"] = len(corr)
    if len(corr) >= 3:
        out["ransac_first_s"], out["ransac_s"], T_dev = timed(
            lambda: estimate(corr, cfg.matching, seed=0, device=device), repeats, sync)
        _, out["ransac_cpu_s"], T_cpu = timed(lambda: estimate(corr, cfg.matching, seed=0, device="cpu"),
                                              repeats, lambda: None)
        out["ransac_device_vs_cpu_max_abs_diff"] = float(np.abs(T_dev - T_cpu).max())
    else:
        out["ransac_s"] = out["ransac_cpu_s"] = None
    out["whole_pair_s"] = (out["network_s"] + out["prealign_s"] + out["soft2hard_s"] + (out["ransac_s"] or 0.0))
    return out


def bench_neighbors(src, tgt, device, repeats: int, skip_keops: bool, sync) -> dict:
    """The pyramid's radius searches and whole pyramids per backend; tables checked against Numba."""
    from kpconv.grid import grid_subsample
    from kpconv.neighbors import radius_neighbors
    from kpconv.neighbors_keops import keops_available
    from kpconv.pyramid import build_pyramid

    points, lengths = grid_subsample(np.concatenate([src, tgt]), np.array([len(src), len(tgt)]), DL0)
    backends = {"numba": torch.device("cpu"), "torch": device}
    ok, why = keops_available(device)
    if ok and not skip_keops:
        backends["keops"] = device
    out = {"points": lengths.tolist(), "keops_available": [ok, why], "searches": [], "pyramid": {},
           "differences": []}
    totals = dict.fromkeys(backends, 0.0)
    for name, q, s, ql, sl, r, limit in pyramid_searches(points, lengths):
        row, ref = {"search": name, "nq": int(q.shape[0]), "ns": int(s.shape[0]), "limit": limit}, None
        for b, dev in backends.items():
            if b == "numba":
                fn = lambda: radius_neighbors(q, s, ql, sl, r, limit, backend="numba")  # noqa: E731
            else:
                qt, st = torch.from_numpy(q).to(dev), torch.from_numpy(s).to(dev)
                fn = lambda: radius_neighbors(qt, st, ql, sl, r, limit, backend=b)  # noqa: E731
            first, sec, res = timed(fn, repeats, sync if dev.type == "cuda" else lambda: None)
            res = res.cpu().numpy() if torch.is_tensor(res) else res
            ref = res if ref is None else ref
            diff = compare(res, ref, q, s)
            row[b + "_s"], row[b + "_first_s"], row[b + "_diff"] = sec, first, diff
            totals[b] += sec
            if diff:
                out["differences"].append(f"{name}, {b}: {diff}")
        out["searches"].append(row)
    out["searches_total_s"] = totals
    ref = None
    for b in backends:
        # every pyramid lands on the device: Numba's is searched on CPU and moved
        first, sec, pyr = timed(lambda: build_pyramid(points, lengths, 4, DL0, RADIUS_RATIO, LIMITS, device=device,
                                                      neighbor_backend=b), repeats, sync)
        out["pyramid"][b] = {"s": sec, "first_s": first, "backend_taken": pyr.neighbor_backend}
        tables = [t.cpu() for t in pyr.neighbors + pyr.pools + pyr.upsamples]
        ref = tables if ref is None else ref
        if not all(torch.equal(a, c) for a, c in zip(tables, ref)):
            out["differences"].append(f"whole pyramid, {b}: tables differ from numba's")
    return out


def device_name(device) -> str:
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return f"CPU ({platform.processor() or platform.machine()}, {os.cpu_count()} cores)"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="auto", help="auto | cpu | cuda | cuda:N")
    ap.add_argument("--quick", action="store_true", help="a tiny generated pair, 2 steps, 1 repeat: a smoke run")
    ap.add_argument("--steps", type=int, default=None, help="timed training steps per config (default 20; quick 2)")
    ap.add_argument("--repeats", type=int, default=None, help="timed calls per figure (default 3; quick 1)")
    ap.add_argument("--data", default=str(shared_3dmatch()),
                    help="shared/data/3dmatch folder (default: $RGM_SHARED_3DMATCH or ../shared beside the checkout)")
    ap.add_argument("--pair", default="redkitchen_0_5_regtr")
    ap.add_argument("--skip", nargs="*", default=[], choices=("training", "pair", "neighbors", "keops"),
                    help="parts to leave out (keops: the pykeops backend of part 3)")
    ap.add_argument("--json", type=Path, default=None, help="write every figure here")
    a = ap.parse_args(argv)
    try:
        device = resolve_device(a.device)
    except ValueError as exc:
        print(f"{PROG}: error: --device {a.device}: {exc}", file=sys.stderr)
        return 2
    steps = a.steps if a.steps is not None else (2 if a.quick else 20)
    repeats = a.repeats if a.repeats is not None else (1 if a.quick else 3)
    sync = (lambda: torch.cuda.synchronize(device)) if device.type == "cuda" else (lambda: None)
    flush_denormals()  # as the commands do

    src, tgt, T, what = load_pair(a)
    try:
        import pykeops
        keops_version = pykeops.__version__
    except Exception:  # noqa: BLE001 - absent or broken: reported as such
        keops_version = None
    report = {"device": str(device), "device_name": device_name(device), "torch": torch.__version__,
              "cuda": torch.version.cuda, "pykeops": keops_version, "quick": a.quick, "data": what,
              "torch_threads": torch.get_num_threads(), "load_average": os.getloadavg()}
    print(f"device {device}: {report['device_name']}; torch {torch.__version__}, CUDA {torch.version.cuda}, "
          f"pykeops {keops_version}, {torch.get_num_threads()} torch threads, load {report['load_average']}")
    print(f"data: {what}, {len(src)} + {len(tgt)} raw points")
    status = 0

    def part(name, fn):
        nonlocal status
        try:
            report[name] = fn()
        except Exception as exc:  # noqa: BLE001 - a one-shot GPU run reports and goes on
            status = 1
            report[name] = {"error": f"{type(exc).__name__}: {exc}", "traceback": traceback.format_exc()}
            print(f"{name}: FAILED {type(exc).__name__}: {exc}")
            return None
        return report[name]

    if "training" not in a.skip:
        rows = part("training", lambda: [bench_training(CONFIGS / c, src, tgt, T, device, steps, repeats, sync)
                                         for c in ("synthmatch.yaml", "3dmatch.yaml")])
        for r in rows or []:
            print(f"training {r['config']}: {r['steps_per_s']:.2f} steps/s ({r['s_per_step']:.3f} s/step, "
                  f"{r['steps']} steps, first {r['first_step_s']:.2f} s), points {r['points']}, superpoints "
                  f"{r['superpoints']}; batch on CPU (numba) {r['batch_cpu_numba_s']:.3f} s, on {device} "
                  f"({r['neighbor_backend_on_device']}) {r['batch_on_device_s']:.3f} s"
                  + (f"; peak GPU memory {r['peak_gpu_memory_gb']:.1f} GB" if r["peak_gpu_memory_gb"] else ""))
    if "pair" not in a.skip:
        p = part("pair", lambda: bench_pair(src, tgt, device, repeats, a.quick, sync))
        if p:
            ransac = ("-" if p["ransac_s"] is None else
                      f"{p['ransac_s']:.3f} s on {device} ({p['ransac_cpu_s']:.3f} s on CPU, transforms within "
                      f"{p['ransac_device_vs_cpu_max_abs_diff']:.1e})")
            print(f"paper-width pair {p['points']}: {p['whole_pair_s']:.3f} s per pair = network "
                  f"{p['network_s']:.3f} s ({p['passes']} passes; KPFCN forward {p['kpfcn_forward_s']:.3f} s) + "
                  f"guard {p['prealign_s']:.3f} s + Soft2Hard {p['soft2hard_s']:.3f} s + RANSAC {ransac}; "
                  f"{p['n_correspondences']} correspondences, {p['ransac_max_iteration']} iterations")
    if "neighbors" not in a.skip:
        n = part("neighbors", lambda: bench_neighbors(src, tgt, device, repeats, "keops" in a.skip, sync))
        if n:
            if not n["keops_available"][0]:
                print(f"pykeops unusable on {device}: {n['keops_available'][1]}")
            tot = n["searches_total_s"]
            print(f"neighbours, 10 pyramid searches on {n['points']} points: "
                  + ", ".join(f"{b} {s * 1e3:.1f} ms" for b, s in tot.items())
                  + "; whole pyramid on the device: "
                  + ", ".join(f"{b} {v['s'] * 1e3:.1f} ms (first {v['first_s']:.2f} s)" for b, v in n["pyramid"].items()))
            print("every backend's tables equal numba's" if not n["differences"] else
                  "DIFFERENCES: " + "; ".join(n["differences"]))
            if n["differences"]:
                status = 1
    write_json(a.json, report)
    return status


if __name__ == "__main__":
    sys.exit(main())
