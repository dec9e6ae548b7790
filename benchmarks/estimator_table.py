"""One table of every method label and top-k in benchmark out folders' pairs.jsonl: official RR
(scene- and pair-averaged), the DGR-style recall beside it (RRE < 15 deg and RTE < 30 cm, over all
pairs of the list, as SC2-PCR, PointDSC and MAC report 3DMatch / 3DLoMatch), FMR, IR and the
estimator's seconds per pair (RANSAC or SC2; FPFH: feature matching + estimator; its features are
in the rows' data seconds, cached per fragment).

    python -m benchmarks.estimator_table OUT [OUT ...] [--num-corr 1000] [--markdown]
"""
import argparse
import sys
from pathlib import Path

import numpy as np

from rgm_scene.benchmark import read_rows
from rgm_scene.report import summarise

DGR_RRE_DEG, DGR_RTE_M = 15.0, 0.30


def dgr_recall(rows):
    """(scene-averaged, pair-averaged) fraction of rows with an estimate within 15 deg / 30 cm."""
    ok = {}
    for r in rows:
        hit = r.RRE is not None and r.RRE < DGR_RRE_DEG and r.RTE < DGR_RTE_M
        ok.setdefault(r.scene, []).append(hit)
    return float(np.mean([np.mean(v) for v in ok.values()])), float(np.mean([h for v in ok.values() for h in v]))


def estimator_seconds(rows):
    keys = ("ransac", "sc2", "fpfh_ransac", "fpfh_sc2")
    vals = [next(r.seconds[k] for k in keys if k in r.seconds) for r in rows
            if any(k in r.seconds for k in keys)]
    return float(np.mean(vals)) if vals else float("nan")


def paired(outs, num_corr=None):
    """Per out folder and setting: for each -sc2 label, the official-RR pairs (counted) that only it
    or only its RANSAC label registers: {(out, label, tau, k): (sc2 only, ransac only, counted)}."""
    res = {}
    for out in outs:
        rows = read_rows(Path(out) / "pairs.jsonl")
        for key, r in rows.items():
            if "-sc2" not in key.method or (num_corr is not None and str(key.num_corr) not in (str(num_corr), "all")):
                continue
            base = rows.get(key._replace(method=key.method.replace("-sc2", "")))
            if base is None or r.rr != "counted":
                continue
            a, b, n = res.get((str(out), key.method, key.tau, key.num_corr), (0, 0, 0))
            res[(str(out), key.method, key.tau, key.num_corr)] = (a + (r.success and not base.success),
                                                                  b + (base.success and not r.success), n + 1)
    return res


def table(outs, num_corr=None):
    lines = []
    for out in outs:
        rows = read_rows(Path(out) / "pairs.jsonl").values()
        groups = {}
        for r in rows:
            if num_corr is None or str(r.num_corr) in (str(num_corr), "all"):
                groups.setdefault((r.method, r.tau, str(r.num_corr)), []).append(r)
        for (method, tau, k), rs in sorted(groups.items(), key=lambda g: (g[0][0], str(g[0][1]), g[0][2])):
            s = summarise(rs)
            d_scene, d_pair = dgr_recall(rs)
            lines.append(dict(out=str(out), method=method, tau=tau, num_corr=k, pairs=len(rs), RR=s["RR"],
                              RR_pair=s["RR_pair_averaged"], DGR=d_scene, DGR_pair=d_pair, FMR=s["FMR"], IR=s["IR"],
                              RRE=s["RRE"], RTE=s["RTE"], seconds=estimator_seconds(rs)))
    return lines


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("outs", nargs="+")
    p.add_argument("--num-corr", default=None, help="only this top-k (FPFH's 'all' rows always)")
    p.add_argument("--markdown", action="store_true")
    a = p.parse_args(argv)
    cols = ["out", "method", "num_corr", "pairs", "RR", "RR_pair", "DGR", "DGR_pair", "FMR", "IR", "RRE", "RTE",
            "seconds"]
    pct = {"RR", "RR_pair", "DGR", "DGR_pair", "FMR", "IR"}

    def fmt(c, v):
        if c in pct:
            return f"{100 * v:.1f}"
        if c == "RTE":
            return "-" if v is None else f"{100 * v:.1f}"
        if isinstance(v, float):
            return f"{v:.3f}"
        return "-" if v is None else str(v)

    rows = table(a.outs, a.num_corr)
    if a.markdown:
        print("| " + " | ".join(cols) + " |")
        print("|" + "---|" * len(cols))
        for r in rows:
            print("| " + " | ".join(fmt(c, r[c]) for c in cols) + " |")
    else:
        print(" ".join(f"{c:>10}" for c in cols))
        for r in rows:
            print(" ".join(f"{fmt(c, r[c]):>10}" for c in cols))
    for (out, label, tau, k), (a, b, n) in sorted(paired(a.outs, a.num_corr).items(), key=str):
        print(f"{out} {label} k={k}: of {n} counted pairs, {a} registered by {label} only, {b} by RANSAC only")
    return 0


if __name__ == "__main__":
    sys.exit(main())
