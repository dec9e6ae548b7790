"""How close the Manhattan-frame rotation hypotheses come to the ground truth (no network).

For every ``--every``-th pair of a benchmark split (SynthMatch val lists from
``python -m benchmarks.val_benchmark``, or any 3DMatch-layout root), both fragments are voxelised
at ``--voxel`` and their Manhattan frames estimated (rgm_scene.manhattan, normals within
``--normal-radius``, axes fitted within ``--angle``); the best of the 24 hypotheses M_tgt G M_src^T
is compared with the gt.log rotation. Prints the share of pairs within 2 / 5 / 10 / 20 degrees and
the median error. The hypotheses turn with either cloud, so the figure holds for turned pairs too.

    python -m benchmarks.frame_accuracy --benchmark-root out/val_bench --fragments-root data/synthmatch \\
        --split Synth3DLoMatch --normal-radius 0.25 --angle 10

``--runs`` (record folders of a run with the rotation search, as ``merge_scene_runs`` takes them)
says where its failures come from. The search's starts are the 24 hypotheses and the pair as given
(the identity of the turned problem). The runs' counted pairs are split by whether a start lies
within ``--near`` degrees of the truth, with RR in each part; a failure with such a start is "a
wrong turn kept" when its estimate (turned back by the run's ``--rotate`` motion) lies within
``--near`` degrees of another start, one ``--near`` or more from the truth, and "lost at the right
turn" otherwise. Only the runs' scenes are read; each of their official pairs must have a row.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from rgm_scene.benchmark.merge import load_scene_runs
from rgm_scene.data.threedmatch import fragment_path, load_benchmark, load_fragment
from rgm_scene.geometry import rotation_error_deg, voxelize
from rgm_scene.manhattan import cloud_frame, frame_turns
from rgm_scene.rotation import target_motions

THRESHOLDS_DEG = (2, 5, 10, 20)


def pair_turns(records, fragments_root, voxel: float, radius: float, angle: float) -> list:
    """Each record's 24 frame hypotheses (24, 3, 3), turns of src = fragment j onto tgt = fragment i
    (each fragment's frame estimated once, on the cloud voxelised at ``voxel`` metres)."""
    frames = {}

    def frame(scene, k):
        if (scene, k) not in frames:
            pts = voxelize(load_fragment(fragment_path(fragments_root, scene, k)), voxel)
            frames[(scene, k)] = cloud_frame(pts, radius, angle).R
        return frames[(scene, k)]
    return [frame_turns(frame(r.scene, r.j), frame(r.scene, r.i)) for r in records]


def hypothesis_errors(turns: list, rotations) -> np.ndarray:
    """(P, S) degrees from each pair's rotation (3, 3) to each of its S candidates (S, 3, 3); a
    row of NaN for a NaN rotation (a pair with no estimate)."""
    return np.array([[rotation_error_deg(H, R) if np.isfinite(R).all() else np.nan for H in hs]
                     for hs, R in zip(turns, rotations)])


def failure_split(truth_err: np.ndarray, est_err: np.ndarray, rows, near: float) -> dict:
    """The counted pairs of ``rows`` (a PairRow per pair) by whether a start lies within ``near``
    degrees of the truth (truth_err (P, S) degrees from each pair's S starts): pairs and RR % in
    each part; the failures among those with one, "wrong_turn" where the estimate lies within
    ``near`` of a start that is ``near`` or more from the truth (est_err (P, S) degrees, NaN rows
    where a pair has no estimate), "right_turn" otherwise; "wrong_given": the wrong turns whose
    start was the last, the pair as given."""
    counted = np.array([r.rr == "counted" for r in rows])
    success = np.array([bool(r.success) for r in rows])
    good = truth_err.min(axis=1) < near
    with np.errstate(invalid="ignore"):
        wrong_at = (est_err < near) & (truth_err >= near)
    wrong = wrong_at.any(axis=1)

    def part(mask):
        n = int((mask & counted).sum())
        return {"pairs": n, "rr": 100.0 * (success & mask & counted).sum() / n if n else float("nan")}
    lost = counted & good & ~success
    return {"near": part(good), "far": part(~good), "wrong_turn": int((lost & wrong).sum()),
            "right_turn": int((lost & ~wrong).sum()), "wrong_given": int((lost & wrong_at[:, -1]).sum())}


def run_turns(records, motions: dict) -> list:
    """Each record's turn (3, 3) in the run: its motion's rotation, the identity without one."""
    return [motions.get((r.scene, r.i, r.j), np.eye(4))[:3, :3] for r in records]


def search_starts(turns: list, given: list) -> list:
    """Each pair's starts of the search in the unturned problem (25, 3, 3): its 24 frame
    hypotheses, then the pair as the run gave it (R^T for the run's turn R (3, 3), ``given``)."""
    return [np.concatenate([hs, R.T[None]]) for hs, R in zip(turns, given)]


def estimate_rotations(rows, given: list) -> list:
    """Each row's estimated rotation (3, 3) in the unturned problem (the run's turn R undone:
    R^T R_est), NaN where the row has no estimate."""
    return [np.full((3, 3), np.nan) if row.transform is None
            else R.T @ np.asarray(row.transform, np.float64).reshape(4, 4)[:3, :3]
            for row, R in zip(rows, given)]


def split_run(turns: list, records, rows, motions: dict, near: float) -> dict:
    """failure_split of a run: each record's frame hypotheses ``turns`` (24, 3, 3) and the pair as
    the run gave it (its turn from ``motions``) as the starts, scored against the records' truths
    and the rows' estimates, ``near`` degrees."""
    given = run_turns(records, motions)
    starts = search_starts(turns, given)
    truths = [r.transform[:3, :3] for r in records]
    return failure_split(hypothesis_errors(starts, truths),
                         hypothesis_errors(starts, estimate_rotations(rows, given)), rows, near)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--benchmark-root", required=True)
    ap.add_argument("--fragments-root", required=True)
    ap.add_argument("--split", required=True)
    ap.add_argument("--every", type=int, default=1, help="every Nth pair of the split (gt.log order)")
    ap.add_argument("--voxel", type=float, default=0.05, help="metres (the shipped config's data.voxel_size)")
    ap.add_argument("--normal-radius", type=float, default=0.25, help="metres (matching.frame_normal_radius)")
    ap.add_argument("--angle", type=float, default=10.0, help="degrees (matching.frame_angle_deg)")
    ap.add_argument("--runs", nargs="+", metavar="DIR",
                    help="record folders of a search run (results.json, pairs.jsonl): split its failures (docstring)")
    ap.add_argument("--num-corr", default=None,
                    help="with --runs: the num_corr setting to read (default: their only one)")
    ap.add_argument("--near", type=float, default=None,
                    help="with --runs: degrees within which a start is the right turn (default 10)")
    a = ap.parse_args(argv)
    if not a.runs and (a.num_corr is not None or a.near is not None):
        ap.error("--num-corr and --near apply to --runs only")
    a.near = 10.0 if a.near is None else a.near
    if a.every < 1 or not (a.voxel > 0 and a.normal_radius > 0 and 0 < a.angle < 45 and 0 < a.near < 180):
        ap.error("--every must be >= 1, --voxel and --normal-radius > 0, --angle in (0, 45), --near in (0, 180)")
    if a.runs and a.every != 1:
        ap.error("--runs reads every pair of the runs' scenes; leave --every at 1")
    for flag, path in (("--benchmark-root", a.benchmark_root), ("--fragments-root", a.fragments_root)):
        if not Path(path).is_dir():
            ap.error(f"{flag}: not a folder: {path}")
    runs = None
    if a.runs:
        try:
            runs = load_scene_runs(a.split, a.benchmark_root, a.runs, allow_partial=True)
        except (ValueError, FileNotFoundError) as exc:
            ap.error(str(exc))
        num_corr = a.num_corr or (next(iter(runs.rows)) if len(runs.rows) == 1 else None)
        if num_corr not in runs.rows:
            ap.error(f"--num-corr: choose one of the runs' settings {', '.join(runs.rows)}, got {a.num_corr}")
        records = runs.records
    else:
        records = load_benchmark(a.benchmark_root, a.split)[::a.every]
    if not records:
        ap.error(f"no pairs in every {a.every}th pair of {a.split}")
    turns = pair_turns(records, a.fragments_root, a.voxel, a.normal_radius, a.angle)
    truths = [r.transform[:3, :3] for r in records]
    err = hypothesis_errors(turns, truths).min(axis=1)
    print(f"{a.split}: {len(err)} pairs, normal radius {a.normal_radius:g} m, angle {a.angle:g} deg: "
          + ", ".join(f"{100.0 * (err < t).mean():.1f} % within {t} deg" for t in THRESHOLDS_DEG)
          + f"; median {np.median(err):.2f} deg")
    if runs is not None:
        rows, first = runs.rows[num_corr], runs.first
        motions = target_motions(first.get("rotate"), a.fragments_root, records, first.get("rotate_about") or "so3")
        f = split_run(turns, records, rows, motions, a.near)
        print(f"{first['method']}, tau {first['tau']}, num_corr {num_corr}, rotate {first.get('rotate')}, counted "
              f"pairs: a start within {a.near:g} deg: {f['near']['pairs']} pairs, RR {f['near']['rr']:.1f} %; "
              f"none: {f['far']['pairs']} pairs, RR {f['far']['rr']:.1f} %. Failures with such a start: "
              f"{f['wrong_turn']} kept a wrong turn ({f['wrong_given']} of them the pair as given), "
              f"{f['right_turn']} lost at the right turn")
    return 0


if __name__ == "__main__":
    sys.exit(main())
