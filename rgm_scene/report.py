"""Per-pair result rows and the one place that turns them into tables.

A :class:`PairRow` is one registered pair under one setting (method, tau, top-k): its inlier ratio,
official gt.info RMSE and whether the official RR counts it. :func:`summarise` averages rows per
scene and overall (scene-averaged, as the published tables, and pair-averaged, both labelled) and
puts a seeded percentile bootstrap interval over scenes on the scene-averaged FMR, IR and RR
(:func:`scene_bootstrap`); :func:`write_outputs` writes results.json / results.csv / results.md.
"""
from __future__ import annotations

import csv
import json
import math
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Dict, List, NamedTuple, Optional, Sequence, Union

import numpy as np

from rgm_scene.geometry import rotation_error_deg
from rgm_scene.metrics import inlier_ratio, pair_registration
from rgm_scene.protocol import FMR_THRESHOLD, RR_THRESHOLD


# The layout of a summary (results.json's per_num_corr entries). Apart from RESULTS_VERSION in
# benchmark/run.py, which marks per-pair rows and caches stale: a summary is recomputed from the rows
# on every run, so a layout change needs no rerun. 2: FMR_ci / IR_ci / RR_ci and bootstrap.
# 3: low_confidence, low_confidence_fraction, unrated.
SUMMARY_VERSION = 3


class RowKey(NamedTuple):
    """What identifies a per-pair row in pairs.jsonl (num_corr as text: a count or 'all')."""
    scene: str
    i: int
    j: int
    method: str
    tau: Optional[float]
    num_corr: str


@dataclass
class PairRow:
    """One pair under one setting. IR in [0, 1]; rmse: official gt.info RMSE in metres (None: no
    estimate or no information); rr: 'counted' | 'adjacent' (j - i <= 1) | 'zero_information';
    success: counted and rmse <= RR_THRESHOLD; RRE degrees, RTE metres (None without estimate);
    transform: row-major 4x4 (None: failed); corr_rmse: RMSE of ground-truth point correspondences
    (the seed paper's RR, where the points are known); seconds: per stage; identity: digest of
    everything the row depends on (settings, checkpoint, data), so a stale row is never reused;
    pass_kept: RGM's test-time pass (1-based) whose matrix the row used (None for FPFH);
    inlier_count, inlier_ratio, fitness, confidence: the estimate's own evidence, without ground
    truth (rgm_scene.confidence; None when the row was scored without the clouds)."""
    scene: str
    i: int
    j: int
    method: str
    tau: Optional[float]
    num_corr: Union[int, str]
    IR: float
    n_corr: int
    rr: str
    success: bool
    rmse: Optional[float] = None
    RRE: Optional[float] = None
    RTE: Optional[float] = None
    transform: Optional[List[float]] = None
    corr_rmse: Optional[float] = None
    seconds: Dict[str, float] = field(default_factory=dict)
    identity: str = ""
    pass_kept: Optional[int] = None
    inlier_count: Optional[int] = None
    inlier_ratio: Optional[float] = None
    fitness: Optional[float] = None
    confidence: Optional[str] = None

    @property
    def key(self) -> RowKey:
        return RowKey(self.scene, self.i, self.j, self.method, self.tau, str(self.num_corr))

    def to_json(self) -> str:
        return json.dumps(asdict(self))

    @classmethod
    def from_json(cls, line: str) -> "PairRow":
        """A row from one pairs.jsonl line; ValueError for a cut or foreign line."""
        try:
            d = json.loads(line)
            if not isinstance(d, dict) or set(d) != {f.name for f in fields(cls)}:
                raise ValueError("not a pair row")
            return cls(**d)
        except (json.JSONDecodeError, TypeError) as exc:
            raise ValueError(str(exc)) from None


def score_pair(rec, method: str, tau: Optional[float], num_corr, T_est: Optional[np.ndarray],
               src_corr: np.ndarray, tgt_corr: np.ndarray, seconds: Optional[dict] = None,
               corr_rmse: Optional[float] = None, pass_kept: Optional[int] = None,
               evidence: Optional[dict] = None) -> PairRow:
    """The row of one registration of benchmark record ``rec`` (a PairRecord with transform and
    information); T_est (4, 4) or None (failure); src_corr / tgt_corr (K, 3) metres; pass_kept:
    the test-time pass the correspondences came from (RGM only); evidence: confidence.evidence's dict."""
    T_gt = rec.transform
    status, rmse, success = pair_registration(rec, None if T_est is None else np.asarray(T_est, dtype=np.float64))
    row = PairRow(scene=rec.scene, i=rec.i, j=rec.j, method=method, tau=tau, num_corr=num_corr,
                  IR=inlier_ratio(src_corr, tgt_corr, T_gt), n_corr=int(len(src_corr)), rr=status,
                  success=False, corr_rmse=corr_rmse, seconds=dict(seconds or {}),
                  pass_kept=None if pass_kept is None else int(pass_kept), **(evidence or {}))
    if T_est is not None:
        T_est = np.asarray(T_est, dtype=np.float64)
        row.transform = T_est.reshape(-1).tolist()
        row.rmse, row.success = rmse, success
        row.RRE = float(rotation_error_deg(T_est[:3, :3], T_gt[:3, :3]))
        row.RTE = float(np.linalg.norm(T_est[:3, 3] - T_gt[:3, 3]))
    return row


def _mean(values) -> Optional[float]:
    values = list(values)
    return float(np.mean(values)) if values else None


# The scene bootstrap's defaults. One fixed seed for every setting: all settings of a run (and all
# runs over the same scenes) see the same resamples, so their intervals are reproducible and paired.
BOOTSTRAP_RESAMPLES = 1000
BOOTSTRAP_SEED = 0
BOOTSTRAP_LEVEL = 0.95
SCENE_METRICS = ("FMR", "IR", "RR")


def bootstrap_indices(n_scenes: int, resamples: int = BOOTSTRAP_RESAMPLES, seed: int = BOOTSTRAP_SEED) -> np.ndarray:
    """(resamples, n_scenes) int64 scene indices drawn uniformly with replacement. These are the
    draws of scipy.stats.bootstrap given rng=np.random.default_rng(seed) and one batch, which the
    tests use as a reference."""
    return np.random.default_rng(seed).integers(0, n_scenes, (resamples, n_scenes))


def resampled_means(values, idx: np.ndarray) -> np.ndarray:
    """Scene average of each resample. values (S,) per-scene figures, NaN where a scene has none
    (RR: no counted pair); idx (B, S) indices into values. A NaN scene drops out of its resample's
    mean, as it drops out of the point estimate; (B,) result, NaN for a resample that drew only
    NaN scenes."""
    v = np.asarray(values, dtype=np.float64)
    has = ~np.isnan(v)
    sums = np.where(has, v, 0.0)[idx].sum(axis=1)
    counts = has[idx].sum(axis=1)
    return np.where(counts > 0, sums / np.maximum(counts, 1), np.nan)


def percentile_interval(stats, level: float = BOOTSTRAP_LEVEL) -> Optional[List[float]]:
    """[lo, hi]: the (1 - level) / 2 and (1 + level) / 2 quantiles (linear interpolation, as
    np.quantile and scipy.stats.bootstrap's percentile method) of the finite entries of stats (B,)."""
    s = np.asarray(stats, dtype=np.float64)
    s = s[~np.isnan(s)]
    if s.size == 0:
        return None
    lo, hi = np.quantile(s, [(1 - level) / 2, (1 + level) / 2])
    return [float(lo), float(hi)]


def scene_bootstrap(per_scene: Dict[str, dict], resamples: int = BOOTSTRAP_RESAMPLES,
                    seed: int = BOOTSTRAP_SEED, level: float = BOOTSTRAP_LEVEL) -> dict:
    """Percentile bootstrap over scenes of the scene-averaged FMR, IR and RR of a summary's
    ``per_scene`` (scene -> {"FMR", "IR", "RR" (None: no counted pair)}, fractions): scenes are
    drawn with replacement, ``resamples`` times, the same draws for the three metrics, and each
    metric is averaged over the drawn scenes that have it. Returns ``{"FMR_ci": [lo, hi], "IR_ci",
    "RR_ci", "bootstrap": {...}}``; an interval is None (n/a) when fewer than two scenes have the
    metric, because one scene says nothing about the spread between scenes (its every resample is
    itself, which would read as a zero-width interval)."""
    names = sorted(per_scene)  # by name: the interval does not depend on the order of the rows
    idx = bootstrap_indices(len(names), resamples, seed) if names else None
    values = {key: np.array([np.nan if per_scene[s][key] is None else per_scene[s][key] for s in names],
                            np.float64) for key in SCENE_METRICS}
    out: dict = {}
    resamples_rr = 0
    for key, v in values.items():
        means = resampled_means(v, idx) if np.sum(~np.isnan(v)) >= 2 else None
        out[f"{key}_ci"] = None if means is None else percentile_interval(means, level)
        if key == "RR" and means is not None:
            resamples_rr = int(np.sum(~np.isnan(means)))  # those that drew a scene with RR
    out["bootstrap"] = {"method": "percentile", "unit": "scene", "level": level, "resamples": resamples,
                        "seed": seed, "n_scenes": len(names),
                        "n_scenes_RR": int(np.sum(~np.isnan(values["RR"]))), "resamples_RR": resamples_rr}
    return out


def summarise(rows: Sequence[PairRow], resamples: int = BOOTSTRAP_RESAMPLES, seed: int = BOOTSTRAP_SEED,
              level: float = BOOTSTRAP_LEVEL) -> dict:
    """FMR, IR, RR (official), RRE/RTE of one setting's rows, per scene (in order of appearance)
    and overall: scene-averaged (``FMR``, ``IR``, ``RR``) and pair-averaged (``*_pair_averaged``).
    FMR / IR count every pair; RR only 'counted' rows; RRE / RTE average the successes.
    ``FMR_ci``, ``IR_ci``, ``RR_ci`` and ``bootstrap``: the scene-averaged figures' percentile
    bootstrap interval over scenes (:func:`scene_bootstrap`). ``pass_kept``: {pass: pairs} over the
    rows that record one (RGM's test-time guard). ``low_confidence``: rows whose own evidence says
    'low' (rgm_scene.confidence), ``low_confidence_fraction`` of all rows; ``unrated``: rows with
    no verdict (scored without the clouds)."""
    scenes: Dict[str, List[PairRow]] = {}
    for r in rows:
        scenes.setdefault(r.scene, []).append(r)
    per_scene = {}
    for s, rs in scenes.items():
        counted = [r.success for r in rs if r.rr == "counted"]
        per_scene[s] = {"n_pairs_all": len(rs), "IR": float(np.mean([r.IR for r in rs])),
                        "FMR": float(np.mean([r.IR > FMR_THRESHOLD for r in rs])),
                        "RR": _mean(counted)}
    counted = [r for r in rows if r.rr == "counted"]
    ok = [r for r in counted if r.success]
    with_corr = [r.corr_rmse for r in rows if r.corr_rmse is not None]
    return {
        "FMR": float(np.mean([v["FMR"] for v in per_scene.values()])),
        "IR": float(np.mean([v["IR"] for v in per_scene.values()])),
        "RR": _mean(v["RR"] for v in per_scene.values() if v["RR"] is not None),
        **scene_bootstrap(per_scene, resamples, seed, level),
        "FMR_pair_averaged": float(np.mean([r.IR > FMR_THRESHOLD for r in rows])),
        "IR_pair_averaged": float(np.mean([r.IR for r in rows])),
        "RR_pair_averaged": _mean(r.success for r in counted),
        "RR_corr_pair_averaged": _mean(v < RR_THRESHOLD for v in with_corr),
        "RRE": _mean(r.RRE for r in ok),
        "RTE": _mean(r.RTE for r in ok),
        "n_pairs": len(counted),
        "n_pairs_all": len(rows),
        "mean_n_corr": float(np.mean([r.n_corr for r in rows])),
        "low_confidence": sum(r.confidence == "low" for r in rows),
        "low_confidence_fraction": float(np.mean([r.confidence == "low" for r in rows])),
        "unrated": sum(r.confidence is None for r in rows),
        "zero_information_pairs": [[r.scene, r.i, r.j] for r in rows if r.rr == "zero_information"],
        "pass_kept": {str(p): sum(r.pass_kept == p for r in rows)
                      for p in sorted({r.pass_kept for r in rows if r.pass_kept is not None})},
        "per_scene": per_scene,
    }


def timing_summary(rows: Sequence[PairRow]) -> dict:
    """Mean seconds per pair of every stage that appears in the rows."""
    stages = sorted({k for r in rows for k in r.seconds})
    return {k: float(np.mean([r.seconds[k] for r in rows if k in r.seconds])) for k in stages}


def write_outputs(out_dir, results: dict) -> None:
    """results.json (everything), results.csv (overall and per-scene rows), results.md (the table)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)  # a refined method's <out>/<method>/ is new
    (out_dir / "results.json").write_text(json.dumps(results, indent=2))
    cols = ["num_corr", "FMR", "IR", "RR", "RR_pair_averaged", "RRE", "RTE", "n_pairs"]
    # the interval columns go last, so a reader of the older columns by position still works
    ci_cols = [f"{m}_ci_{end}" for m in SCENE_METRICS for end in ("lo", "hi")]
    with open(out_dir / "results.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["scene"] + cols + ci_cols)
        for k, res in results["per_num_corr"].items():
            ci = [("" if res.get(f"{m}_ci") is None else res[f"{m}_ci"][e]) for m in SCENE_METRICS for e in (0, 1)]
            w.writerow(["overall"] + [k] + [res[c] for c in cols[1:]] + ci)
            for s, v in res["per_scene"].items():
                w.writerow([s, k, v["FMR"], v["IR"], v["RR"], "", "", "", v["n_pairs_all"]] + [""] * len(ci_cols))
    (out_dir / "results.md").write_text(format_table(results, markdown=True))


def write_est_logs(out_dir, split: str, records, per_setting: Dict[str, List[PairRow]]) -> None:
    """``<out>/est_traj/<split>/<num_corr>/<scene>/est.log``: the estimates in the gt.log format that
    the official 3DMatch evaluation and Predator's scripts read (a failed estimate as the identity).
    ``records`` and each setting's rows are aligned (record k <-> row k)."""
    from rgm_scene.data.gt_files import write_gt_log

    for k, rows in per_setting.items():
        scenes: Dict[str, list] = {}
        for rec, row in zip(records, rows):
            T = np.eye(4) if row.transform is None else np.array(row.transform).reshape(4, 4)
            scenes.setdefault(rec.scene, []).append((rec.i, rec.j, rec.n_fragments, T))
        for scene, entries in scenes.items():
            folder = Path(out_dir) / "est_traj" / split / str(k) / scene
            folder.mkdir(parents=True, exist_ok=True)
            write_gt_log(folder / "est.log", entries)


def _pct(v) -> str:
    return "  n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{100 * v:5.1f}"


def pct_ci(summary: dict, key: str) -> str:
    """``summary[key]`` in percent with its bootstrap interval when there is one: '41.6 [35.0, 48.1]'."""
    ci = summary.get(f"{key}_ci")
    text = _pct(summary[key])
    return text if ci is None else f"{text} [{100 * ci[0]:.1f}, {100 * ci[1]:.1f}]"


def interval_note(summaries: Sequence[dict], unit: str = "scenes") -> str:
    """One sentence on the intervals of these summaries (the bootstrap settings, and why any is n/a);
    ``unit`` names what the summaries' scenes are (the real-pair summaries have one per pair)."""
    boots = [s["bootstrap"] for s in summaries if "bootstrap" in s]
    if not boots:
        return "no bootstrap intervals (results written before they existed)"
    b = boots[0]
    counts = sorted({c["n_scenes"] for c in boots})
    over = f"the {counts[0]} {unit}" if len(counts) == 1 else f"each line's {unit} ({'/'.join(map(str, counts))})"
    text = (f"[lo, hi]: {100 * b['level']:.0f} % percentile bootstrap interval over {over} "
            f"({b['resamples']} resamples, seed {b['seed']})")
    if any(s.get(f"{m}_ci") is None for s in summaries for m in SCENE_METRICS if s.get(m) is not None):
        text += f"; none where fewer than 2 {unit} have the figure (RR: {unit} with a counted pair)"
    return text


def _lay_out(title: str, head: List[str], rows: List[List[str]], markdown: bool) -> List[str]:
    if markdown:
        return ([f"**{title}**", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
                + ["| " + " | ".join(r) + " |" for r in rows])
    widths = [max(len(h), *(len(r[c]) for r in rows)) for c, h in enumerate(head)]
    return ([title, "  ".join(h.rjust(w) for h, w in zip(head, widths))]
            + ["  ".join(v.rjust(w) for v, w in zip(r, widths)) for r in rows])


def _deg(v) -> str:
    return "n/a" if v is None else f"{v:.2f}"


def _cm(v) -> str:
    return "n/a" if v is None else f"{100 * v:.1f}"


def format_table(results: dict, markdown: bool = False) -> str:
    """The benchmark table of results.json: one line per top-k setting."""
    head = ["#corr", "FMR %", "IR %", "RR % (scene-avg)", "RR % (pair-avg)", "RRE deg", "RTE cm", "RR pairs"]
    refine = results.get("refine")
    refined = (f", refined by point-to-plane ICP at {refine['distances']} m (beyond the paper's protocol)"
               if refine else "")
    rotate = results.get("rotate")
    if rotate is None:
        turned = ""
    elif results.get("rotate_about") == "heading":
        turned = (f", each pair's target fragment turned by a random heading (about its y axis) about its "
                  f"centroid (--rotate {rotate} --rotate-about heading)")
    else:
        turned = f", each pair's target fragment turned by a random rotation about its centroid (--rotate {rotate})"
    title = (f"{results['method'].upper()} on {results['split']} (tau={results['tau']}{refined}{turned}): official RR "
             f"(gt.info RMSE <= 0.2 m, pairs with j-i>1); FMR/IR on all {results['n_pairs_all']} pairs; "
             f"FMR/IR scene-averaged; RRE/RTE over successful pairs")
    rows = [[k, pct_ci(r, "FMR"), pct_ci(r, "IR"), pct_ci(r, "RR"), _pct(r["RR_pair_averaged"]), _deg(r["RRE"]),
             _cm(r["RTE"]), str(r["n_pairs"])] for k, r in results["per_num_corr"].items()]
    lines = _lay_out(title, head, rows, markdown)
    sep = "\n" if markdown else ""
    lines.append(sep + interval_note(list(results["per_num_corr"].values())))
    first = next(iter(results["per_num_corr"].values()))
    zero = first["zero_information_pairs"]
    if zero:
        lines.append(f"{sep}Excluded from RR (all-zero gt.info matrix): "
                     + ", ".join(f"{s} {i}-{j}" for s, i, j in zero))
    lows = {k: r["low_confidence"] for k, r in results["per_num_corr"].items() if "low_confidence" in r}
    if lows:
        lines.append(f"{sep}Confidence low (the result's own evidence, no ground truth): "
                     + ", ".join(f"{n} of {results['per_num_corr'][k]['n_pairs_all']} pairs at {k}"
                                 for k, n in lows.items()))
    if first.get("pass_kept"):
        lines.append(f"{sep}Test-time pass kept by the inlier guard: "
                     + ", ".join(f"pass {p} on {n} pairs" for p, n in first["pass_kept"].items()))
    t = results.get("timing_s_per_pair", {})
    if t:
        lines.append(sep + "Seconds per pair: " + ", ".join(f"{k} {v:.3f}" for k, v in t.items()))
    return "\n".join(lines) + "\n"


def format_scene_table(summary: dict, title: str, markdown: bool = True) -> str:
    """One line per scene of a :func:`summarise` result, then the two labelled overall lines."""
    head = ["scene", "pairs", "FMR %", "IR %", "RR %"]
    rows = [[s, str(v["n_pairs_all"]), _pct(v["FMR"]), _pct(v["IR"]), _pct(v["RR"])]
            for s, v in summary["per_scene"].items()]
    rows.append([f"scene-averaged ({len(summary['per_scene'])} scenes)", str(summary["n_pairs_all"]),
                 pct_ci(summary, "FMR"), pct_ci(summary, "IR"), pct_ci(summary, "RR")])
    rows.append(["pair-averaged", str(summary["n_pairs_all"]), _pct(summary["FMR_pair_averaged"]),
                 _pct(summary["IR_pair_averaged"]), _pct(summary["RR_pair_averaged"])])
    lines = _lay_out(title, head, rows, markdown)
    lines.append(("\n" if markdown else "") + f"RRE {_deg(summary['RRE'])} deg, RTE {_cm(summary['RTE'])} cm "
                 f"over the {summary['n_pairs']} RR pairs' successes; correspondence-RMSE RR (pair-averaged) "
                 f"{_pct(summary['RR_corr_pair_averaged'])} %; {interval_note([summary])}")
    return "\n".join(lines) + "\n"
