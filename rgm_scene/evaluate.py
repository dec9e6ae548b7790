"""The benchmark of one split: records -> rows (one function per method) -> summary -> files.

RGM rows come in two stages. Stage 1 runs the network (``pipeline.infer``, with the test-time
iterations) and caches each pair's :class:`~rgm_scene.pipeline.PairOutput` in
``<out>/cache/<scene>/<i>_<j>.npz`` (entries below CACHE_FLOOR stored as 0). Stage 2 (Soft2Hard,
top-k, RANSAC, metrics) reads only the cache, so another tau or top-k reruns in seconds. Every row
is appended to ``pairs.jsonl`` as it is made, so an interrupted run resumes where it stopped. The
tau and top-k of stage 2 act on the kept pass's matrix (the test-time guard, ``pipeline.infer``,
chooses which pass is cached); the pre-alignment and the guard always use the config's tau.

A refined method (``rgm+icp``, ``fpfh+icp``: point-to-plane ICP from each RANSAC estimate, beyond
the paper) shares the out folder's cache and pairs.jsonl (its rows carry its own label) and writes
its results.*, est_traj/ and correspondences/ under ``<out>/<method>/``, so a refined figure never
overwrites or mixes with the paper protocol's.
"""
from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import logging
import os
import shutil
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence

import numpy as np

from rgm_scene import runtime
from rgm_scene.confidence import evidence
from rgm_scene.config import ESTIMATORS, Config, check_voxel_tie
from rgm_scene.data.threedmatch import PairRecord, fragment_path, load_benchmark, load_fragment
from rgm_scene.geometry import apply_transform, voxelize
from rgm_scene.outputs import output_lock
from rgm_scene.fragment_cache import DEFAULT_MB, FragmentCache, SuperpointCache
from rgm_scene.pipeline import PairOutput, estimate, infer, match
from rgm_scene.protocol import SPLITS, method_estimator, method_label, split_method
from rgm_scene.refine import refine_transform
from rgm_scene.rotation import check_rotate_seed, rotated_records, target_motions, write_rotated_benchmark
from rgm_scene.report import (SUMMARY_VERSION, PairRow, RowKey, score_pair, summarise, timing_summary,
                              write_est_logs, write_outputs)


CACHE_FORMAT = 3      # PairOutput.to_npz's layout (3: guarded passes, pass_kept); an older cache is stale
RESULTS_VERSION = 3   # bump with any code change that alters a per-pair number: old rows become stale
# (results.json's summary layout has its own report.SUMMARY_VERSION: summaries are never reused)
REFINE_KEYS = ("refine", "icp_distance_voxels", "icp_max_iteration")   # matching keys only a refined method uses
ESTIMATOR_KEYS = ("estimator", "sc2")   # matching keys only the final estimate of an sc2 method uses

_log = logging.getLogger(__name__)


@dataclass
class BenchmarkStats:
    """What a run did, for audits and tests (e.g. that a rerun made no network call)."""
    network_calls: int = 0
    pairs_inferred: int = 0
    pairs_from_cache: int = 0
    pairs_registered: int = 0
    rows_from_jsonl: int = 0
    backbone_from_cache: int = 0   # pass-1 clouds whose superpoints came from the fragment cache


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


def benchmark_records(split: str, benchmark_root) -> List[PairRecord]:
    """The pairs of ``<benchmark_root>/<split>/<scene>/gt.log, gt.info``."""
    if split not in SPLITS:
        raise ValueError(f"unknown split '{split}' (choose from {', '.join(SPLITS)})")
    root = Path(benchmark_root)
    if not root.is_dir():
        raise FileNotFoundError(f"data root not found: {root}")
    if not (root / split).is_dir():
        raise FileNotFoundError(f"split folder not found: {root / split} (expected "
                                f"<benchmark-root>/{split}/<scene>/gt.log)")
    return load_benchmark(root, split)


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


def load_pair(fragments_root, rec: PairRecord, motions: Optional[dict] = None):
    """(src, tgt) raw fragments (N, 3) float32 metres: src = fragment j, tgt = fragment i, turned by
    ``motions[(scene, i, j)]`` (4, 4) when there is one (--rotate)."""
    src, tgt = (load_fragment(fragment_path(fragments_root, rec.scene, k)) for k in (rec.j, rec.i))
    motion = (motions or {}).get((rec.scene, rec.i, rec.j))
    if motion is not None:
        tgt = apply_transform(tgt, motion)
    return src, tgt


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


def _progress(items, desc: str, run: BenchmarkRun):
    from tqdm import tqdm
    return tqdm(items, desc=desc, disable=not run.progress, leave=False)


# ---------------------------------------------------------------------------------------------
# RGM: inference into the cache, then registration from it
# ---------------------------------------------------------------------------------------------

def cache_path(out_dir: Path, rec: PairRecord) -> Path:
    return Path(out_dir) / "cache" / rec.scene / f"{rec.i}_{rec.j}.npz"


class InferenceItems:
    """Stage 1's input, one item per record to infer (a map-style dataset for a DataLoader):
    the pair voxelised and its pass-1 batch, the pyramid built on CPU with the config's neighbour
    backend, so that an item is the same in whichever process it is built."""

    def __init__(self, records: Sequence[PairRecord], fragments_root: Path, cfg: Config,
                 motions: Optional[dict] = None, fragment_cache_mb: float = DEFAULT_MB):
        self.records, self.fragments_root, self.cfg = list(records), Path(fragments_root), cfg
        self.motions = dict(motions or {})
        self.fragments = FragmentCache(fragment_cache_mb)   # a fragment recurs in ~8 pairs

    def __len__(self) -> int:
        return len(self.records)

    def __getitem__(self, k: int) -> dict:
        """{"index": k, "src", "tgt": (N, 3) float32 metres voxelised (src = fragment j), "keys":
        (src_key, tgt_key) their FragmentCache keys (None: not cached, the cache is off or the
        target turned), "batch": their PairBatch on CPU, only with the cache off (with it on, the
        network's process builds the pyramid of a fragment whose superpoints it has not cached),
        "t_data": seconds to load, voxelise (and collate) them}."""
        from rgm_scene.network import collate_pairs  # the network imports the whole model stack

        rec = self.records[k]
        t0 = time.perf_counter()
        voxel = self.cfg.data.voxel_size
        src_key, src = self.fragments.voxelized_with_key(fragment_path(self.fragments_root, rec.scene, rec.j), voxel)
        motion = self.motions.get((rec.scene, rec.i, rec.j))
        if motion is not None:   # --rotate turns the raw target before it is voxelised: no cache
            tgt_key, tgt = None, voxelize(apply_transform(load_fragment(fragment_path(self.fragments_root, rec.scene, rec.i)),
                                                         motion), voxel)
        else:
            tgt_key, tgt = self.fragments.voxelized_with_key(fragment_path(self.fragments_root, rec.scene, rec.i), voxel)
        item = {"index": k, "src": src, "tgt": tgt, "keys": (src_key, tgt_key)}
        if self.fragments.lru.max_bytes == 0:
            item["batch"] = collate_pairs([{"src": src, "tgt": tgt}], self.cfg, "cpu")
        item["t_data"] = time.perf_counter() - t0
        return item


def _as_is(item):
    """The loader's collate for InferenceItems (batch_size None): the item unchanged (the default
    would turn its numpy arrays into tensors)."""
    return item


def run_inference(run: BenchmarkRun, model, device, rank: int = 0, world: int = 1,
                  stale: Optional[Dict[tuple, str]] = None) -> None:
    """Stage 1 for this rank's share of the records (every world-th), skipping cached pairs.
    ``stale``: :func:`stale_records`' answer if the caller has it (each cache file is read once).

    run.cfg.train.num_workers spawned DataLoader workers load, voxelise and collate the pairs
    (pass 1's pyramid) beside the network, in order; with 0 the same code runs in this process.
    Either way the batch is built on CPU, so the cache does not depend on the worker count; the
    later test-time passes build their pyramids on ``device`` (pipeline.infer)."""
    from torch.utils.data import DataLoader

    stale = stale_records(run) if stale is None else stale
    mine = run.records[rank::world]
    todo = [rec for rec in mine if (rec.scene, rec.i, rec.j) in stale]
    run.stats.pairs_from_cache += len(mine) - len(todo)
    loader = DataLoader(InferenceItems(todo, run.fragments_root, run.cfg, run.motions, run.fragment_cache_mb),
                        batch_size=None, collate_fn=_as_is,
                        **runtime.loader_options(run.cfg.train.num_workers))
    # a fragment's pass-1 superpoints, reused by its later pairs (fragment_cache; off with it)
    superpoints = SuperpointCache(run.fragment_cache_mb) if run.fragment_cache_mb else None
    for item in _progress(loader, "inference", run):
        rec = todo[item["index"]]
        pair = infer(model, item["src"], item["tgt"], run.cfg, device, seed=pair_seed(rec), batch=item.get("batch"),
                     superpoints=superpoints, keys=item["keys"])
        pair.to_npz(cache_path(run.out_dir, rec), {
            "t_data": item["t_data"], "n_src_points": int(len(item["src"])), "n_tgt_points": int(len(item["tgt"])),
            "data_identity": stale[(rec.scene, rec.i, rec.j)]})
        run.stats.network_calls += pair.passes
        run.stats.pairs_inferred += 1
    if superpoints is not None:
        run.stats.backbone_from_cache += superpoints.lru.hits


def _cached_data_identity(path: Path) -> Optional[str]:
    """The data digest a cached pair was made from (None for a cut file: it is recomputed)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            return json.loads(str(z["meta"])).get("data_identity")
    except Exception:
        return None


def stale_records(run: BenchmarkRun) -> Dict[tuple, str]:
    """{(scene, i, j): data digest} of the records whose cache file is missing, cut or made from
    other fragment files; every cache file is opened once."""
    stale = {}
    for r in run.records:
        data_id = pair_data_identity(run, r, ground_truth=False)
        if _cached_data_identity(cache_path(run.out_dir, r)) != data_id:  # None for a missing file
            stale[(r.scene, r.i, r.j)] = data_id
    return stale


def register_from_cache(run: BenchmarkRun, tau: float, num_corr: Sequence[int],
                        device=None) -> Dict[RowKey, PairRow]:
    """Stage 2: one row per record and top-k setting, from the cache (for a refined method, ICP
    also reads the fragments, voxelised as stage 1 did); the torch RANSAC scores on ``device``
    (the model's; None: CPU)."""
    jsonl = run.out_dir / "pairs.jsonl"
    done = read_rows(jsonl)
    m = run.cfg.matching
    with open(jsonl, "a") as fh:
        for rec in _progress(run.records, f"registration {run.method} tau={tau}", run):
            ident = run.row_identity(rec)
            keys = [RowKey(rec.scene, rec.i, rec.j, run.method, tau, str(k)) for k in num_corr]
            fresh = {k for k in keys if k in done and done[k].identity == ident
                     and (not run.export_corr or export_path(run.results_dir, rec, k.num_corr).is_file())}
            run.stats.rows_from_jsonl += len(fresh)
            if len(fresh) == len(keys):
                continue
            pair, meta = PairOutput.from_npz(cache_path(run.out_dir, rec))
            # the voxelised clouds: ICP's input and the fitness of the row's evidence
            clouds = [voxelize(p, run.cfg.data.voxel_size) for p in run.load_pair(rec)]
            t0 = time.perf_counter()
            ranked = match(pair, m, tau=tau)
            t_s2h = time.perf_counter() - t0
            by_count = {}  # a top-k that keeps every match repeats a smaller k's input exactly
            for k, key in zip(num_corr, keys):
                if key in fresh:
                    continue
                corr = ranked.top(k)
                if len(corr) not in by_count:
                    t1 = time.perf_counter()
                    if run.estimator == "ransac" and pair.estimate is not None \
                            and pair.estimate.reusable_for(corr, pair_seed(rec), device):
                        T = pair.estimate.transform   # the kept pass's guard ran this RANSAC on this input
                    else:
                        T = estimate(corr, m, pair_seed(rec), device=device, estimator=run.estimator)
                    t2 = time.perf_counter()
                    if run.refine != "none":
                        T = refine_transform(run.refine, *clouds, T, m, run.cfg.data.voxel_size)
                    by_count[len(corr)] = (T, t2 - t1, time.perf_counter() - t2)
                T, t_ransac, t_refine = by_count[len(corr)]
                seconds = {"data": meta["t_data"], "network": pair.t_network, "prealign": pair.t_prealign,
                           "soft2hard": t_s2h, run.estimator: t_ransac}
                if run.refine != "none":
                    seconds[run.refine] = t_refine
                row = score_pair(rec, run.method, tau, k, T, corr.src, corr.tgt, seconds,
                                 pass_kept=pair.pass_kept,
                                 evidence=evidence(T, corr.src, corr.tgt, *clouds, m.ransac_distance))
                row.identity = ident
                if run.export_corr:
                    export_correspondences(run.results_dir, rec, str(k), corr.src, corr.tgt, corr.scores, T)
                fh.write(row.to_json() + "\n")
                fh.flush()
                done[key] = row
                run.stats.pairs_registered += 1
    return done


def export_path(out_dir: Path, rec: PairRecord, label: str) -> Path:
    return out_dir / "correspondences" / label / rec.scene / f"{rec.i}_{rec.j}.npz"


def export_correspondences(out_dir: Path, rec: PairRecord, label: str, src, tgt, scores, T) -> None:
    """``<out>/correspondences/<label>/<scene>/<i>_<j>.npz`` for correspondence-based back ends
    (PointDSC, SC2-PCR, MAC): src / tgt (K, 3) float32 metres (src = fragment j, tgt = fragment i),
    scores (K,), transform (4, 4) src -> tgt (NaN when the estimate failed)."""
    path = export_path(out_dir, rec, label)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, src=np.asarray(src, np.float32), tgt=np.asarray(tgt, np.float32),
             scores=np.asarray(scores, np.float64), transform=np.full((4, 4), np.nan) if T is None else T)


def cache_identity(checkpoint_sha256: str, cfg: Config, rotate: Optional[int] = None) -> dict:
    """Everything the cached network outputs depend on besides the data: with test-time iterations
    the pre-alignment's Soft2Hard and RANSAC settings too; the --rotate seed when there is one
    (absent otherwise, so the caches of unrotated runs made before --rotate existed stay valid)."""
    m = cfg.matching
    ident = {"cache_format": CACHE_FORMAT, "results_version": RESULTS_VERSION,
             "checkpoint_sha256": checkpoint_sha256, "test_time_iterations": m.test_time_iterations,
             "voxel_size": cfg.data.voxel_size}
    if rotate is not None:
        ident["rotate"] = int(rotate)
    if m.test_time_iterations > 1:
        # the refinement acts after the cache, so rgm and rgm+icp share one
        # the pre-alignment always uses RANSAC, so ransac and sc2 share one too
        pre = {k: v for k, v in _matching_identity(m).items()
               if k not in ("num_corr", "test_time_iterations") + REFINE_KEYS + ESTIMATOR_KEYS}
        ident["pre_alignment"] = pre
    return ident


def _matching_identity(m) -> dict:
    """The matching section as identities record it: ransac_confidence only when adaptive (below
    1), so caches and rows made before the key existed, which scored every hypothesis, stay valid."""
    d = dataclasses.asdict(m)
    if d.get("ransac_confidence") == 1.0:
        del d["ransac_confidence"]
    return d


def run_identity(method: str, cfg: Config, checkpoint_sha256: Optional[str], rotate: Optional[int] = None) -> dict:
    """Everything a row depends on besides its pair's data and its key (tau, top-k); the ICP
    settings only for a refined method and the SC2 settings only for an sc2 one, so changing them
    never redoes the paper's rows (whose identity is what it was before either existed); the
    --rotate seed only for a rotated run (as in cache_identity)."""
    base, refine = split_method(method)
    estimator = method_estimator(method)
    m = _matching_identity(cfg.matching)
    if base == "rgm":
        matching = {k: v for k, v in m.items() if k != "num_corr" and k not in REFINE_KEYS + ESTIMATOR_KEYS}
        ident = {"results_version": RESULTS_VERSION, "method": method, "checkpoint_sha256": checkpoint_sha256,
                 "voxel_size": cfg.data.voxel_size, "matching": matching}
    else:
        ident = {"results_version": RESULTS_VERSION, "method": method, "voxel_size": cfg.data.voxel_size,
                 "ransac_max_iteration": cfg.matching.ransac_max_iteration}
    if refine != "none":
        # in metres, as rows written while the config held metres recorded them (they stay valid)
        ident["refine"] = {"refine": m["refine"], "icp_distances": cfg.icp_distances(),
                           "icp_max_iteration": m["icp_max_iteration"]}
    if estimator != "ransac":
        ident["estimator"] = {k: m[k] for k in ESTIMATOR_KEYS}
    if rotate is not None:
        ident["rotate"] = int(rotate)
    return ident


def _write_json_atomic(path: Path, data) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    with os.fdopen(fd, "w") as fh:
        json.dump(data, fh, indent=2)
    os.replace(tmp, path)


def check_cache_identity(out_dir: Path, ident: dict, replace_stale: bool = False, log=_log.info) -> None:
    """A cache made with another checkpoint or network setting must not be mixed in: an error, or
    with ``replace_stale`` the stale cache and the per-pair results derived from it are removed."""
    path = out_dir / "cache" / "identity.json"
    if path.is_file():
        old = json.loads(path.read_text())
        if old != ident:
            diff = [k for k in ident if old.get(k) != ident[k]]
            if not replace_stale:
                raise ValueError(f"{out_dir} holds a cache made with a different {', '.join(diff)}; "
                                 f"use another --out folder, delete {out_dir / 'cache'} and "
                                 f"{out_dir / 'pairs.jsonl'}, or pass --replace-stale-cache")
            log(f"{out_dir}: removing the cache and per-pair results of a different {', '.join(diff)}")
            # ignore_errors: under torchrun every rank gets here
            shutil.rmtree(out_dir / "cache", ignore_errors=True)
            (out_dir / "pairs.jsonl").unlink(missing_ok=True)
    if not path.is_file():
        _write_json_atomic(path, ident)


# ---------------------------------------------------------------------------------------------
# Row functions: (run, tau, num_corr) -> the rows of every record, one list per top-k label
# ---------------------------------------------------------------------------------------------

def rgm_rows(run: BenchmarkRun, tau: float, num_corr: Sequence[int], model, device,
             rank: int = 0, world: int = 1) -> Optional[Dict[str, List[PairRow]]]:
    """RGM rows (run.method: rgm or rgm+icp) per top-k; None on ranks other than 0 (they only
    share the inference)."""
    t0 = time.perf_counter()
    stale = stale_records(run)
    if stale:
        run_inference(run, model, device, rank, world, stale)
    else:
        run.stats.pairs_from_cache += len(run.records)
    runtime.finish_distributed()  # every rank's share is cached; registration runs on rank 0 alone
    if rank != 0:
        return None
    run.log(f"inference: {run.stats.pairs_inferred} pairs run, {run.stats.pairs_from_cache} from cache "
            f"({time.perf_counter() - t0:.1f} s)")
    rows = register_from_cache(run, tau, num_corr, device)
    return {str(k): [rows[RowKey(r.scene, r.i, r.j, run.method, tau, str(k))] for r in run.records]
            for k in num_corr}


def fpfh_rows(run: BenchmarkRun) -> Dict[str, List[PairRow]]:
    """FPFH + RANSAC rows (run.method: fpfh or fpfh+icp; with -sc2, SC2-PCR instead of RANSAC; one
    setting, label 'all': every mutual match). ICP refines on the clouds FPFH voxelised."""
    from rgm_scene.fpfh import register_fpfh

    jsonl = run.out_dir / "pairs.jsonl"
    done = read_rows(jsonl)
    voxel = run.cfg.data.voxel_size
    sc2_params = run.cfg.matching.sc2_params() if run.estimator == "sc2" else None
    with open(jsonl, "a") as fh:
        for rec in _progress(run.records, run.method, run):
            key = RowKey(rec.scene, rec.i, rec.j, run.method, None, "all")
            ident = run.row_identity(rec)
            if key in done and done[key].identity == ident and (
                    not run.export_corr or export_path(run.results_dir, rec, "all").is_file()):
                run.stats.rows_from_jsonl += 1
                continue
            t0 = time.perf_counter()
            src, tgt = run.load_pair(rec)
            t_data = time.perf_counter() - t0
            res = register_fpfh(src, tgt, voxel_size=voxel, seed=pair_seed(rec),
                                max_iteration=run.cfg.matching.ransac_max_iteration,
                                estimator=run.estimator, sc2_params=sc2_params)
            T, seconds = res["transform"], {"data": t_data, f"fpfh_{run.estimator}": res["seconds"]}
            if run.refine != "none":
                t1 = time.perf_counter()
                T = refine_transform(run.refine, res["src_down"], res["tgt_down"], T, run.cfg.matching, voxel)
                seconds[run.refine] = time.perf_counter() - t1
            row = score_pair(rec, run.method, None, "all", T, res["src_corr"], res["tgt_corr"], seconds,
                             evidence=evidence(T, res["src_corr"], res["tgt_corr"], res["src_down"],
                                               res["tgt_down"], run.cfg.matching.ransac_distance))
            row.identity = ident
            if run.export_corr:  # mutual feature matches carry no score: all 1
                export_correspondences(run.results_dir, rec, "all", res["src_corr"], res["tgt_corr"],
                                       np.ones(len(res["src_corr"])), T)
            fh.write(row.to_json() + "\n")
            fh.flush()
            done[key] = row
            run.stats.pairs_registered += 1
    return {"all": [done[RowKey(r.scene, r.i, r.j, run.method, None, "all")] for r in run.records]}


def with_settings_of(base: Config, override: Optional[Config]) -> Config:
    """``base`` (a checkpoint's config: its architecture) with the matching and data sections of
    ``override`` (the caller's RANSAC, tau and voxel settings) and its run-time settings that leave
    the outputs as they are (backbone.neighbor_backend, train.num_workers); a new object, neither
    is changed."""
    if override is None:
        return base
    check_voxel_tie(override.data.voxel_size, base.backbone.first_subsampling_dl,
                    " (data.voxel_size from the given config, backbone.first_subsampling_dl from the checkpoint)")
    return dataclasses.replace(
        base, matching=override.matching, data=override.data,
        backbone=dataclasses.replace(base.backbone, neighbor_backend=override.backbone.neighbor_backend),
        train=dataclasses.replace(base.train, num_workers=override.train.num_workers))


def with_num_workers(cfg: Config, num_workers: Optional[int]) -> Config:
    """``cfg`` with train.num_workers set to ``num_workers`` (None: unchanged; check_settings has
    checked it)."""
    if num_workers is None:
        return cfg
    return dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, num_workers=num_workers))


def with_estimator(cfg: Config, estimator: str) -> Config:
    """``cfg`` with matching.estimator set to ``estimator``: the method label decides, as for refine."""
    return dataclasses.replace(cfg, matching=dataclasses.replace(cfg.matching, estimator=estimator))


def with_refine(cfg: Config, refine: str) -> Config:
    """``cfg`` with matching.refine set to ``refine``: in the benchmark the method label decides,
    so a config's refine value can never put refined numbers under a paper label or the reverse."""
    return dataclasses.replace(cfg, matching=dataclasses.replace(cfg.matching, refine=refine))


def run_benchmark(split: str, data_root, out_dir, method: str = "rgm", checkpoint=None,
                  tau: Optional[float] = None, num_corr: Optional[Sequence[int]] = None,
                  device: str = "auto", cfg: Optional[Config] = None, max_pairs: Optional[int] = None,
                  progress: bool = True, log=_log.info, replace_stale: bool = False, export_corr: bool = False,
                  benchmark_root=None, fragments_root=None, num_workers: Optional[int] = None,
                  rotate: Optional[int] = None, estimator: Optional[str] = None,
                  fragment_cache_mb: float = DEFAULT_MB, allow_seen_scenes: bool = False) -> Optional[dict]:
    """Run one split end to end; write results.{json,csv,md} and pairs.jsonl into ``out_dir`` (a
    refined method, e.g. 'rgm+icp': its results.* into ``out_dir/<method>``, see results_dir) and
    return results.json's content (None on torchrun ranks other than 0, which share the inference).
    ``replace_stale``: a cache from another checkpoint or network setting is removed, not an error.
    ``benchmark_root`` (holding <split>/<scene>/gt.log, gt.info) and ``fragments_root`` (holding
    <scene>/cloud_bin_<k>.*) default to ``data_root``, so Predator's and GeoTransformer's layouts
    work in place. Progress goes to ``log`` (default: this module's logger, INFO); nothing is
    printed: the caller shows the table (``rgm_scene.report.format_table(results)``).
    ``num_workers``: loader workers that prepare the pairs beside the network (None: the config's
    train.num_workers); the cache is the same for any count. The network, the test-time passes'
    pyramids and the torch RANSAC run on ``device``. ``rotate``: an integer seed turns every pair's
    target fragment by its own random rotation about its centroid, the ground truth with it
    (rgm_scene.rotation); the seed is part of the cache's and the rows' identity. ``estimator``
    ('ransac' | 'sc2'; None: the method label's if it names one, else the effective config's
    matching.estimator) makes the final estimate; it joins the label (rgm-sc2, ...), so its rows and
    results never mix with RANSAC's, while the inference cache is shared (the pre-alignment always
    uses RANSAC). ``fragment_cache_mb``: each loader process's LRU of voxelised fragments
    (rgm_scene.fragment_cache; 0: off); results do not depend on it. A checkpoint that records the
    scenes it was trained on (``trained_scenes``) is refused on a benchmark holding any of them
    unless ``allow_seen_scenes``; then results.json lists them under ``scored_on_trained_scenes``."""
    check_settings(method, tau, num_corr, max_pairs, num_workers, rotate, estimator, fragment_cache_mb)
    benchmark_root = Path(data_root if benchmark_root is None else benchmark_root)
    fragments_root = Path(data_root if fragments_root is None else fragments_root)
    records = benchmark_records(split, benchmark_root)[:max_pairs]
    motions = target_motions(rotate, fragments_root, records)
    records = rotated_records(records, motions)
    out_dir = Path(out_dir)
    if split_method(method)[0] == "rgm" and checkpoint is None:
        raise ValueError(f"method '{method}' needs --checkpoint")
    if split_method(method)[0] == "rgm" and not Path(checkpoint).is_file():
        raise FileNotFoundError(f"checkpoint not found: {checkpoint}")
    seen = []
    if split_method(method)[0] == "rgm":
        from rgm_scene.checkpoint import trained_scenes

        seen = sorted(set(trained_scenes(checkpoint)) & {r.scene for r in records})
        if seen and not allow_seen_scenes:
            raise ValueError(f"checkpoint {checkpoint} was trained on {len(seen)} scene(s) of this benchmark "
                             f"({', '.join(seen)}): its figures there would not be held-out results; pass "
                             f"--allow-seen-scenes to score it anyway (results.json then lists them)")
    if split_method(method)[0] == "rgm" and cfg is not None:
        # the voxel tie of cfg against the checkpoint's backbone, before the out folder is touched
        from rgm_scene.checkpoint import config_from_checkpoint, load_checkpoint

        with_settings_of(config_from_checkpoint(load_checkpoint(checkpoint), checkpoint), cfg)
    # torchrun ranks share one run: rank 0 holds the lock for all of them
    lock = output_lock(out_dir) if int(os.environ.get("RANK", "0")) == 0 else contextlib.nullcontext()
    with lock:
        return _run_locked(split, benchmark_root, fragments_root, out_dir, method, checkpoint, tau, num_corr, device, cfg,
                           records, progress, log, replace_stale, export_corr, num_workers, rotate, motions,
                           estimator, fragment_cache_mb, seen)


def check_settings(method: str, tau, num_corr, max_pairs, num_workers=None, rotate=None, estimator=None,
                   fragment_cache_mb=DEFAULT_MB) -> None:
    """Argument checks that must fail before any work starts."""
    split_method(method)  # ValueError naming the choices
    check_rotate_seed(rotate)
    if estimator is not None:
        if estimator not in ESTIMATORS:
            raise ValueError(f"unknown estimator {estimator!r} (choose from {', '.join(ESTIMATORS)})")
        method_label(method, estimator)  # a label naming another estimator
    if tau is not None and not (isinstance(tau, (int, float)) and 0.0 <= tau < 1.0):
        raise ValueError(f"tau must be a number in [0, 1), got {tau!r}")
    if num_corr is not None and (len(num_corr) == 0 or any(int(k) != k or k < 1 for k in num_corr)):
        raise ValueError(f"num_corr must be positive integers, got {list(num_corr)!r}")
    if max_pairs is not None and (int(max_pairs) != max_pairs or max_pairs < 1):
        raise ValueError(f"max_pairs must be a positive integer, got {max_pairs!r}")
    if num_workers is not None and (isinstance(num_workers, bool) or not isinstance(num_workers, int)
                                    or num_workers < 0):
        raise ValueError(f"num_workers must be an integer >= 0, got {num_workers!r}")
    FragmentCache(fragment_cache_mb)   # ValueError naming a bad size


def _run_locked(split, benchmark_root, fragments_root, out_dir, method, checkpoint, tau, num_corr, device, cfg, records,
                progress, log, replace_stale, export_corr, num_workers, rotate=None, motions=None,
                estimator=None, fragment_cache_mb=DEFAULT_MB, seen_scenes=()):
    rank, sha = 0, None
    base, refine = split_method(method)
    if base == "rgm":
        from rgm_scene.checkpoint import load_model

        dev = runtime.init_distributed(runtime.resolve_device(device))
        rank, world = runtime.dist_info()
        model, cfg_ckpt, dev = load_model(checkpoint, dev)
        sha = hashlib.sha256(Path(checkpoint).read_bytes()).hexdigest()
        cfg = with_num_workers(with_settings_of(cfg_ckpt, cfg), num_workers)
        tau = cfg.matching.tau if tau is None else float(tau)
        num_corr = list(cfg.matching.num_corr if num_corr is None else num_corr)
    else:
        cfg = cfg or Config()
        tau = None
    cfg = with_refine(cfg, refine)
    if estimator is None:
        named = method_estimator(method)
        estimator = named if named != "ransac" else cfg.matching.estimator
    method = method_label(method, estimator)
    cfg = with_estimator(cfg, estimator)
    if estimator == "sc2":
        cfg.matching.sc2_params()  # ValueError naming the setting, before any work
    run = BenchmarkRun(records, fragments_root, out_dir, cfg, BenchmarkStats(), progress, log,
                       identity=run_identity(method, cfg, sha, rotate), export_corr=export_corr,
                       benchmark_root=benchmark_root, method=method, motions=dict(motions or {}),
                       fragment_cache_mb=fragment_cache_mb)
    if base == "rgm":
        check_cache_identity(out_dir, cache_identity(sha, cfg, rotate), replace_stale, log)
        per_setting = rgm_rows(run, tau, num_corr, model, dev, rank, world)
    else:
        per_setting = fpfh_rows(run)
    if rank != 0:
        return None
    results = _results(split, method, tau, checkpoint, run, per_setting)
    results["rotate"] = rotate
    results["scored_on_trained_scenes"] = list(seen_scenes)
    write_outputs(run.results_dir, results)
    write_est_logs(run.results_dir, split, records, per_setting)
    if rotate is not None:  # est_traj/ holds estimates of the turned problems: their ground truth beside it
        write_rotated_benchmark(run.results_dir / "rotated_benchmark", split, records)
    if run.results_dir != out_dir:
        log(f"{method} results: {run.results_dir}")
    return results


def _results(split, method, tau, checkpoint, run: BenchmarkRun, per_setting) -> dict:
    used = [r for rows in per_setting.values() for r in rows]
    timing = timing_summary(used)
    if split_method(method)[0] == "rgm" and used:
        # A whole pair = data + network (every pass) + the test-time RANSAC + Soft2Hard + RANSAC
        # (+ ICP) for one num-corr setting.
        timing["total_one_num_corr"] = sum(timing.get(k, 0.0) for k in
                                           ("data", "network", "prealign", "soft2hard", run.estimator, run.refine))
    m = run.cfg.matching
    refine = None if run.refine == "none" else {
        "method": run.refine, "distances": run.cfg.icp_distances(), "max_iteration": m.icp_max_iteration}
    return {"summary_version": SUMMARY_VERSION, "split": split, "method": method, "tau": tau,
            "benchmark_root": str(run.benchmark_root),
            "fragments_root": str(run.fragments_root),
            "checkpoint": None if checkpoint is None else str(checkpoint),
            "n_pairs_all": len(run.records),
            "per_num_corr": {k: summarise(rows) for k, rows in per_setting.items()},
            "timing_s_per_pair": timing,
            "ransac": {"backend": m.ransac_backend, "distance": m.ransac_distance,
                       "max_iteration": m.ransac_max_iteration, "confidence": m.ransac_confidence},
            "refine": refine,
            **({} if run.estimator == "ransac" else
               {"estimator": {"method": run.estimator, **dataclasses.asdict(m.sc2)}}),
            "identity": run.identity,
            "stats": dataclasses.asdict(run.stats)}
