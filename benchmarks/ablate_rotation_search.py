"""The rotation search's settings (matching.rotation_beam and rotation_margin) chosen on SynthMatch val.

For every ``--every``-th pair of a val benchmark split (``python -m benchmarks.val_benchmark``), as
given or with its target turned (``--rotate SEED``, as ``rgm-benchmark --rotate``), pass 1 runs once
per element of the rotation group of order ``--hypotheses``, then a second pass from each of the
``--record-beam`` best hypotheses and from the identity. Every pass's inlier score (the test-time
guard's) and whether its own estimate registers the pair (official gt.info RMSE <= 0.2 m) are
written to ``<out>/records.jsonl``. Each rule (beam B, margin a, with pipeline.beam_order and
pick_chain, and K = 1: src as given) is then scored on those same records, so every rule sees the
same network outputs. RR here is the kept pass's own estimate's (the benchmark's final top-k RANSAC
on the kept matrix can differ by a pair or two), over the pairs with j - i > 1.

    python -m benchmarks.val_benchmark --data-root data/synthmatch --out out/val_bench
    python -m benchmarks.ablate_rotation_search --benchmark-root out/val_bench \\
        --fragments-root data/synthmatch --split Synth3DMatch --rotate 0 --every 12 --out out/rot_rules
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from rgm_scene.benchmark.context import load_pair
from rgm_scene.checkpoint import load_model
from rgm_scene.config import check_rotation_args, with_matching
from rgm_scene.data.threedmatch import load_benchmark
from rgm_scene.geometry import about_point, voxelize
from rgm_scene.metrics import pair_registration
from rgm_scene.paths import default_checkpoint
from rgm_scene.pipeline import beam_order, moved_pass, pick_chain, score_pass, start_rotations, unmoved_side
from rgm_scene.rotation import rotated_records, target_motions
from rgm_scene.rotation_groups import GROUP_ORDERS, MOVED_CLOUDS, ROTATION_FRAMES

BEAMS = (1, 4, 8)
MARGINS = (1.0, 1.25, 1.5, 2.0, 3.0)


def record_pair(model, cfg, rec, src, tgt, record_beam: int) -> dict:
    """Pass 1 per hypothesis (pipeline.start_rotations under cfg.matching), pass 2 from the
    ``record_beam`` best and the identity: {"s1", "ok1", "s2", "ok2"} lists (None where pass 2 did
    not run)."""
    m = cfg.matching
    fixed_name, fixed_side = unmoved_side(m), None

    def one_pass(T_start):
        # as pipeline.infer runs and scores a pass (seed 0), the unmoved cloud's backbone once
        nonlocal fixed_side
        pair = moved_pass(model, src, tgt, T_start, cfg, "cpu", move=m.moved_cloud,
                          **({} if fixed_side is None else {fixed_name: fixed_side}))
        fixed_side = getattr(pair, fixed_name)
        score, T = score_pass(pair, m, 0, "cpu")
        return score, T, bool(pair_registration(rec, T)[2])

    centre = np.asarray(src, np.float64).mean(axis=0)
    first = [one_pass(about_point(R, centre)) for R in start_rotations(src, tgt, m)]
    s2, ok2 = [None] * len(first), [None] * len(first)
    for h in beam_order([f[0] for f in first], record_beam):
        if first[h][1] is not None:
            s2[h], _, ok2[h] = one_pass(first[h][1])
    return {"s1": [int(f[0]) for f in first], "ok1": [f[2] for f in first], "s2": s2, "ok2": ok2}


def chain(r: dict, h: int):
    """(score, registered) of hypothesis h's chain under the guard of two test-time iterations:
    pass 2 stands if it scores at least pass 1's."""
    if r["s2"][h] is not None and r["s2"][h] >= r["s1"][h]:
        return r["s2"][h], r["ok2"][h]
    return r["s1"][h], r["ok1"][h]


def rule_success(r: dict, beam: int, margin: float) -> bool:
    beams = beam_order(r["s1"], beam)
    return chain(r, pick_chain(beams, {h: chain(r, h)[0] for h in beams}, margin))[1]


def table(records) -> str:
    """RR % (of the counted pairs) for src as given, the oracle and each (beam, margin) rule."""
    counted = [r for r in records if r["counted"]]
    pct = lambda k: f"{100.0 * k / max(len(counted), 1):.1f}"   # noqa: E731
    oracle = sum(any(r["ok1"]) or any(bool(x) for x in r["ok2"]) for r in counted)
    lines = [f"{len(counted)} counted pairs (j - i > 1) of {len(records)}; RR % of the kept pass's own estimate. "
             f"Src as given (K = 1): {pct(sum(chain(r, 0)[1] for r in counted))}; some hypothesis or chain "
             f"registers (oracle): {pct(oracle)}", "",
             "| beam | " + " | ".join(f"margin {a:g}" for a in MARGINS) + " |", "|---|" + "---|" * len(MARGINS)]
    for beam in BEAMS:
        lines.append(f"| {beam} | " + " | ".join(pct(sum(rule_success(r, beam, a) for r in counted))
                                             for a in MARGINS) + " |")
    return "\n".join(lines) + "\n"


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--benchmark-root", required=True, help="val benchmark lists (benchmarks.val_benchmark)")
    ap.add_argument("--fragments-root", required=True, help="the val fragments (data/synthmatch)")
    ap.add_argument("--split", required=True, choices=("Synth3DMatch", "Synth3DLoMatch"))
    ap.add_argument("--rotate", type=int, default=None, metavar="SEED", help="turn each target (rgm-benchmark --rotate)")
    ap.add_argument("--every", type=int, default=1, help="every Nth pair of the split (gt.log order)")
    ap.add_argument("--hypotheses", type=int, default=24, choices=[k for k in GROUP_ORDERS if k > 1])
    ap.add_argument("--frame", default="none", choices=ROTATION_FRAMES,
                    help="matching.rotation_frame: manhattan = the identity and 24 Manhattan-frame turns (needs --hypotheses 24)")
    ap.add_argument("--moved-cloud", default="src", choices=MOVED_CLOUDS,
                    help="matching.moved_cloud: the cloud the hypotheses and pass 2 move (tgt: src seen as given)")
    ap.add_argument("--record-beam", type=int, default=max(BEAMS), help="pass 2 from this many best (and the identity)")
    ap.add_argument("--checkpoint", default=str(default_checkpoint()))
    ap.add_argument("--out", required=True, type=Path)
    return ap


def main(argv=None) -> int:
    ap = parser()
    a = ap.parse_args(argv)
    if a.every < 1 or a.record_beam < max(BEAMS):
        ap.error(f"--every must be >= 1 and --record-beam >= {max(BEAMS)}")
    try:
        check_rotation_args(a.hypotheses, a.frame, a.moved_cloud, ("--hypotheses", "--frame", "--moved-cloud"))
    except ValueError as exc:
        ap.error(str(exc))
    if a.rotate is not None and a.rotate < 0:
        ap.error(f"--rotate must be a seed >= 0, got {a.rotate}")
    for flag, path in (("--benchmark-root", a.benchmark_root), ("--fragments-root", a.fragments_root),
                       ("--checkpoint", a.checkpoint)):
        if not Path(path).exists():
            ap.error(f"{flag}: not found: {path}")
    records = load_benchmark(a.benchmark_root, a.split)[::a.every]
    motions = target_motions(a.rotate, a.fragments_root, records)
    records = rotated_records(records, motions)
    out = a.out / "records.jsonl"
    if out.exists():
        ap.error(f"--out: {out} exists (choose another folder)")
    a.out.mkdir(parents=True, exist_ok=True)
    model, cfg, _, _ = load_model(a.checkpoint, "cpu")
    model.eval()
    cfg = with_matching(cfg, rotation_hypotheses=a.hypotheses, rotation_frame=a.frame, moved_cloud=a.moved_cloud)
    done = []
    # no_grad as a context, not set_grad_enabled(False): main runs in-process in a test session too
    with open(out, "w") as fh, torch.no_grad():
        for rec in records:
            src, tgt = load_pair(a.fragments_root, rec, motions)
            src, tgt = (voxelize(x, cfg.data.voxel_size) for x in (src, tgt))
            r = {"scene": rec.scene, "i": rec.i, "j": rec.j, "counted": pair_registration(rec, None)[0] == "counted",
                 **record_pair(model, cfg, rec, src, tgt, a.record_beam)}
            fh.write(json.dumps(r) + "\n")
            fh.flush()
            done.append(r)
    page = (f"# Rotation search rules: {a.split}{'' if a.rotate is None else f', rotated (--rotate {a.rotate})'}, "
            f"every {a.every}th val pair, {a.hypotheses} hypotheses"
            f"{'' if a.frame == 'none' else f' ({a.frame} frames, after the identity)'}, moving {a.moved_cloud}\n\n" + table(done))
    (a.out / "rules.md").write_text(page)
    print(page)
    return 0


if __name__ == "__main__":
    sys.exit(main())
