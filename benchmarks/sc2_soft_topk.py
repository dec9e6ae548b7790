"""SC2-PCR on RGM's soft matrix (the top-k entries of C~, before Soft2Hard: more candidates, one
node may appear in several) against SC2-PCR on the hard matches (Soft2Hard at tau, top-k), on one
split's inference cache; for the val folders of benchmarks/val_benchmark.py.

    python -m benchmarks.sc2_soft_topk --split Synth3DLoMatch --data-root VAL_FOLDERS --out OUT
        [--num-corr 250 1000 2500]

The hard arm is the benchmark's own rgm-sc2 rows (a BenchmarkRequest with ``estimator="sc2"``, which
also makes the cache); the soft arm reads that cache only. Both are scored by report.score_pair, so IR
and FMR are of each arm's own candidates.
"""
import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from rgm_scene.checkpoint import config_from_checkpoint, load_checkpoint
from rgm_scene.benchmark import BenchmarkRequest, benchmark_records, cache_path, run_benchmark
from rgm_scene.paths import default_checkpoint, default_synth_root
from rgm_scene.pipeline import PairOutput
from rgm_scene.protocol import SPLITS
from rgm_scene.report import score_pair, summarise
from rgm_scene.sc2 import sc2_pcr


def soft_top_k(pair: PairOutput, k: int):
    """The k largest positive entries of pair.C (n, m), descending (ties by flat index):
    src (k', 3), tgt (k', 3) float32 metres, k' <= k."""
    flat = pair.C.ravel()
    order = np.argsort(-flat, kind="stable")[:k]
    order = order[flat[order] > 0]
    r, c = np.unravel_index(order, pair.C.shape)
    return pair.src_nodes[r], pair.tgt_nodes[c]


def _summary(rows):
    s = summarise(rows)
    return {key: s[key] for key in ("RR", "RR_pair_averaged", "FMR", "IR", "RRE", "RTE")}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--split", default="Synth3DLoMatch", choices=SPLITS)
    p.add_argument("--data-root", default=str(default_synth_root()))
    p.add_argument("--benchmark-root", default=None)
    p.add_argument("--fragments-root", default=None)
    p.add_argument("--checkpoint", default=str(default_checkpoint()))
    p.add_argument("--out", required=True)
    p.add_argument("--num-corr", type=int, nargs="+", default=[250, 1000, 2500])
    p.add_argument("--device", default="auto")
    p.add_argument("--max-pairs", type=int, default=None)
    p.add_argument("--json", default=None)
    a = p.parse_args(argv)
    if not Path(a.checkpoint).is_file():
        p.error(f"argument --checkpoint: file not found: {a.checkpoint}")
    if any(k < 3 for k in a.num_corr):
        p.error("argument --num-corr: at least 3")
    cfg = config_from_checkpoint(load_checkpoint(a.checkpoint), a.checkpoint)
    hard = run_benchmark(BenchmarkRequest(a.split, a.data_root, a.out, checkpoint=a.checkpoint, num_corr=a.num_corr,
                                          device=a.device, max_pairs=a.max_pairs, progress=False, estimator="sc2",
                                          benchmark_root=a.benchmark_root, fragments_root=a.fragments_root))
    records = benchmark_records(a.split, Path(a.benchmark_root or a.data_root))[:a.max_pairs]
    params = cfg.matching.sc2_params()
    out = {"split": a.split, "checkpoint": a.checkpoint, "tau": hard["tau"], "arms": []}
    print(f"{'arm':>6} {'k':>5} | {'RR %':>6} {'RR pair %':>9} {'FMR %':>6} {'IR %':>6} | {'sc2 s':>6}")
    for k in a.num_corr:
        h = hard["per_num_corr"][str(k)]
        out["arms"].append({"arm": "hard", "k": k, **{key: h[key] for key in ("RR", "RR_pair_averaged", "FMR",
                                                                            "IR", "RRE", "RTE")},
                            "sc2_s": hard["timing_s_per_pair"].get("sc2")})
        rows, secs = [], []
        for rec in records:
            pair, _ = PairOutput.from_npz(cache_path(a.out, rec))
            src, tgt = soft_top_k(pair, k)
            t0 = time.perf_counter()
            T = sc2_pcr(src, tgt, params).transform if len(src) >= 3 else None
            secs.append(time.perf_counter() - t0)
            rows.append(score_pair(rec, "rgm-sc2-soft", None, k, T, src, tgt, {"sc2": secs[-1]}))
        out["arms"].append({"arm": "soft", "k": k, **_summary(rows), "sc2_s": float(np.mean(secs))})
    for arm in out["arms"]:
        print(f"{arm['arm']:>6} {arm['k']:>5} | {100 * arm['RR']:>6.1f} {100 * arm['RR_pair_averaged']:>9.1f} "
              f"{100 * arm['FMR']:>6.1f} {100 * arm['IR']:>6.1f} | {arm['sc2_s'] or 0:>6.3f}")
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
