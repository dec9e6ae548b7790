"""Writing a SynthMatch split: scenes in parallel, into a temporary folder, swapped in at the end.

A split is generated scene by scene (each scene is an independent seeded stream, so the output does
not depend on the number of worker processes) into ``<root>/.synth-<split>-tmp-<pid>/``, which has
the final layout. Only when every scene is written are the split's earlier folders moved aside, the
new ones moved in (renames on one file system) and the earlier ones deleted; a failure before that
leaves the existing split untouched, and a failure during the swap moves everything back.
"""
from __future__ import annotations

import json
import logging
import os
import pickle
import re
import shutil
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path
from typing import Callable, Dict, List, Optional

import numpy as np

from rgm_scene.atomic import atomic_write
from rgm_scene.data.gt_files import write_gt_info, write_gt_log, write_gt_overlap
from rgm_scene.synthmatch.scene import (GENERATOR_VERSION, LOW_OVERLAP, SPLITS, ScenePairs, SynthParams,
                                        generate_scene)

BENCHMARKS = ("Synth3DMatch", "Synth3DLoMatch")
HIGH_OVERLAP = 0.30
DEFAULT_NUM_SCENES = {"train": 180, "val": 10, "test": 11}
# manifest.json's name for the generator: the module that wrote version 2.0 before the package
# moved to rgm_scene.synthmatch, kept so that the same generator writes the same bytes.
GENERATOR_ID = "rgm_scene.data.synthmatch"

_log = logging.getLogger(__name__)


def benchmark_of(overlap: float) -> Optional[str]:
    if overlap > HIGH_OVERLAP:
        return "Synth3DMatch"
    if overlap >= LOW_OVERLAP:
        return "Synth3DLoMatch"
    return None


def write_scene(root: Path, sp: ScenePairs, split: str) -> Dict[str, int]:
    """Write fragments (all splits) and benchmark files (test split); returns pair counts."""
    folder = root / sp.name
    folder.mkdir(parents=True, exist_ok=True)
    for k, f in enumerate(sp.fragments):
        np.save(folder / f"cloud_bin_{k}.npy", np.ascontiguousarray(f, dtype=np.float32))
    if split == "test":
        return write_benchmark_files(root, sp.name, len(sp.fragments), sp.pairs)
    counts = {b: 0 for b in BENCHMARKS}
    for _, _, ov, _, _ in sp.pairs:
        b = benchmark_of(ov)
        if b is not None:
            counts[b] += 1
    return counts


def write_benchmark_files(root: Path, scene: str, n_fragments: int, pairs) -> Dict[str, int]:
    """<root>/<benchmark>/<scene>/gt.log, gt.info and gt_overlap.log (every pair's overlap) for
    ``pairs`` (i, j, overlap, T (4, 4) mapping fragment j into i, gt.info (6, 6) or None outside
    the bands), each pair in the benchmark of its overlap; returns pairs per benchmark."""
    counts = {b: 0 for b in BENCHMARKS}
    overlaps = [(i, j, ov) for i, j, ov, _, _ in pairs]
    for b in BENCHMARKS:
        sel = [p for p in pairs if benchmark_of(p[2]) == b]
        if not sel:   # a gt.log must not be empty: the scene is left out of this benchmark
            continue
        d = root / b / scene
        write_gt_log(d / "gt.log", [(i, j, n_fragments, T) for i, j, _, T, _ in sel])
        write_gt_info(d / "gt.info", [(i, j, n_fragments, info) for i, j, _, _, info in sel])
        write_gt_overlap(d / "gt_overlap.log", overlaps)
        counts[b] = len(sel)
    return counts


def _make_scene(job) -> dict:
    """Worker: generate and write one scene into the temporary root; returns what the split's
    pair list and manifest need (small, picklable)."""
    tmp_root, seed, split, index, params = job
    t0 = time.perf_counter()
    sp = generate_scene(seed, split, index, params)
    counts = write_scene(Path(tmp_root), sp, split)
    # Plain lists cross the process boundary; the arrays are rebuilt in the parent, so the pair
    # list pickles to the same bytes whatever the worker count (unpickled arrays carry their own
    # dtype objects, which the pickler would memoise differently).
    rows = [(sp.name, i, j, T.tolist(), float(ov)) for i, j, ov, T, _ in sp.pairs if ov >= LOW_OVERLAP]
    return {"name": sp.name, "counts": counts, "points": [len(f) for f in sp.fragments], "rows": rows,
            "objects": sp.stats["objects"], "kinds": sp.stats["kinds"], "seconds": time.perf_counter() - t0}


def split_paths(root: Path, split: str) -> List[Path]:
    """Everything of ``split`` under ``root``: synth-<split>-NNN folders (fragments and, for the test
    split, each benchmark's) and the split's pair list."""
    pattern = re.compile(rf"synth-{re.escape(split)}-\d{{3}}")
    out = []
    for parent in [root] + [root / b for b in BENCHMARKS]:
        if parent.is_dir():
            out += [d for d in sorted(parent.iterdir()) if d.is_dir() and pattern.fullmatch(d.name)]
    if (root / f"{split}.pkl").exists():
        out.append(root / f"{split}.pkl")
    return out


def check_replaceable(root: Path, split: str) -> None:
    """Raise PermissionError naming the first folder of the existing split that this process could
    not replace (checked before any work, so nothing is generated only to fail at the swap)."""
    for p in split_paths(root, split):
        dirs = [p.parent] + ([p] + [Path(d) for d, _, _ in os.walk(p)] if p.is_dir() else [])
        for d in dirs:
            if not os.access(d, os.W_OK | os.X_OK):
                raise PermissionError(f"cannot replace the existing {split} split: {d} is not writable")
    if root.exists() and not os.access(root, os.W_OK | os.X_OK):
        raise PermissionError(f"{root} is not writable")


def _swap_in(root: Path, tmp: Path, split: str) -> Optional[Path]:
    """Move the split's old files into a trash folder and the new ones from ``tmp`` into place;
    on any failure undo every move and re-raise. Returns the trash folder (to delete)."""
    trash = root / f".synth-{split}-old-{os.getpid()}"
    moves = []   # (from, to), in the order done
    try:
        trash.mkdir()
        for k, p in enumerate(split_paths(root, split)):
            dst = trash / f"{k:04d}-{p.parent.name if p.parent != root else ''}-{p.name}"
            os.rename(p, dst)
            moves.append((p, dst))
        for p in split_paths(tmp, split):
            dst = root / p.relative_to(tmp)
            dst.parent.mkdir(parents=True, exist_ok=True)
            os.rename(p, dst)
            moves.append((p, dst))
    except BaseException:
        for src, dst in reversed(moves):
            os.rename(dst, src)
        shutil.rmtree(trash, ignore_errors=True)
        raise
    return trash


def _write_manifest(root: Path, split: str, entry: dict) -> None:
    path = root / "manifest.json"
    manifest = {}
    if path.is_file():
        try:
            manifest = json.loads(path.read_text())
        except json.JSONDecodeError:
            manifest = {}   # validated before generation; a file broken since is replaced
    if manifest.get("version") != GENERATOR_VERSION:
        manifest = {}
    manifest.update({"generator": GENERATOR_ID, "version": GENERATOR_VERSION})
    manifest.setdefault("splits", {})[split] = entry
    with atomic_write(path, "w") as fh:
        fh.write(json.dumps(manifest, indent=2, sort_keys=True) + "\n")


def generate_split(root, split: str, num_scenes: Optional[int] = None, seed: int = 0,
                   params: Optional[SynthParams] = None, workers: int = 1, verbose: bool = False,
                   log: Callable[[str], None] = _log.info) -> dict:
    """Generate ``num_scenes`` scenes of ``split`` under ``root`` with ``workers`` processes and
    update manifest.json; the earlier files of this split are replaced only once all is written.

    Returns the manifest entry of the split: seed, scenes, params, counts (fragments, points per
    fragment, pairs per benchmark / pair list). With ``verbose``, per-scene seconds go to ``log``
    (default: this module's logger, INFO; not the manifest, which is byte-identical for a seed).
    An earlier copy that cannot be deleted is a logged warning, whatever ``log`` is."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    params = params or SynthParams()
    params.validate()
    num_scenes = DEFAULT_NUM_SCENES[split] if num_scenes is None else int(num_scenes)
    if num_scenes < 1:
        raise ValueError(f"num_scenes must be >= 1, got {num_scenes}")
    if int(seed) < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    if int(workers) < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    root = Path(root)
    if root.exists() and not root.is_dir():
        raise NotADirectoryError(f"{root} exists and is not a folder")
    manifest = root / "manifest.json"
    if manifest.is_file():
        try:
            json.loads(manifest.read_text())
        except json.JSONDecodeError as e:
            raise ValueError(f"{manifest}: not valid JSON ({e}); delete it to regenerate") from None
    check_replaceable(root, split)
    root.mkdir(parents=True, exist_ok=True)
    tmp = root / f".synth-{split}-tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    try:
        jobs = [(str(tmp), int(seed), split, idx, params) for idx in range(num_scenes)]
        results = []
        t0 = time.perf_counter()
        if workers == 1:
            it = map(_make_scene, jobs)
            pool = None
        else:
            # spawn: a fresh interpreter per worker, so no Open3D / OpenMP state is inherited
            pool = ProcessPoolExecutor(max_workers=min(workers, num_scenes), mp_context=get_context("spawn"))
            it = pool.map(_make_scene, jobs)
        try:
            for r in it:   # in scene order whatever the worker count
                results.append(r)
                if verbose:
                    log(f"{r['name']}: {len(r['points'])} fragments, points {min(r['points'])}-{max(r['points'])}, "
                        f"{r['objects']} objects, pairs {r['counts']}, {r['seconds']:.1f} s")
        finally:
            if pool is not None:
                pool.shutdown(cancel_futures=True)
        elapsed = time.perf_counter() - t0
        pkl = {"src": [], "tgt": [], "rot": [], "trans": [], "overlap": []}
        for r in results:
            for name, i, j, T, ov in r["rows"]:
                T = np.array(T, dtype=np.float64)
                pkl["src"].append(f"{name}/cloud_bin_{j}.npy")
                pkl["tgt"].append(f"{name}/cloud_bin_{i}.npy")
                pkl["rot"].append(T[:3, :3].copy())
                pkl["trans"].append(T[:3, 3:4].copy())
                pkl["overlap"].append(ov)
        if split != "test":
            with open(tmp / f"{split}.pkl", "wb") as fh:
                pickle.dump(pkl, fh, protocol=4)
        counts = {b: sum(r["counts"][b] for r in results) for b in BENCHMARKS}
        pts = np.array([n for r in results for n in r["points"]])
        kinds = sorted(set(k for r in results for k in r["kinds"]))
        entry = {
            "seed": int(seed),
            "num_scenes": num_scenes,
            "scenes": [r["name"] for r in results],
            "params": params.to_dict(),
            "fusion": "Open3D VoxelBlockGrid TSDF in the first camera's frame; band voxels |tsdf| < tsdf_band "
                      "inside the fragment box, voxelised (barycentres) at voxel_size",
            "counts": {"fragments": int(len(pts)),
                       "points_per_fragment": {"min": int(pts.min()), "median": float(np.median(pts)),
                                               "max": int(pts.max())},
                       "objects": int(sum(r["objects"] for r in results)), "object_kinds": kinds,
                       "pairs": {**counts, "pair_list_overlap_ge_0.10": len(pkl["src"])}},
        }
        trash = _swap_in(root, tmp, split)
        _write_manifest(root, split, entry)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    try:
        shutil.rmtree(trash)
    except OSError as exc:
        _log.warning(f"the new {split} split is in place, but its earlier copy could not be deleted "
                     f"({exc}); it is kept in {trash}")
    if verbose:
        log(f"[{split}] {num_scenes} scenes in {elapsed:.1f} s with {workers} worker(s): "
            f"{elapsed / num_scenes:.1f} s per scene")
    return entry
