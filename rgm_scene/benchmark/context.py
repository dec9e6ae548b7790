"""What both stages of a benchmark run share: the run (:class:`BenchmarkRun`, its records and
settings), each pair's seed, data digest and fragments, and the rows already in ``pairs.jsonl``."""
from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Dict, List, Optional

import numpy as np

from rgm_scene.config import Config
from rgm_scene.data.threedmatch import PairRecord, every_nth, fragment_path, load_benchmark, load_fragment
from rgm_scene.fragment_cache import DEFAULT_MB
from rgm_scene.geometry import apply_transform
from rgm_scene.protocol import SPLITS, method_estimator, split_method
from rgm_scene.report import PairRow, RowKey

_log = logging.getLogger("rgm_scene.benchmark")


@dataclass
class BenchmarkStats:
    """What a run did, for audits and tests (e.g. that a rerun made no network call)."""
    network_calls: int = 0
    pairs_inferred: int = 0
    pairs_from_cache: int = 0
    pairs_registered: int = 0
    rows_from_jsonl: int = 0
    backbone_from_cache: int = 0   # pass-1 clouds whose superpoints came from the fragment cache
    fpfh_from_cache: int = 0       # clouds whose FPFH features came from the fragment cache


@dataclass
class BenchmarkRun:
    """Everything a method's row function needs. ``cfg`` is the effective config (for RGM: the
    checkpoint's architecture with the caller's matching and data sections)."""
    records: List[PairRecord]
    fragments_root: Path
    out_dir: Path
    cfg: Config
    stats: BenchmarkStats
    progress: bool = True
    log: Callable[[str], None] = _log.info
    identity: dict = dataclasses.field(default_factory=dict)   # what every row depends on but its data
    export_corr: bool = False   # write each row's correspondences (export_correspondences)
    benchmark_root: Optional[Path] = None  # where the records' gt.log / gt.info were read
    method: str = "rgm"         # a protocol label (rgm, rgm-sc2+icp, ...): the rows' method, the results' folder
    # --rotate: {(scene, i, j): (4, 4) motion of the target fragment} (rgm_scene.rotation); {}: none
    fragment_cache_mb: float = DEFAULT_MB   # per-process LRU of voxelised fragments (0: off)
    motions: Dict[tuple, np.ndarray] = dataclasses.field(default_factory=dict)

    def load_pair(self, rec: PairRecord):
        """(src, tgt) raw fragments (N, 3) float32 metres: src = fragment j, tgt = fragment i
        (turned by its --rotate motion)."""
        return load_pair(self.fragments_root, rec, self.motions)

    @property
    def refine(self) -> str:
        return split_method(self.method)[1]

    @property
    def estimator(self) -> str:
        return method_estimator(self.method)

    @property
    def results_dir(self) -> Path:
        return results_dir(self.out_dir, self.method)

    def row_identity(self, rec: PairRecord) -> str:
        """Digest of the run's identity and the pair's data: a row with another digest is stale."""
        text = json.dumps(self.identity, sort_keys=True) + pair_data_identity(self, rec)
        return hashlib.sha256(text.encode()).hexdigest()[:20]


def results_dir(out_dir, method: str) -> Path:
    """Where a method's results.*, est_traj/ and correspondences/ go: the out folder for the paper's
    methods, ``<out>/<method>`` for a refined one or one with another estimator."""
    paper = split_method(method)[1] == "none" and method_estimator(method) == "ransac"
    return Path(out_dir) if paper else Path(out_dir) / method


def benchmark_records(split: str, benchmark_root, every: int = 1) -> List[PairRecord]:
    """The pairs of ``<benchmark_root>/<split>/<scene>/gt.log, gt.info``; with ``every`` N, every Nth
    pair of each scene (:func:`every_nth`)."""
    if split not in SPLITS:
        raise ValueError(f"unknown split '{split}' (choose from {', '.join(SPLITS)})")
    root = Path(benchmark_root)
    if not root.is_dir():
        raise FileNotFoundError(f"data root not found: {root}")
    if not (root / split).is_dir():
        raise FileNotFoundError(f"split folder not found: {root / split} (expected "
                                f"<benchmark-root>/{split}/<scene>/gt.log)")
    return every_nth(load_benchmark(root, split), every)


def pair_seed(rec: PairRecord) -> int:
    digest = hashlib.sha256(f"{rec.scene}/{rec.i}/{rec.j}".encode()).digest()
    return int.from_bytes(digest[:4], "little") & 0x7FFFFFFF  # Open3D takes a signed 32-bit seed


def pair_data_identity(run: BenchmarkRun, rec: PairRecord, ground_truth: bool = True) -> str:
    """Digest of a pair's fragment files (name, size, modification time) and, unless told otherwise,
    of its ground truth (gt.log transform, gt.info matrix), which the network output does not use."""
    h = hashlib.sha256(json.dumps([rec.scene, rec.i, rec.j]).encode())
    if ground_truth:
        h.update(np.ascontiguousarray(rec.transform, dtype=np.float64).tobytes())
        h.update(b"-" if rec.information is None else np.ascontiguousarray(rec.information, np.float64).tobytes())
    for k in (rec.j, rec.i):
        p = fragment_path(run.fragments_root, rec.scene, k)
        st = p.stat()
        h.update(f"{p.name}:{st.st_size}:{st.st_mtime_ns}".encode())
    motion = run.motions.get((rec.scene, rec.i, rec.j))
    if motion is not None:  # the network sees the turned target: its cache is another pair's
        h.update(b"rotate" + np.ascontiguousarray(motion, np.float64).tobytes())
    return h.hexdigest()[:20]


def load_target(fragments_root, rec: PairRecord, motions: Optional[dict] = None):
    """The raw target fragment i (N, 3) float32 metres, turned by ``motions[(scene, i, j)]`` (4, 4)
    when there is one (--rotate)."""
    tgt = load_fragment(fragment_path(fragments_root, rec.scene, rec.i))
    motion = (motions or {}).get((rec.scene, rec.i, rec.j))
    return tgt if motion is None else apply_transform(tgt, motion)


def load_pair(fragments_root, rec: PairRecord, motions: Optional[dict] = None):
    """(src, tgt) raw fragments (N, 3) float32 metres: src = fragment j, tgt = fragment i, turned by
    ``motions[(scene, i, j)]`` (4, 4) when there is one (--rotate)."""
    return load_fragment(fragment_path(fragments_root, rec.scene, rec.j)), load_target(fragments_root, rec, motions)


def read_rows(path: Path) -> Dict[RowKey, PairRow]:
    """The rows of a pairs.jsonl; a line cut by a kill is skipped (its pair is recomputed)."""
    rows = {}
    if path.is_file():
        for line in path.read_text().splitlines():
            if line.strip():
                try:
                    row = PairRow.from_json(line)
                except ValueError:
                    continue
                rows[row.key] = row
    return rows


def rows_at(records: List[PairRecord], rows: Dict[RowKey, PairRow], method: str, tau: Optional[float],
            num_corr, source: Optional[Dict[str, object]] = None) -> List[PairRow]:
    """Each record's row at one ``num_corr`` setting, in record order. ValueError naming how many
    records have no row and the first of them (with ``source[scene]``, where its rows came from)."""
    keys = [RowKey(r.scene, r.i, r.j, method, tau, str(num_corr)) for r in records]
    absent = [key for key in keys if key not in rows]
    if absent:
        a = absent[0]
        where = f" in {source[a.scene]}" if source and a.scene in source else ""
        raise ValueError(f"{len(absent)} official pairs have no row at num_corr {num_corr} "
                         f"(first: {a.scene} {a.i}-{a.j}{where})")
    return [rows[key] for key in keys]


def progress_bar(items, desc: str, run: BenchmarkRun):
    from tqdm import tqdm
    return tqdm(items, desc=desc, disable=not run.progress, leave=False)

