"""One split's summary from several benchmark runs that each scored some of its scenes.

A long run (the rotation search costs ~15 s per pair on 2 cores, so a full 3DLoMatch list takes
about 7 h) does not fit one working session, and a run's cache does not survive the machine. Each
scene can be run on its own (a benchmark root holding that scene's official folder) and its
results.json and pairs.jsonl kept; :func:`merge_scene_runs` then summarises the whole split as one
run would, after checking that the runs agree on every setting, that each scene comes from exactly
one run, and that each scene's rows are exactly its official pairs.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Sequence

from rgm_scene.benchmark.context import benchmark_records, read_rows, rows_at
from rgm_scene.benchmark.run import pair_timing
from rgm_scene.data.threedmatch import PairRecord
from rgm_scene.protocol import uses_checkpoint
from rgm_scene.report import PairRow, RowKey, summarise

# results.json fields that must be equal in every merged run (the rest is timing, paths, counts)
SAME_FIELDS = ("summary_version", "split", "method", "tau", "ransac", "refine", "estimator", "every",
               "rotate", "rotate_about")


def _rows_path(run_dir: Path) -> List[Path]:
    """A plain run keeps its rows in <run>/pairs.jsonl; a --checkpoint-per-scene run in each
    <run>/per_checkpoint/<k>_<stem>/pairs.jsonl."""
    if (run_dir / "pairs.jsonl").is_file():
        return [run_dir / "pairs.jsonl"]
    found = sorted(run_dir.glob("per_checkpoint/*/pairs.jsonl"))
    if not found:
        raise FileNotFoundError(f"no pairs.jsonl in {run_dir} (nor in its per_checkpoint/*/)")
    return found


def _settings(res: dict) -> dict:
    """The run's cache identities without their checkpoint digests (which differ between folds)."""
    ids = res.get("identity") or {}
    ids = ids.get("per_checkpoint", [ids])
    return {"fields": {k: res.get(k) for k in SAME_FIELDS},
            "num_corr": list(res["per_num_corr"]),
            "identity": [{k: v for k, v in i.items() if k != "checkpoint_sha256"} for i in ids]}


def _scene_checkpoints(res: dict, scenes) -> Dict[str, List[str]]:
    """{scene: [checkpoint path, sha256]} for the scenes a run scored ([None, None] for an FPFH
    run, which reads no checkpoint: runs made before results.json said so named the CLI's default)."""
    if not uses_checkpoint(res["method"]):
        return {s: [None, None] for s in scenes}
    if res.get("checkpoint_per_scene"):
        shas = res.get("checkpoint_sha256") or {}
        return {s: [res["checkpoint_per_scene"][s], shas.get(res["checkpoint_per_scene"][s])] for s in scenes}
    return {s: [res.get("checkpoint"), (res.get("identity") or {}).get("checkpoint_sha256")] for s in scenes}


@dataclass
class SceneRuns:
    """Several runs' rows of one split, checked (:func:`load_scene_runs`). first: the first run's
    results.json; records: the official pairs of the scenes they scored, in split order; rows:
    {num_corr: each record's row}; owner: {scene: the run that scored it}; checkpoints: {scene:
    [checkpoint path, sha256]}; missing: the split's scenes in no run; identity: the runs' shared
    cache identities (without checkpoint digests)."""
    first: dict
    records: List[PairRecord]
    rows: Dict[str, List[PairRow]]
    owner: Dict[str, Path]
    checkpoints: Dict[str, List[str]]
    missing: List[str]
    identity: list


def load_scene_runs(split: str, benchmark_root, run_dirs: Sequence, allow_partial: bool = False) -> SceneRuns:
    """The rows of ``run_dirs`` (each a folder with results.json and pairs.jsonl of an
    ``rgm-benchmark`` run of ``split``) over the official lists of ``<benchmark_root>/<split>``.
    ValueError, naming the problem, when the runs differ in a setting, an RGM run records no
    checkpoint digest or two differ in one checkpoint file, a scene is in two runs, a scene's rows
    are not exactly its official pairs, or (unless ``allow_partial``) a scene of the split is in
    no run."""
    runs = [Path(d) for d in run_dirs]
    if not runs:
        raise ValueError("no runs to merge")
    loaded = []
    for d in runs:
        f = d / "results.json"
        if not f.is_file():
            raise FileNotFoundError(f"results.json not found in {d}")
        res = json.loads(f.read_text())
        if res.get("split") != split:
            raise ValueError(f"{d} is a run of {res.get('split')}, not {split}")
        loaded.append((d, res))
    want = _settings(loaded[0][1])
    for d, res in loaded[1:]:
        got = _settings(res)
        diff = [k for k in SAME_FIELDS if want["fields"][k] != got["fields"][k]]
        diff += [k for k in ("num_corr", "identity") if want[k] != got[k]]
        if diff:
            raise ValueError(f"{d} differs from {loaded[0][0]} in {', '.join(diff)}")
    first = loaded[0][1]
    records = benchmark_records(split, benchmark_root, first.get("every") or 1)
    scenes_of_split = list(dict.fromkeys(r.scene for r in records))
    method, tau = first["method"], first["tau"]
    owner: Dict[str, Path] = {}
    checkpoints: Dict[str, List[str]] = {}
    rows: Dict[RowKey, object] = {}
    for d, res in loaded:
        run_rows = {}
        for p in _rows_path(d):
            run_rows.update(read_rows(p))
        scenes = list(dict.fromkeys(k.scene for k in run_rows))
        for s in scenes:
            if s not in scenes_of_split:
                raise ValueError(f"{d} scored scene {s}, which is not in {benchmark_root}/{split}")
            if s in owner:
                raise ValueError(f"scene {s} is in two runs: {owner[s]} and {d}")
            owner[s] = d
        checkpoints.update(_scene_checkpoints(res, scenes))
        rows.update(run_rows)
    digests: Dict[str, str] = {}
    # FPFH runs load no checkpoint: their rows depend on the settings compared above alone
    for s, (path, sha) in checkpoints.items() if uses_checkpoint(first["method"]) else ():
        if sha is None:
            raise ValueError(f"the run of scene {s} ({owner[s]}) records no checkpoint digest")
        name = Path(path).name if path else None
        if digests.setdefault(name, sha) != sha:
            raise ValueError(f"checkpoint {name} differs between runs (sha256 {digests[name][:12]} and {sha[:12]})")
    missing = [s for s in scenes_of_split if s not in owner]
    if missing and not allow_partial:
        raise ValueError(f"{len(missing)} of {len(scenes_of_split)} scenes of {split} are in no run: "
                         f"{', '.join(missing)}")
    used = [r for r in records if r.scene in owner]
    official = {(r.scene, r.i, r.j) for r in used}
    per_setting = {}
    for k in want["num_corr"]:
        per_setting[k] = rows_at(used, rows, method, tau, k, source=owner)
        extra = [key for key in rows if key[3:] == (method, tau, str(k)) and key[:3] not in official]
        if extra:
            e = sorted(extra)[0]
            raise ValueError(f"{len(extra)} rows at num_corr {k} are not official pairs of {split} "
                             f"(first: {e.scene} {e.i}-{e.j})")
    return SceneRuns(first, used, per_setting, owner, checkpoints, missing, want["identity"])


def merge_scene_runs(split: str, benchmark_root, run_dirs: Sequence, allow_partial: bool = False) -> dict:
    """results.json content over the scenes of ``run_dirs`` (:func:`load_scene_runs`, whose
    ValueErrors it raises), as one run of the official lists of ``<benchmark_root>/<split>`` would
    give it."""
    runs = load_scene_runs(split, benchmark_root, run_dirs, allow_partial)
    first, owner, checkpoints = runs.first, runs.owner, runs.checkpoints
    scenes = list(dict.fromkeys(r.scene for r in runs.records))
    merged = {k: first.get(k) for k in SAME_FIELDS}
    merged.update({
        "benchmark_root": str(benchmark_root),
        "merged_runs": {s: str(owner[s]) for s in scenes},
        "checkpoint_per_scene": {s: checkpoints[s][0] for s in scenes},
        "checkpoint_sha256": {Path(p).name: sha for p, sha in checkpoints.values() if p is not None},
        "scenes_missing": runs.missing,
        "n_pairs_all": len(runs.records),
        "per_num_corr": {k: summarise(v) for k, v in runs.rows.items()},
        "timing_s_per_pair": pair_timing(first["method"], runs.rows),
        "identity": {"settings": runs.identity},
    })
    return merged
