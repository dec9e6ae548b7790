"""Loss and slack ablation at equal budgets: train each arm, benchmark it, print the arms side by side.

Arms (every other setting is the config's, the same for all of them, and so is the budget):
  ce      loss.type ce, alpha 0.5, gamma 0
  focal   loss.type focal, alpha 0.25, gamma 2
  ot      focal, with head.sinkhorn_slack: ot (optimal-transport slack marginals) instead of the config's
A suffix -ir<metres> also sets loss.ignore_radius: focal-ir0, focal-ir0.15. --set section.key=value
changes the config of every arm (values as in the YAML file).

Each arm trains into <out>/train_<arm> (resumable: a rerun with the same arguments continues where
the last one stopped, a finished arm trains nothing; another config in the same folder is refused by
rgm_scene.train), is benchmarked on the test splits (<out>/bench_<arm>/<split>, default
Synth3DMatch and Synth3DLoMatch) and on the 7 real 3DMatch pairs (skipped, with the reason printed,
when rgm_scene.paths.shared_3dmatch() is absent). The table shows the val figures of each arm's
training log first: settings are chosen on them, never on the test splits. --val-only trains and
prints only those. Output: <out>/ablate_loss.json and <out>/ablate_loss.md.

Example (SynthMatch): python -m benchmarks.ablate_loss --out out/ablate_loss --max-steps 2000
ignore_radius on val: python -m benchmarks.ablate_loss --out out/ablate_ir --arms focal-ir0 focal-ir0.15 focal-ir0.3 --val-only
With 3DMatch: add --config configs/3dmatch.yaml --data-root /path/to/3dmatch --splits 3DMatch 3DLoMatch --bench-root ...
"""
from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path
from typing import Dict, List, Optional


from rgm_scene.config import ConfigError, load_config, parse_overrides
from rgm_scene.benchmark import BenchmarkRequest, run_benchmark
from rgm_scene.logs import command_logging
from rgm_scene.paths import shared_3dmatch
from rgm_scene.protocol import RR_THRESHOLD, SPLITS
from rgm_scene.report import interval_note, pct_ci, summarise
from rgm_scene.train import train

ARMS: Dict[str, dict] = {
    "ce": {"loss": {"type": "ce", "alpha": 0.5, "gamma": 0.0}},
    "focal": {"loss": {"type": "focal", "alpha": 0.25, "gamma": 2.0}},
    "ot": {"loss": {"type": "focal", "alpha": 0.25, "gamma": 2.0}, "head": {"sinkhorn_slack": "ot"}},
}
TEST_SPLITS = ("Synth3DMatch", "Synth3DLoMatch")
VAL_KEYS = ("val_RR", "val_inlier_ratio", "val_feature_top1", "val_loss")
_ARM = re.compile(r"^(?P<base>[a-z]+)(?:-ir(?P<ir>\d+(?:\.\d+)?))?$")


def arm_overrides(name: str) -> dict:
    """The config overrides of an arm name: a base arm of ARMS, optionally -ir<metres>."""
    m = _ARM.match(name)
    if not m or m["base"] not in ARMS:
        raise ValueError(f"unknown arm {name!r}: use {', '.join(ARMS)}, optionally with -ir<metres> "
                         f"(loss.ignore_radius), e.g. focal-ir0.15")
    out = {section: dict(values) for section, values in ARMS[m["base"]].items()}
    if m["ir"] is not None:
        out.setdefault("loss", {})["ignore_radius"] = float(m["ir"])
    return out


def _keys(d: dict, prefix: str = "") -> List[str]:
    return [k for key, v in d.items() for k in (_keys(v, f"{prefix}{key}.") if isinstance(v, dict) else [prefix + key])]


def arm_config(config_path, arm: str, sets: dict, out: Path, epochs: Optional[int], data_root: Optional[str]):
    """The arm's validated Config: the file, the shared --set overrides, the arm's own settings, and
    its training folder. A --set of a key the arm sets is an error: which would win is not obvious."""
    own = arm_overrides(arm)
    clash = sorted(set(_keys(own)) & set(_keys(sets)))
    if clash:
        raise ConfigError(f"--set {clash[0]} clashes with arm {arm!r}, which sets it (use an arm name instead)")
    overrides = json.loads(json.dumps(sets))  # a copy: the merge below must not leak into other arms
    for section, values in own.items():
        overrides.setdefault(section, {}).update(values)
    overrides.setdefault("train", {})["out_dir"] = str(out / f"train_{arm}")
    if epochs is not None:
        overrides["train"]["epochs"] = epochs
    if data_root:
        overrides.setdefault("data", {})["root"] = data_root
    return load_config(config_path, overrides)


def val_figures(history: List[dict]) -> dict:
    """The last logged epoch's validation figures (None before the first epoch is done). history:
    train()'s, the rows of train_log.jsonl as last.pt stores them (a line logged just before a kill
    whose checkpoint was never written is not among them, so no epoch appears twice)."""
    rows = [r for r in history if "val_RR" in r]
    if not rows:
        return {"epoch": None, "step": None, **{k: None for k in VAL_KEYS}}
    last = rows[-1]
    return {"epoch": last["epoch"], "step": last["step"], **{k: last.get(k) for k in VAL_KEYS}}


def real_pair_figures(rows) -> dict:
    """Counts and summary of one arm's real-pair rows (one seed): registered = correspondence RMSE
    below RR_THRESHOLD (every pair), official RR successes among the pairs it counts (j - i > 1)."""
    summary = summarise(rows)
    return {"n_pairs": len(rows),
            "registered": sum(r.corr_rmse is not None and r.corr_rmse < RR_THRESHOLD for r in rows),
            "official_successes": sum(r.success for r in rows),
            "official_counted": sum(r.rr == "counted" for r in rows),
            "registered_pairs": [r.scene for r in rows if r.corr_rmse is not None and r.corr_rmse < RR_THRESHOLD],
            "summary": summary}


def _f(v, scale: float = 100.0, spec: str = ".1f") -> str:
    return "n/a" if v is None or v != v else format(scale * v, spec)


def format_tables(res: dict) -> str:
    """Markdown: val figures per arm, then test splits (per #corr), then the real pairs."""
    arms = res["arms"]
    lines = [f"**Loss / slack ablation** ({res['settings']['budget']}; config {res['settings']['config']}"
             + (f"; --set {' '.join(res['settings']['set'])}" if res['settings']['set'] else "") + ")", "",
             f"Val split, last logged epoch (choose settings here): the first {res['settings']['val_pairs']} "
             f"val pairs; val RR = RMSE of the source points under the estimate against the ground truth "
             f"< 0.2 m, one network pass, at most 10k RANSAC iterations", "",
             "| arm | epoch | step | val RR % | val IR % | val top-1 % | val loss |", "|---|---|---|---|---|---|---|"]
    for name, a in arms.items():
        v = a["val"]
        lines.append(f"| {name} | {_f(v['epoch'], 1, 'd')} | {_f(v['step'], 1, 'd')} | {_f(v['val_RR'])} | "
                     f"{_f(v['val_inlier_ratio'])} | {_f(v['val_feature_top1'])} | {_f(v['val_loss'], 1, '.4f')} |")
    tested = {n: a for n, a in arms.items() if a.get("test")}
    if tested:
        summaries = [s for a in tested.values() for split in a["test"].values() for s in split.values()]
        lines += ["", "Test splits: FMR / IR / official RR, scene-averaged; " + interval_note(summaries), "",
                  "| arm | split | #corr | FMR % | IR % | RR % | RR pairs |", "|---|---|---|---|---|---|---|"]
        for name, a in tested.items():
            for split, per_k in a["test"].items():
                for k, s in per_k.items():
                    lines.append(f"| {name} | {split} | {k} | {pct_ci(s, 'FMR').strip()} | {pct_ci(s, 'IR').strip()} | "
                                 f"{pct_ci(s, 'RR').strip()} | {s['n_pairs']} |")
    real = {n: a["real_pairs"] for n, a in arms.items() if "real_pairs" in a}
    if real:
        skipped = [r["skipped"] for r in real.values() if "skipped" in r]
        lines += [""]
        if skipped:
            lines.append(f"Real 3DMatch pairs: skipped ({skipped[0]})")
        else:
            summaries = [r["summary"] for r in real.values()]
            lines += [f"Real 3DMatch pairs, one seed: registered = correspondence RMSE < {RR_THRESHOLD} m (all "
                      f"pairs); official RR over the pairs with j - i > 1; FMR / IR averaged over pairs; "
                      + interval_note(summaries, unit="pairs"), "",
                      "| arm | registered | official RR | FMR % | IR % | registered pairs |", "|---|---|---|---|---|---|"]
            for name, r in real.items():
                s = r["summary"]
                lines.append(f"| {name} | {r['registered']}/{r['n_pairs']} | {r['official_successes']}/"
                             f"{r['official_counted']} | {pct_ci(s, 'FMR').strip()} | {pct_ci(s, 'IR').strip()} | "
                             f"{', '.join(r['registered_pairs']) or '-'} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default="configs/synthmatch.yaml")
    p.add_argument("--arms", nargs="+", default=list(ARMS),
                   help=f"arms to run (default: {' '.join(ARMS)}); -ir<metres> sets loss.ignore_radius")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="config override for every arm, e.g. --set train.device=cuda (repeatable)")
    p.add_argument("--data-root", default=None, help="training data root (default: the config's)")
    p.add_argument("--bench-root", default=None, help="benchmark data root (default: the training root)")
    p.add_argument("--splits", nargs="+", default=list(TEST_SPLITS), choices=SPLITS)
    p.add_argument("--real-root", type=Path, default=shared_3dmatch(),
                   help="shared/data/3dmatch with the 7 real pairs (default: rgm_scene.paths.shared_3dmatch())")
    p.add_argument("--out", default="out/ablate_loss")
    p.add_argument("--epochs", type=int, default=None, help="override train.epochs (the same for every arm)")
    p.add_argument("--max-steps", type=int, default=None, help="stop every arm after this many steps")
    p.add_argument("--max-pairs", type=int, default=None, help="benchmark only the first N pairs of each split")
    p.add_argument("--num-corr", type=int, nargs="+", default=None)
    p.add_argument("--val-only", action="store_true", help="train and report the val figures only")
    a = p.parse_args(argv)
    try:
        return run(a)
    except (ValueError, FileNotFoundError) as exc:  # ConfigError and CheckpointError are ValueErrors
        print(f"ablate_loss: error: {exc}", file=sys.stderr)
        return 1


def run(a) -> int:
    out = Path(a.out)
    sets = parse_overrides(a.set)
    if len(set(a.arms)) != len(a.arms):
        raise ValueError(f"--arms lists an arm twice: {a.arms}")
    # every config and data folder is checked before the first arm trains for hours
    cfgs = {arm: arm_config(a.config, arm, sets, out, a.epochs, a.data_root) for arm in a.arms}
    bench_root = Path(a.bench_root or next(iter(cfgs.values())).data.root)
    if not a.val_only:
        missing = [s for s in a.splits if not (bench_root / s).is_dir()]
        if missing:
            raise FileNotFoundError(f"test split folder(s) not found: {', '.join(str(bench_root / s) for s in missing)} "
                                    f"(generate them with rgm-synthmatch --split test, or pass --bench-root)")
    pairs, real_skip = None, None
    if not a.val_only:
        from rgm_scene.real_pairs import load_real_pairs
        try:
            pairs = load_real_pairs(a.real_root)
        except FileNotFoundError as exc:
            real_skip = str(exc)
            print(f"real 3DMatch pairs skipped: {real_skip}")
    budget = (f"max_steps {a.max_steps}" if a.max_steps else "no step limit") + \
        f", epochs {next(iter(cfgs.values())).train.epochs}"
    res = {"settings": {"config": str(a.config), "arms": a.arms, "set": a.set, "budget": budget,
                        "max_steps": a.max_steps, "epochs": a.epochs, "splits": [] if a.val_only else a.splits,
                        "bench_root": str(bench_root), "real_root": str(a.real_root), "val_only": a.val_only,
                        "val_pairs": next(iter(cfgs.values())).train.val_max_pairs or "all"},
           "arms": {}}
    with command_logging("ablate_loss"):   # each arm's epochs and inference summary on stderr
        for arm, cfg in cfgs.items():
            print(f"== {arm}: {arm_overrides(arm)}")
            try:
                tr = train(cfg, resume=True, max_steps=a.max_steps)
            except ValueError as exc:
                raise ValueError(f"arm {arm}: {exc} (here: another --out, or delete {cfg.train.out_dir})") from None
            entry = {"overrides": arm_overrides(arm), "train_dir": cfg.train.out_dir, "step": tr["step"],
                     "val": val_figures(tr["history"])}
            ckpt = tr["checkpoint"]
            if not a.val_only:
                entry["test"] = {}
                for split in a.splits:
                    req = BenchmarkRequest(split, bench_root, out / f"bench_{arm}" / split, checkpoint=ckpt,
                                           num_corr=a.num_corr, device=cfg.train.device, max_pairs=a.max_pairs,
                                           progress=False, log=lambda *_: None, replace_stale=True)
                    r = run_benchmark(req)
                    entry["test"][split] = r["per_num_corr"]
                if pairs is None:
                    entry["real_pairs"] = {"skipped": real_skip}
                else:
                    from rgm_scene.real_pairs import rgm_registerer, score_real_pairs
                    rows = score_real_pairs(pairs, rgm_registerer(ckpt, cfg.train.device), "rgm", progress=False)
                    entry["real_pairs"] = real_pair_figures(rows)
            res["arms"][arm] = entry
    out.mkdir(parents=True, exist_ok=True)
    (out / "ablate_loss.json").write_text(json.dumps(res, indent=2))
    table = format_tables(res)
    (out / "ablate_loss.md").write_text(table)
    print(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
