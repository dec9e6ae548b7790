"""Speed of the KPFCN backbone on CPU: forward and forward+backward seconds per pair at the widths of
configs/synthmatch.yaml (F = 16, V = 128, 0.05 m input voxel) and configs/3dmatch.yaml (the paper's:
F = 64, V = 528, 0.025 m), with each speed switch of KPFCNConfig measured against the original
implementation (all switches off) in the same run.

Switches (kpconv/config.py): share_influence (influence weights once per neighbour table and batch),
cpu_kernels (Numba contraction, influence and max pool), two_pass_norm (norm statistics without
torch.var_mean, closed-form backward). Variants: "original" (all off), "+<switch>" (that one alone), "all" (the default
config). Repetitions are interleaved (original, variant, original, ...) so that a change in the
machine's load hits every variant alike; each figure is the median of --repeats runs after a
warm-up run (which also compiles the Numba kernels, cached on disk afterwards). The ratio is
original / variant (> 1: faster); the minimum and its ratio are printed too (on a loaded machine
the fastest run is the one least disturbed). The pyramid is built once, outside the timings.

Input: a real 3DMatch pair from shared/data/3dmatch/pairs (src and tgt stacked as one batch, as in
training; rgm_scene.paths.shared_3dmatch() finds the folder); without it, a generated room-corner
pair of similar size (benchmarks/_common.py). The first line printed says which.

    python -m benchmarks.perf_kpfcn [--threads 2] [--repeats 5] [--widths synthmatch 3dmatch]
        [--variants original +share_influence +cpu_kernels +two_pass_norm all] [--passes fwd fwdbwd]
        [--clock wall|thread] [--deterministic] [--pair redkitchen_0_5_regtr] [--data DIR] [--json out.json]

On a CPU shared with other jobs, 2-thread wall times mostly measure the other load (torch's OpenMP
threads wait on each other when one is descheduled: 10x slower runs were seen); there, compare
with --threads 1 --clock thread.
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from benchmarks._common import real_or_generated_pair, write_json
from kpconv.config import KPFCNConfig
from kpconv.fcn import KPFCN
from kpconv.grid import grid_subsample
from kpconv.pyramid import build_pyramid
from rgm_scene.config import load_config
from rgm_scene.paths import shared_3dmatch

REPO = Path(__file__).resolve().parents[1]

SWITCHES = ("share_influence", "cpu_kernels", "two_pass_norm")
VARIANTS = ("original",) + tuple("+" + s for s in SWITCHES) + ("all",)
WIDTHS = {"synthmatch": REPO / "configs" / "synthmatch.yaml", "3dmatch": REPO / "configs" / "3dmatch.yaml"}


def variant_config(base: KPFCNConfig, variant: str) -> KPFCNConfig:
    """base with the switches of `variant` (see VARIANTS) set."""
    if variant == "all":
        on = set(SWITCHES)
    elif variant == "original":
        on = set()
    elif variant.startswith("+") and variant[1:] in SWITCHES:
        on = {variant[1:]}
    else:
        raise ValueError(f"unknown variant {variant!r} (choose from {', '.join(VARIANTS)})")
    return dataclasses.replace(base, **{s: s in on for s in SWITCHES})


def make_pyramid(src, tgt, cfg: KPFCNConfig):
    dl = cfg.first_subsampling_dl
    pts, lengths = grid_subsample(np.concatenate([src, tgt]), np.array([len(src), len(tgt)]), dl)
    return build_pyramid(pts, lengths, num_layers=cfg.num_layers, first_dl=dl, radius_ratio=cfg.conv_radius,
                         neighbor_limits=cfg.neighbor_limits)


def run_width(width: str, src, tgt, variants, passes, repeats: int, clock=time.perf_counter, seed: int = 0) -> list:
    base = load_config(WIDTHS[width]).backbone
    pyr = make_pyramid(src, tgt, base)
    sizes = [int(p.shape[0]) for p in pyr.points]
    nets = {}
    for v in variants:
        torch.manual_seed(seed)  # same weights for every variant
        nets[v] = KPFCN(variant_config(base, v))
    out_level = nets[variants[0]].output_level
    target = torch.randn(int(pyr.points[out_level].shape[0]), base.final_feats_dim,
                         generator=torch.Generator().manual_seed(seed))

    def forward(net):
        with torch.no_grad():
            return net(pyr)

    def forward_backward(net):
        net.zero_grad(set_to_none=True)
        out = net(pyr)
        (out * target).sum().backward()
        return out.detach()

    rows = []
    for pass_name in passes:
        fn = forward if pass_name == "fwd" else forward_backward
        outs = {v: fn(nets[v]) for v in variants}   # warm-up (Numba compilation on a first run)
        times = {v: [] for v in variants}
        for _ in range(repeats):
            for v in variants:
                t0 = clock()
                fn(nets[v])
                times[v].append(clock() - t0)
        ref_v = "original" if "original" in variants else variants[0]
        ref_t = statistics.median(times[ref_v])
        scale = float(outs[ref_v].abs().max())
        for v in variants:
            med = statistics.median(times[v])
            rows.append(dict(width=width, pass_=pass_name, variant=v, median_s=med, min_s=min(times[v]),
                             ratio_vs_reference=ref_t / med, min_ratio_vs_reference=min(times[ref_v]) / min(times[v]),
                             reference=ref_v, times_s=times[v], points_per_level=sizes,
                             max_rel_output_diff=float((outs[v] - outs[ref_v]).abs().max()) / max(scale, 1e-30)))
            print(f"{width:10s} {pass_name:6s} {v:17s} median {med:7.3f} s  x{ref_t / med:5.2f} vs {ref_v}  "
                  f"(min {min(times[v]):7.3f} s  x{rows[-1]['min_ratio_vs_reference']:5.2f})  "
                  f"max |out - {ref_v}| / max |out| = {rows[-1]['max_rel_output_diff']:.1e}", flush=True)
    return rows


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--threads", type=int, default=2, help="torch and Numba CPU threads (default 2)")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--widths", nargs="+", default=list(WIDTHS), choices=list(WIDTHS))
    p.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    p.add_argument("--passes", nargs="+", default=["fwd", "fwdbwd"], choices=["fwd", "fwdbwd"])
    p.add_argument("--clock", choices=["wall", "thread"], default="wall",
                   help="wall: perf_counter; thread: CPU time of this thread (only with --threads 1, where every "
                        "kernel runs on it): steadier than wall time on a machine shared with other jobs")
    p.add_argument("--deterministic", action="store_true",
                   help="torch.use_deterministic_algorithms(True), as training runs with deterministic: true")
    p.add_argument("--pair", default="redkitchen_0_5_regtr", help="pair folder under <data>/pairs")
    p.add_argument("--data", type=Path, default=shared_3dmatch(),
                   help="shared/data/3dmatch folder (default: $RGM_SHARED_3DMATCH or ../shared beside the checkout)")
    p.add_argument("--json", type=str, default=None, help="write the results to this JSON file")
    args = p.parse_args(argv)
    if args.repeats < 1 or args.threads < 1:
        raise ValueError("--repeats and --threads must be positive")
    if args.clock == "thread" and args.threads != 1:
        raise ValueError("--clock thread measures one thread: use it with --threads 1")
    torch.set_num_threads(args.threads)
    import numba
    numba.set_num_threads(min(args.threads, numba.config.NUMBA_NUM_THREADS))
    torch.use_deterministic_algorithms(args.deterministic)
    src, tgt, desc = real_or_generated_pair(args.data, args.pair)
    print(f"input: {desc}, {len(src)} + {len(tgt)} points; {args.threads} threads; {args.clock} clock; "
          f"deterministic {args.deterministic}; median of {args.repeats} interleaved runs", flush=True)
    clock = time.perf_counter if args.clock == "wall" else time.thread_time
    rows = []
    for width in args.widths:
        rows += run_width(width, src, tgt, args.variants, args.passes, args.repeats, clock)
    result = dict(benchmark="perf_kpfcn", input=desc, threads=args.threads, clock=args.clock,
                  deterministic=args.deterministic,
                  repeats=args.repeats, torch_version=torch.__version__, numba_version=numba.__version__,
                  machine=platform.processor() or platform.machine(), cpu_count=os.cpu_count(), results=rows)
    write_json(args.json, result)
    return result


if __name__ == "__main__":
    main()
