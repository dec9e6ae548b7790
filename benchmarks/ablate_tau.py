"""Ablate the Soft2Hard threshold tau from ONE inference cache: table and PNG of FMR/IR/RR vs tau.

FMR, IR and RR (scene-averaged) carry their 95 % bootstrap interval over scenes (rgm_scene.report):
the same scene resamples at every tau, so the intervals of two taus are comparable.

Example: python -m benchmarks.ablate_tau --split Synth3DLoMatch --out out/ablate_tau
On val: add --benchmark-root out/val_bench --fragments-root data/synthmatch (benchmarks/val_benchmark.py).
"""
import argparse
import json
import math
from pathlib import Path

from rgm_scene.benchmark import BenchmarkRequest, run_benchmark
from rgm_scene.paths import default_checkpoint, default_synth_root
from rgm_scene.protocol import SPLITS
from rgm_scene.report import interval_note, pct_ci


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--split", default="Synth3DLoMatch", choices=SPLITS)
    p.add_argument("--data-root", default=str(default_synth_root()))
    p.add_argument("--benchmark-root", default=None,
                   help="<split>/<scene>/gt.log, gt.info (default: --data-root), e.g. the val folders of "
                        "benchmarks/val_benchmark.py")
    p.add_argument("--fragments-root", default=None, help="<scene>/cloud_bin_<k>.* (default: --data-root)")
    p.add_argument("--checkpoint", default=str(default_checkpoint()))
    p.add_argument("--out", default="out/ablate_tau")
    p.add_argument("--taus", type=float, nargs="+", default=[0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9])
    p.add_argument("--num-corr", type=int, default=1000, help="one top-k setting for the comparison")
    p.add_argument("--device", default="auto")
    p.add_argument("--max-pairs", type=int, default=None)
    a = p.parse_args(argv)

    rows = []
    for tau in a.taus:
        req = BenchmarkRequest(a.split, a.data_root, a.out, checkpoint=a.checkpoint, tau=tau,
                               num_corr=[a.num_corr], device=a.device, max_pairs=a.max_pairs,
                               progress=False, log=lambda *_: None, benchmark_root=a.benchmark_root,
                               fragments_root=a.fragments_root)
        res = run_benchmark(req)
        r = res["per_num_corr"][str(a.num_corr)]
        rows.append({"tau": tau, "FMR": r["FMR"], "IR": r["IR"], "RR": r["RR"],
                     "FMR_ci": r["FMR_ci"], "IR_ci": r["IR_ci"], "RR_ci": r["RR_ci"], "bootstrap": r["bootstrap"],
                     "RR_pair_averaged": r["RR_pair_averaged"], "mean_n_corr": r["mean_n_corr"],
                     "network_calls": res["stats"]["network_calls"]})
    out = Path(a.out)
    (out / "ablate_tau.json").write_text(json.dumps(rows, indent=2))
    lines = [f"tau ablation on {a.split}, top-{a.num_corr} correspondences, one inference cache "
             f"(network passes: first tau {rows[0]['network_calls']}, later taus "
             f"{sum(r['network_calls'] for r in rows[1:])}); {interval_note(rows)}",
             "| tau | FMR % | IR % | RR % (scene-avg) | RR % (pair-avg) | mean #corr |", "|---|---|---|---|---|---|"]
    for r in rows:
        pair_rr = "n/a" if r["RR_pair_averaged"] is None else f"{100 * r['RR_pair_averaged']:.1f}"
        lines.append(f"| {r['tau']:.1f} | {pct_ci(r, 'FMR').strip()} | {pct_ci(r, 'IR').strip()} | "
                     f"{pct_ci(r, 'RR').strip()} | {pair_rr} | {r['mean_n_corr']:.0f} |")
    table = "\n".join(lines) + "\n"
    (out / "ablate_tau.md").write_text(table)
    print(table)
    plot(out / "ablate_tau.png", rows, a.split, a.num_corr)
    print(f"plot: {out / 'ablate_tau.png'}")


def plot(path, rows, split, k):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    taus = [r["tau"] for r in rows]
    fig, ax = plt.subplots(figsize=(6, 4))
    for key in ("FMR", "IR", "RR"):
        y = [math.nan if r[key] is None else 100 * r[key] for r in rows]
        (line,) = ax.plot(taus, y, marker="o", label=key)
        ci = [r[f"{key}_ci"] for r in rows]
        if any(c is not None for c in ci):  # the bootstrap interval as a band
            ax.fill_between(taus, [math.nan if c is None else 100 * c[0] for c in ci],
                            [math.nan if c is None else 100 * c[1] for c in ci], color=line.get_color(), alpha=0.15)
    ax.set_xlabel("tau (Soft2Hard row/column-sum threshold)")
    ax.set_ylabel("%")
    ax.set_title(f"{split}, top-{k} correspondences (bands: 95 % bootstrap over scenes)")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


if __name__ == "__main__":
    main()
