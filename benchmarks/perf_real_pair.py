"""Per-stage seconds of RGM on real pairs and on SynthMatch, with FPFH + RANSAC timed in the same run.

Stages, as the benchmark runs them (rgm_scene.benchmark): data (load + voxelise), network (every
test-time pass, pyramids included), pre-alignment (the test-time Soft2Hard + RANSAC and guard),
Soft2Hard (final, one top-k), RANSAC (final; 0 when the kept pass's guard already ran it on the
same matches), total; FPFH: load + Open3D FPFH + RANSAC (``--method fpfh``'s register_fpfh).
Medians over the pairs of each set, one process, the machine's threads (set OMP_NUM_THREADS).

Data: the 7 real sample pairs of shared/data/3dmatch/pairs, or with --fragments-root (and
--benchmark-root) the first --pairs pairs of every --stride-th official pair; SynthMatch: the
first --pairs pairs of <synth-root>/val.pkl. A missing set is replaced by the generated
room-corner pair of benchmarks/_common.py, and the table says so.

    python -m benchmarks.perf_real_pair
    python -m benchmarks.perf_real_pair --fragments-root /work/realdata/test \\
        --benchmark-root ../shared/data/3dmatch/benchmarks --split 3DLoMatch --pairs 6 --stride 150
    python -m benchmarks.perf_real_pair --ransac-confidence 0.999 --test-time-iterations 1
"""
from __future__ import annotations

import argparse
import dataclasses
import shlex
import statistics
import sys
import time
from pathlib import Path
from typing import Callable, List, Tuple


import numpy as np

from benchmarks._common import room_corner_pair, write_json
from rgm_scene.data.threedmatch import fragment_path, load_benchmark, load_fragment, load_pair_list
from rgm_scene.geometry import voxelize
from rgm_scene.paths import default_checkpoint, default_synth_root, shared_3dmatch

STAGES = ("data", "network", "prealign", "soft2hard", "ransac", "total", "fpfh")
# process CPU seconds (this process; OMP_NUM_THREADS=1 makes them the work, whatever the load):
# the network and the pre-alignment share infer, Soft2Hard and RANSAC the final stage
CPU_STAGES = ("cpu_data", "cpu_infer", "cpu_final", "cpu_total", "cpu_fpfh")

# a pair source: (label, [(name, load() -> (src (N, 3), tgt (M, 3)) raw metres)])
Loader = Callable[[], Tuple[np.ndarray, np.ndarray]]


def sample_pairs(root: Path) -> Tuple[str, List[Tuple[str, Loader]]]:
    d = Path(root) / "pairs"
    names = sorted(p.name for p in d.iterdir() if (p / "src.npy").is_file()) if d.is_dir() else []
    if not names:
        return f"generated room corner ({d} not found)", [("room_corner", room_corner_pair)]
    return (f"real 3DMatch sample pairs ({d})",
            [(n, lambda n=n: (np.load(d / n / "src.npy"), np.load(d / n / "tgt.npy"))) for n in names])


def benchmark_pairs(fragments_root: Path, benchmark_root: Path, split: str, n: int,
                    stride: int) -> Tuple[str, List[Tuple[str, Loader]]]:
    records = load_benchmark(benchmark_root, split)[::stride][:n]
    pairs = [(f"{r.scene}/{r.i}_{r.j}",
              lambda r=r: tuple(load_fragment(fragment_path(fragments_root, r.scene, k)) for k in (r.j, r.i)))
             for r in records]
    return f"real {split} pairs (every {stride}th, first {len(pairs)}; {fragments_root})", pairs


def synth_pairs(root: Path, n: int) -> Tuple[str, List[Tuple[str, Loader]]]:
    pkl = Path(root) / "val.pkl"
    if not pkl.is_file():
        return f"generated room corner ({pkl} not found)", [("room_corner", lambda: room_corner_pair(seed=1))]
    records = load_pair_list(pkl)[:n]
    return (f"SynthMatch val ({pkl}, first {len(records)})",
            [(f"{r.scene}/{r.i}_{r.j}",
              lambda r=r: tuple(load_fragment(fragment_path(root, r.scene, k, p))
                                for k, p in ((r.j, r.src_path), (r.i, r.tgt_path))))
             for r in records])


def time_pair(load: Loader, model, cfg, dev, num_corr: int, seed: int, fpfh: bool) -> dict:
    """Seconds per stage for one pair (the benchmark's order; see the module docstring)."""
    from rgm_scene.fpfh import register_fpfh
    from rgm_scene.pipeline import estimate, infer, match

    m = cfg.matching
    c0, t0 = time.process_time(), time.perf_counter()
    raw_src, raw_tgt = load()
    src, tgt = (voxelize(x, cfg.data.voxel_size) for x in (raw_src, raw_tgt))
    out = {"data": time.perf_counter() - t0}
    c1 = time.process_time()
    pair = infer(model, src, tgt, cfg, dev, seed=seed)
    out["network"], out["prealign"] = pair.t_network, pair.t_prealign
    c2, t0 = time.process_time(), time.perf_counter()
    corr = match(pair, m).top(num_corr)
    out["soft2hard"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    if not (pair.estimate is not None and pair.estimate.reusable_for(corr, seed, dev)):
        estimate(corr, m, seed, device=dev)
    out["ransac"] = time.perf_counter() - t0
    c3 = time.process_time()
    out["total"] = sum(out[k] for k in ("data", "network", "prealign", "soft2hard", "ransac"))
    out.update(cpu_data=c1 - c0, cpu_infer=c2 - c1, cpu_final=c3 - c2, cpu_total=c3 - c0)
    if fpfh:
        c0, t0 = time.process_time(), time.perf_counter()
        a, b = load()
        register_fpfh(a, b, voxel_size=cfg.data.voxel_size, seed=seed, max_iteration=m.ransac_max_iteration)
        out["fpfh"], out["cpu_fpfh"] = time.perf_counter() - t0, time.process_time() - c0
    return out


def format_table(sets: List[dict], command: str) -> str:
    head = "| stage (median s/pair; wall, then process CPU) | " + " | ".join(s["label"] for s in sets) + " |"
    lines = [f"`{command}`", "", head, "|" + "---|" * (len(sets) + 1)]
    for st in STAGES + CPU_STAGES:
        cells = [f"{s['median'][st]:.3f}" if st in s["median"] else "-" for s in sets]
        lines.append(f"| {st} | " + " | ".join(cells) + " |")
    lines.append("| pairs | " + " | ".join(str(len(s["pairs"])) for s in sets) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", type=Path, default=shared_3dmatch(), help="shared/data/3dmatch (sample pairs)")
    ap.add_argument("--fragments-root", type=Path, default=None,
                    help="official test fragments <scene>/cloud_bin_<k>.*: time official pairs instead of the samples")
    ap.add_argument("--benchmark-root", type=Path, default=None,
                    help="<split>/<scene>/gt.log (default: <root>/benchmarks)")
    ap.add_argument("--split", default="3DLoMatch", choices=("3DMatch", "3DLoMatch"))
    ap.add_argument("--pairs", type=int, default=6, help="pairs per set (official / SynthMatch)")
    ap.add_argument("--stride", type=int, default=150, help="every stride-th official pair")
    ap.add_argument("--synth-root", type=Path, default=default_synth_root())
    ap.add_argument("--checkpoint", default=str(default_checkpoint()))
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--num-corr", type=int, default=5000)
    ap.add_argument("--ransac-confidence", type=float, default=None, help="matching.ransac_confidence (default: checkpoint's)")
    ap.add_argument("--test-time-iterations", type=int, default=None, help="default: the checkpoint's")
    ap.add_argument("--no-fpfh", action="store_true")
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args(argv)
    if a.pairs < 1 or a.stride < 1 or a.num_corr < 1:
        ap.error("--pairs, --stride and --num-corr must be >= 1")
    if a.fragments_root is not None and not a.fragments_root.is_dir():
        ap.error(f"--fragments-root: folder not found: {a.fragments_root}")
    if not Path(a.checkpoint).is_file():
        ap.error(f"--checkpoint: file not found: {a.checkpoint}")

    from rgm_scene.checkpoint import load_model

    model, cfg, dev, _ = load_model(a.checkpoint, a.device)
    m = cfg.matching
    changes = {k: v for k, v in (("ransac_confidence", a.ransac_confidence),
                                 ("test_time_iterations", a.test_time_iterations)) if v is not None}
    cfg = dataclasses.replace(cfg, matching=dataclasses.replace(m, **changes)).validate()
    if a.fragments_root is not None:
        real = benchmark_pairs(a.fragments_root, a.benchmark_root or a.root / "benchmarks", a.split, a.pairs, a.stride)
    else:
        real = sample_pairs(a.root)
    sets = []
    for label, pairs in (real, synth_pairs(a.synth_root, a.pairs)):
        rows = []
        for name, load in pairs:
            r = time_pair(load, model, cfg, dev, a.num_corr, 0, not a.no_fpfh)
            print(f"{name:45s} " + "  ".join(f"{k} {v:.3f}" for k, v in r.items()), flush=True)
            rows.append(dict(r, name=name))
        med = {k: statistics.median(r[k] for r in rows) for k in STAGES + CPU_STAGES if k in rows[0]}
        sets.append({"label": label, "pairs": rows, "median": med})
    command = "python -m benchmarks.perf_real_pair " + " ".join(shlex.quote(x) for x in (argv or sys.argv[1:]))
    print()
    print(f"voxel {cfg.data.voxel_size} m, test_time_iterations {cfg.matching.test_time_iterations}, "
          f"ransac_confidence {cfg.matching.ransac_confidence}, max_iteration {cfg.matching.ransac_max_iteration}, "
          f"top-{a.num_corr}, device {dev}")
    print(format_table(sets, command.strip()))
    write_json(a.json, {"command": command, "config": dataclasses.asdict(cfg.matching), "sets": sets})
    return 0


if __name__ == "__main__":
    sys.exit(main())
