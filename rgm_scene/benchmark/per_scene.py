"""One benchmark run scored by several checkpoints, each scene by the one that never saw it.

The scene-held-out protocol (docs/real_training.md) trains one checkpoint per fold; each records the
scenes it was trained on (``trained_scenes``). :func:`run_per_scene_checkpoints` gives every scene
of the split to the single checkpoint whose training did not include it, runs an ordinary
:func:`rgm_scene.benchmark.run.run_benchmark` per checkpoint on that checkpoint's scenes, and merges
the per-pair rows into one results.json whose summary is computed over all pairs, as if one model
had scored them.
"""
from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Dict, List, Sequence

from rgm_scene.benchmark.context import benchmark_records, read_rows, results_dir, rows_at
from rgm_scene.benchmark.run import BenchmarkRequest, pair_timing, run_benchmark
from rgm_scene.outputs import output_lock
from rgm_scene.report import RowKey, summarise, write_est_logs, write_outputs

PER_CHECKPOINT_DIR = "per_checkpoint"   # <out>/per_checkpoint/<k>_<stem>/: one ordinary run per checkpoint


def assign_checkpoints(checkpoints: Sequence[Path], scenes: Sequence[str]) -> Dict[str, Path]:
    """{scene: the one checkpoint of ``checkpoints`` not trained on it}. ValueError, naming the
    problem, for a checkpoint that records no training scenes (its held-out scenes are unknown), a
    scene every checkpoint saw, or a scene that two or more never saw (which would be ambiguous)."""
    from rgm_scene.checkpoint import read_checkpoint, trained_scenes

    if len(set(map(str, checkpoints))) != len(checkpoints) or len(checkpoints) < 2:
        raise ValueError("--checkpoint-per-scene needs two or more different checkpoints")
    seen = {}
    for ck in checkpoints:
        if not Path(ck).is_file():
            raise FileNotFoundError(f"checkpoint not found: {ck}")
        seen[ck] = set(trained_scenes(read_checkpoint(ck)[0]))
        if not seen[ck]:
            raise ValueError(f"checkpoint {ck} records no training scenes (trained_scenes), so the scenes it "
                             f"never saw are unknown; --checkpoint-per-scene needs checkpoints that record them")
    chosen = {}
    for scene in dict.fromkeys(scenes):
        unseen = [ck for ck in checkpoints if scene not in seen[ck]]
        if not unseen:
            raise ValueError(f"scene {scene} was in the training of every checkpoint given: no held-out score")
        if len(unseen) > 1:
            raise ValueError(f"scene {scene} is held out by {len(unseen)} checkpoints "
                             f"({', '.join(map(str, unseen))}): give one checkpoint per fold")
        chosen[scene] = unseen[0]
    return chosen


def _group_root(benchmark_root: Path, split: str, scenes: Sequence[str], dst: Path) -> Path:
    """A benchmark root holding only ``scenes`` of ``split``: links to the original scene folders,
    so the lists read are the official files themselves."""
    for scene in scenes:
        link = dst / split / scene
        target = (benchmark_root / split / scene).resolve()
        if link.is_symlink() and Path(os.readlink(link)) == target:
            continue
        link.parent.mkdir(parents=True, exist_ok=True)
        if link.is_symlink():
            link.unlink()
        link.symlink_to(target, target_is_directory=True)
    return dst


def run_per_scene_checkpoints(request: BenchmarkRequest, checkpoints: Sequence[Path]) -> dict:
    """``request`` (an RGM method, its ``checkpoint`` ignored) run once per checkpoint of
    ``checkpoints`` on the scenes assigned to it (:func:`assign_checkpoints`), into
    ``<out>/per_checkpoint/<k>_<stem>/``; ``<out>`` gets the merged results.{json,csv,md} and
    est_traj/ over every pair. ``every`` and ``max_pairs`` apply to each checkpoint's scenes. Returns the merged
    results.json content."""
    req = dataclasses.replace(request, checkpoint=checkpoints[0]).validate()
    if not req.rgm:
        raise ValueError(f"--checkpoint-per-scene scores a network: method '{req.method}' has none")
    records = benchmark_records(req.split, req.benchmark_dir, req.every)
    chosen = assign_checkpoints([Path(c) for c in checkpoints], [r.scene for r in records])
    out = Path(req.out_dir)
    with output_lock(out):
        subs: List[tuple] = []
        for k, ck in enumerate(Path(c) for c in checkpoints):
            scenes = [s for s, c in chosen.items() if c == ck]
            if not scenes:
                continue
            name = f"{k}_{ck.stem}"
            root = _group_root(req.benchmark_dir, req.split, scenes, out / PER_CHECKPOINT_DIR / "lists" / name)
            sub = dataclasses.replace(req, checkpoint=ck, out_dir=out / PER_CHECKPOINT_DIR / name,
                                      benchmark_root=root,
                                      fragments_root=req.fragments_dir, allow_seen_scenes=False)
            subs.append((ck, sub, run_benchmark(sub)))
    return _merge(req, records, chosen, subs)


def _merge(req: BenchmarkRequest, records, chosen: Dict[str, Path], subs) -> dict:
    first = subs[0][2]
    method, tau = first["method"], first["tau"]
    rows: Dict[RowKey, object] = {}
    for _, sub, _res in subs:
        rows.update(read_rows(results_dir(sub.out_dir, method) / "pairs.jsonl"))
    used = [r for r in records if r.scene in chosen]
    if req.max_pairs is not None:
        kept = {(r.scene, r.i, r.j) for _, sub, _res in subs
                for r in benchmark_records(req.split, sub.benchmark_dir, req.every)[:req.max_pairs]}
        used = [r for r in used if (r.scene, r.i, r.j) in kept]
    per_setting = {k: rows_at(used, rows, method, tau, k) for k in first["per_num_corr"]}
    merged = dict(first)
    merged.update({
        "checkpoint": None,
        "checkpoint_per_scene": {s: str(c) for s, c in chosen.items()},
        "checkpoint_sha256": {str(ck): res["identity"].get("checkpoint_sha256") for ck, _, res in subs},
        "per_checkpoint_runs": [str(sub.out_dir) for _, sub, _ in subs],
        "benchmark_root": str(req.benchmark_dir),
        "n_pairs_all": len(used),
        "every": req.every,
        "per_num_corr": {k: summarise(v) for k, v in per_setting.items()},
        "timing_s_per_pair": pair_timing(method, per_setting),
        "identity": {"per_checkpoint": [res["identity"] for _, _, res in subs]},
        "stats": None,
    })
    out = results_dir(req.out_dir, method)
    write_outputs(out, merged)
    write_est_logs(out, req.split, used, per_setting)
    return merged
