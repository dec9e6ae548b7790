"""Training throughput and inference time, each optimisation switchable, measured side by side.

    python -m benchmarks.perf_train                      # synthmatch.yaml: steps/s per variant
    python -m benchmarks.perf_train --paper              # + configs/3dmatch.yaml on one pair
    python -m benchmarks.perf_train --long 1500          # seconds per 300-step epoch over 1500 steps

Variants: "before" switches every optimisation off (Hungarian inlier ratio at every step, pyramids
built in the training process, denormal floats kept, and the backbone's per-layer influence, torch
gather convolution and torch variance), "after" is the config as shipped, and "only X" each
optimisation alone on top of "before".
Variants are run in turns (A B C A B C ...), so machine load hits them alike; the median seconds
per step is reported with its ratio to "before". Training data: SynthMatch train split under
--data-root, generated small into a temporary folder when absent. --paper times the real pair
redkitchen_0_5_regtr of rgm_scene.paths.shared_3dmatch(), or a generated room-corner pair of
similar size when that is absent (the line printed says which).
"""
from __future__ import annotations

import argparse
import copy
import json
import platform
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch


from benchmarks._common import PAIR_SAMPLES, real_or_generated_pair, write_json
from rgm_scene.config import load_config
from rgm_scene.paths import CHECKOUT_DIR, default_checkpoint, default_synth_root, shared_3dmatch
from rgm_scene.train import _datasets, epoch_indices, init_weights, make_loader, start_state, train_step

CONFIGS = CHECKOUT_DIR / "configs"


def switches(cfg):
    """{name: (section, key, value when off)} for the optimisations this checkout has; section
    "process" is not a config section but flush_denormals, set around the variant's steps."""
    s = {"hard_match_sampling": ("train", "hard_match_every", 1), "loader_workers": ("train", "num_workers", 0),
         "flush_denormals": ("process", "flush_denormals", False)}
    for key in ("share_influence", "cpu_kernels", "two_pass_norm"):
        if hasattr(cfg.backbone, key):
            s[key] = ("backbone", key, False)
    return s


def variant(cfg, off):
    """(config, flush_denormals) with the given switches off."""
    out, flush = copy.deepcopy(cfg), True
    for section, key, value in off:
        if section == "process":
            flush = value
        else:
            setattr(getattr(out, section), key, value)
    return out, flush


def make_variants(cfg, workers: int):
    cfg = copy.deepcopy(cfg)
    cfg.train.num_workers = max(cfg.train.num_workers, workers)
    sw = switches(cfg)
    out = {"before": variant(cfg, sw.values()), "after": (cfg, True)}
    for name, spec in sw.items():
        out[f"only {name}"] = variant(cfg, [v for n, v in sw.items() if n != name])
    return out


class Runner:
    """A training run that can be advanced a few steps at a time."""

    def __init__(self, spec, train_set, init=None):
        cfg, self.flush = spec
        self.cfg = cfg
        self.state = start_state(cfg, resume=False, log=lambda *_: None)
        if init is not None:  # trained weights: a trained head's attention is what makes denormals
            init_weights(self.state.model, init, self.state.device, cfg)   # refuses another local_frames
        self.loader, self.sampler = make_loader(train_set, cfg)
        n = len(train_set)
        self.order = epoch_indices(n, cfg.train.seed, 0, 0, 1)
        self.pos = 0

    def steps(self, k: int):
        """Seconds of each of the next k steps (data loading included)."""
        batches = [[self.order[(self.pos + i) % len(self.order)]] for i in range(k)]
        self.pos += k
        self.sampler.set(0, batches)
        torch.set_flush_denormal(self.flush)  # one torch thread (see --threads): applies to all work
        times, t0 = [], time.perf_counter()
        for batch in self.loader:
            train_step(self.state, batch, self.cfg)
            t1 = time.perf_counter()
            times.append(t1 - t0)
            t0 = t1
        return times


def bench_training(cfg, train_set, workers, rounds, steps_per_round, init=None):
    runners = {name: Runner(v, train_set, init) for name, v in make_variants(cfg, workers).items()}
    times = {name: [] for name in runners}
    for name, r in runners.items():  # warm-up: Numba compiles, workers start
        r.steps(3)
    for _ in range(rounds):
        for name, r in runners.items():
            times[name] += r.steps(steps_per_round)
    base = statistics.median(times["before"])
    rows = []
    for name, t in times.items():
        med = statistics.median(t)
        rows.append({"variant": name, "s_per_step": med, "steps_per_s": 1 / med, "speedup_vs_before": base / med,
                     "steps": len(t)})
    return rows


def bench_long(cfg, train_set, steps, epoch_len, init=None):
    r = Runner((cfg, True), train_set, init)
    t = r.steps(steps)
    return [float(np.sum(t[k:k + epoch_len])) for k in range(0, steps, epoch_len)]


def bench_paper_pair(workers, samples: int = PAIR_SAMPLES):
    """Paper width on the real pair redkitchen_0_5_regtr, or on a generated room-corner pair of
    similar size (``samples``, benchmarks/_common.py) without ../shared: KPFCN forward, the two
    test-time passes, Soft2Hard and RANSAC of one pair."""
    from rgm_scene.network import RGMNetwork, collate_pairs
    from rgm_scene.pipeline import estimate, infer, match
    from rgm_scene.geometry import voxelize

    src, tgt, data = real_or_generated_pair(shared_3dmatch(), "redkitchen_0_5_regtr", samples)
    cfg = load_config(CONFIGS / "3dmatch.yaml")
    torch.manual_seed(0)
    model = RGMNetwork(cfg)
    src = voxelize(src, cfg.data.voxel_size)
    tgt = voxelize(tgt, cfg.data.voxel_size)
    batch = collate_pairs([{"src": src, "tgt": tgt}], cfg)
    out = {"data": data}
    with torch.no_grad():
        model.backbone(batch.pyramid)
        t = []
        for _ in range(3):
            t0 = time.perf_counter()
            model.backbone(batch.pyramid)
            t.append(time.perf_counter() - t0)
        out["kpfcn_forward_s"] = statistics.median(t)
        t0 = time.perf_counter()
        pair = infer(model, src, tgt, cfg, "cpu")
        out["network_two_passes_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        corr = match(pair, cfg.matching, top_k=5000)
        out["soft2hard_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        estimate(corr, cfg.matching, seed=0)
        out["ransac_s"] = time.perf_counter() - t0
    out["whole_pair_s"] = out["network_two_passes_s"] + out["soft2hard_s"] + out["ransac_s"]
    out["n_correspondences"] = len(corr)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(CONFIGS / "synthmatch.yaml"))
    ap.add_argument("--data-root", default=str(default_synth_root()))
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--steps-per-round", type=int, default=10)
    ap.add_argument("--workers", type=int, default=1, help="loader workers of the variants that use them")
    ap.add_argument("--paper", action="store_true",
                    help="also time configs/3dmatch.yaml on one pair (real, or generated without ../shared)")
    ap.add_argument("--long", type=int, default=0, help="also run this many steps and report s per epoch")
    ap.add_argument("--epoch-len", type=int, default=300)
    ap.add_argument("--threads", type=int, default=1,
                    help="torch and Numba threads (1: every switch, flush_denormals included, acts on all work)")
    ap.add_argument("--init", default=str(default_checkpoint()),
                    help="start every variant from these weights (default: the shipped checkpoint, which has "
                         "configs/synthmatch.yaml's architecture); 'none' for a fresh initialisation")
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args(argv)
    init = None if a.init == "none" else a.init
    import numba
    torch.set_num_threads(a.threads)
    numba.set_num_threads(a.threads)

    root = Path(a.data_root)
    tmp = None
    if not (root / "train.pkl").is_file():
        from rgm_scene.synthmatch import generate_split
        tmp = tempfile.TemporaryDirectory()
        root = Path(tmp.name)
        print(f"no SynthMatch train split under {a.data_root}: generating 2 small scenes into {root}")
        for split in ("train", "val"):
            generate_split(root, split, num_scenes=2, seed=0, verbose=False)
    cfg = load_config(a.config, {"data": {"root": str(root)}, "train": {"out_dir": tempfile.mkdtemp()}})
    train_set, _ = _datasets(cfg)
    report = {"machine": f"{platform.processor() or platform.machine()}, {torch.get_num_threads()} torch threads",
              "config": a.config}
    report["training"] = bench_training(cfg, train_set, a.workers, a.rounds, a.steps_per_round, init)
    report["init"] = init
    print(f"training steps on {a.config} from {init or 'a fresh initialisation'} ({report['machine']}; "
          f"variants in turns, median s/step):")
    for r in report["training"]:
        print(f"  {r['variant']:28s} {r['s_per_step']:.3f} s/step  {r['steps_per_s']:.2f} steps/s  "
              f"x{r['speedup_vs_before']:.2f} vs before  ({r['steps']} steps)")
    if a.long:
        per_epoch = bench_long(cfg, train_set, a.long, a.epoch_len, init)
        report["seconds_per_epoch"] = per_epoch
        print(f"seconds per {a.epoch_len}-step epoch over {a.long} steps: "
              + ", ".join(f"{v:.1f}" for v in per_epoch)
              + f" (max/min {max(per_epoch) / min(per_epoch):.2f})")
    if a.paper:
        report["paper_pair"] = bench_paper_pair(a.workers)
        print(f"paper width (configs/3dmatch.yaml) on the {report['paper_pair']['data']}:",
              json.dumps({k: round(v, 3) if isinstance(v, float) else v for k, v in report["paper_pair"].items()
                          if k != "data"}))
    write_json(a.json, report)


if __name__ == "__main__":
    main()
