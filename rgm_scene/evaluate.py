"""The benchmark of one split: records -> rows (one function per method) -> summary -> files.

RGM rows come in two stages. Stage 1 runs the network (``pipeline.infer``, with the test-time
iterations) and caches each pair's :class:`~rgm_scene.pipeline.PairOutput` in
``<out>/cache/<scene>/<i>_<j>.npz`` (entries below CACHE_FLOOR stored as 0). Stage 2 (Soft2Hard,
top-k, RANSAC, metrics) reads only the cache, so another tau or top-k reruns in seconds. Every row
is appended to ``pairs.jsonl`` as it is made, so an interrupted run resumes where it stopped. The
tau and top-k of stage 2 act on the kept pass's matrix (the test-time guard, ``pipeline.infer``,
chooses which pass is cached); the pre-alignment and the guard always use the config's tau.
"""
from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import os
import shutil
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence

import numpy as np

from rgm_scene import runtime
from rgm_scene.config import Config
from rgm_scene.data.threedmatch import PairRecord, fragment_path, load_benchmark, load_fragment, voxelize
from rgm_scene.pipeline import PairOutput, estimate, infer, match
from rgm_scene.protocol import METHODS, SPLITS
from rgm_scene.report import (PairRow, RowKey, format_table, score_pair, summarise, timing_summary, write_est_logs,
                              write_outputs)


CACHE_FORMAT = 3      # PairOutput.to_npz's layout (3: guarded passes, pass_kept); an older cache is stale
RESULTS_VERSION = 3   # bump with any code change that alters a per-pair number: old rows become stale


@dataclass
class BenchmarkStats:
    """What a run did, for audits and tests (e.g. that a rerun made no network call)."""
    network_calls: int = 0
    pairs_inferred: int = 0
    pairs_from_cache: int = 0
    pairs_registered: int = 0
    rows_from_jsonl: int = 0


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
    log: Callable[[str], None] = print
    identity: dict = dataclasses.field(default_factory=dict)   # what every row depends on but its data
    export_corr: bool = False   # write each row's correspondences (export_correspondences)
    benchmark_root: Optional[Path] = None  # where the records' gt.log / gt.info were read

    def row_identity(self, rec: PairRecord) -> str:
        """Digest of the run's identity and the pair's data: a row with another digest is stale."""
        text = json.dumps(self.identity, sort_keys=True) + pair_data_identity(self, rec)
        return hashlib.sha256(text.encode()).hexdigest()[:20]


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
    return h.hexdigest()[:20]


def _load_pair(run: BenchmarkRun, rec: PairRecord):
    """(src, tgt) raw fragments (N, 3) float32 metres: src = fragment j, tgt = fragment i."""
    return tuple(load_fragment(fragment_path(run.fragments_root, rec.scene, k)) for k in (rec.j, rec.i))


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


def run_inference(run: BenchmarkRun, model, device, rank: int = 0, world: int = 1,
                  stale: Optional[Dict[tuple, str]] = None) -> None:
    """Stage 1 for this rank's share of the records (every world-th), skipping cached pairs.
    ``stale``: :func:`stale_records`' answer if the caller has it (each cache file is read once)."""
    stale = stale_records(run) if stale is None else stale
    for rec in _progress(run.records[rank::world], "inference", run):
        path = cache_path(run.out_dir, rec)
        data_id = stale.get((rec.scene, rec.i, rec.j))
        if data_id is None:
            run.stats.pairs_from_cache += 1
            continue
        t0 = time.perf_counter()
        src, tgt = (voxelize(p, run.cfg.data.voxel_size) for p in _load_pair(run, rec))
        t_data = time.perf_counter() - t0
        pair = infer(model, src, tgt, run.cfg, device, seed=pair_seed(rec))
        pair.to_npz(path, {"t_data": t_data, "n_src_points": int(len(src)), "n_tgt_points": int(len(tgt)),
                           "data_identity": data_id})
        run.stats.network_calls += pair.passes
        run.stats.pairs_inferred += 1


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


def register_from_cache(run: BenchmarkRun, tau: float, num_corr: Sequence[int]) -> Dict[RowKey, PairRow]:
    """Stage 2: one row per record and top-k setting, from the cache."""
    jsonl = run.out_dir / "pairs.jsonl"
    done = read_rows(jsonl)
    with open(jsonl, "a") as fh:
        for rec in _progress(run.records, f"registration tau={tau}", run):
            ident = run.row_identity(rec)
            keys = [RowKey(rec.scene, rec.i, rec.j, "rgm", tau, str(k)) for k in num_corr]
            fresh = {k for k in keys if k in done and done[k].identity == ident
                     and (not run.export_corr or export_path(run.out_dir, rec, k.num_corr).is_file())}
            run.stats.rows_from_jsonl += len(fresh)
            if len(fresh) == len(keys):
                continue
            pair, meta = PairOutput.from_npz(cache_path(run.out_dir, rec))
            t0 = time.perf_counter()
            ranked = match(pair, run.cfg.matching, tau=tau)
            t_s2h = time.perf_counter() - t0
            by_count = {}  # a top-k that keeps every match repeats a smaller k's input exactly
            for k, key in zip(num_corr, keys):
                if key in fresh:
                    continue
                corr = ranked.top(k)
                if len(corr) not in by_count:
                    t1 = time.perf_counter()
                    by_count[len(corr)] = (estimate(corr, run.cfg.matching, pair_seed(rec)),
                                           time.perf_counter() - t1)
                T, t_ransac = by_count[len(corr)]
                seconds = {"data": meta["t_data"], "network": pair.t_network, "prealign": pair.t_prealign,
                           "soft2hard": t_s2h, "ransac": t_ransac}
                row = score_pair(rec, "rgm", tau, k, T, corr.src, corr.tgt, seconds, pass_kept=pair.pass_kept)
                row.identity = ident
                if run.export_corr:
                    export_correspondences(run.out_dir, rec, str(k), corr.src, corr.tgt, corr.scores, T)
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


def cache_identity(checkpoint_sha256: str, cfg: Config) -> dict:
    """Everything the cached network outputs depend on besides the data: with test-time iterations
    the pre-alignment's Soft2Hard and RANSAC settings too."""
    m = cfg.matching
    ident = {"cache_format": CACHE_FORMAT, "results_version": RESULTS_VERSION,
             "checkpoint_sha256": checkpoint_sha256, "test_time_iterations": m.test_time_iterations,
             "voxel_size": cfg.data.voxel_size}
    if m.test_time_iterations > 1:
        pre = {k: v for k, v in dataclasses.asdict(m).items() if k not in ("num_corr", "test_time_iterations")}
        ident["pre_alignment"] = pre
    return ident


def run_identity(method: str, cfg: Config, checkpoint_sha256: Optional[str]) -> dict:
    """Everything a row depends on besides its pair's data and its key (tau, top-k)."""
    if method == "rgm":
        matching = {k: v for k, v in dataclasses.asdict(cfg.matching).items() if k != "num_corr"}
        return {"results_version": RESULTS_VERSION, "method": method, "checkpoint_sha256": checkpoint_sha256,
                "voxel_size": cfg.data.voxel_size, "matching": matching}
    return {"results_version": RESULTS_VERSION, "method": method, "voxel_size": cfg.data.voxel_size,
            "ransac_max_iteration": cfg.matching.ransac_max_iteration}


def _write_json_atomic(path: Path, data) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    with os.fdopen(fd, "w") as fh:
        json.dump(data, fh, indent=2)
    os.replace(tmp, path)


@contextlib.contextmanager
def output_lock(out_dir: Path):
    """Hold <out>/.lock for the run: a second benchmark on the same folder is refused, not mixed in."""
    import fcntl

    out_dir.mkdir(parents=True, exist_ok=True)
    with open(out_dir / ".lock", "w") as fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise ValueError(f"another benchmark is writing to {out_dir}; wait for it to finish or "
                             f"use another --out") from None
        yield


def check_cache_identity(out_dir: Path, ident: dict, replace_stale: bool = False, log=print) -> None:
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
    """RGM rows per top-k; None on ranks other than 0 (they only share the inference)."""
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
    rows = register_from_cache(run, tau, num_corr)
    return {str(k): [rows[RowKey(r.scene, r.i, r.j, "rgm", tau, str(k))] for r in run.records] for k in num_corr}


def fpfh_rows(run: BenchmarkRun) -> Dict[str, List[PairRow]]:
    """FPFH + RANSAC rows (one setting, label 'all': every mutual match)."""
    from rgm_scene.fpfh import register_fpfh

    jsonl = run.out_dir / "pairs.jsonl"
    done = read_rows(jsonl)
    with open(jsonl, "a") as fh:
        for rec in _progress(run.records, "fpfh", run):
            key = RowKey(rec.scene, rec.i, rec.j, "fpfh", None, "all")
            ident = run.row_identity(rec)
            if key in done and done[key].identity == ident and (
                    not run.export_corr or export_path(run.out_dir, rec, "all").is_file()):
                run.stats.rows_from_jsonl += 1
                continue
            t0 = time.perf_counter()
            src, tgt = _load_pair(run, rec)
            t_data = time.perf_counter() - t0
            res = register_fpfh(src, tgt, voxel_size=run.cfg.data.voxel_size, seed=pair_seed(rec),
                                max_iteration=run.cfg.matching.ransac_max_iteration)
            row = score_pair(rec, "fpfh", None, "all", res["transform"], res["src_corr"], res["tgt_corr"],
                             {"data": t_data, "fpfh_ransac": res["seconds"]})
            row.identity = ident
            if run.export_corr:  # mutual feature matches carry no score: all 1
                export_correspondences(run.out_dir, rec, "all", res["src_corr"], res["tgt_corr"],
                                       np.ones(len(res["src_corr"])), res["transform"])
            fh.write(row.to_json() + "\n")
            fh.flush()
            done[key] = row
            run.stats.pairs_registered += 1
    return {"all": [done[RowKey(r.scene, r.i, r.j, "fpfh", None, "all")] for r in run.records]}


def with_settings_of(base: Config, override: Optional[Config]) -> Config:
    """``base`` (a checkpoint's config: its architecture) with the matching and data sections of
    ``override`` (the caller's RANSAC, tau and voxel settings); a new object, neither is changed."""
    if override is None:
        return base
    return dataclasses.replace(base, matching=override.matching, data=override.data)


def run_benchmark(split: str, data_root, out_dir, method: str = "rgm", checkpoint=None,
                  tau: Optional[float] = None, num_corr: Optional[Sequence[int]] = None,
                  device: str = "auto", cfg: Optional[Config] = None, max_pairs: Optional[int] = None,
                  progress: bool = True, log=print, replace_stale: bool = False, export_corr: bool = False,
                  benchmark_root=None, fragments_root=None) -> Optional[dict]:
    """Run one split end to end; write results.{json,csv,md} and pairs.jsonl into ``out_dir`` and
    return results.json's content (None on torchrun ranks other than 0, which share the inference).
    ``replace_stale``: a cache from another checkpoint or network setting is removed, not an error.
    ``benchmark_root`` (holding <split>/<scene>/gt.log, gt.info) and ``fragments_root`` (holding
    <scene>/cloud_bin_<k>.*) default to ``data_root``, so Predator's and GeoTransformer's layouts
    work in place."""
    check_settings(method, tau, num_corr, max_pairs)
    benchmark_root = Path(data_root if benchmark_root is None else benchmark_root)
    fragments_root = Path(data_root if fragments_root is None else fragments_root)
    records = benchmark_records(split, benchmark_root)[:max_pairs]
    out_dir = Path(out_dir)
    if method == "rgm" and checkpoint is None:
        raise ValueError("method 'rgm' needs --checkpoint")
    if method == "rgm" and not Path(checkpoint).is_file():
        raise FileNotFoundError(f"checkpoint not found: {checkpoint}")
    # torchrun ranks share one run: rank 0 holds the lock for all of them
    lock = output_lock(out_dir) if int(os.environ.get("RANK", "0")) == 0 else contextlib.nullcontext()
    with lock:
        return _run_locked(split, benchmark_root, fragments_root, out_dir, method, checkpoint, tau, num_corr, device, cfg,
                           records, progress, log, replace_stale, export_corr)


def check_settings(method: str, tau, num_corr, max_pairs) -> None:
    """Argument checks that must fail before any work starts."""
    if method not in METHODS:
        raise ValueError(f"unknown method '{method}' (choose from {', '.join(METHODS)})")
    if tau is not None and not (isinstance(tau, (int, float)) and 0.0 <= tau < 1.0):
        raise ValueError(f"tau must be a number in [0, 1), got {tau!r}")
    if num_corr is not None and (len(num_corr) == 0 or any(int(k) != k or k < 1 for k in num_corr)):
        raise ValueError(f"num_corr must be positive integers, got {list(num_corr)!r}")
    if max_pairs is not None and (int(max_pairs) != max_pairs or max_pairs < 1):
        raise ValueError(f"max_pairs must be a positive integer, got {max_pairs!r}")


def _run_locked(split, benchmark_root, fragments_root, out_dir, method, checkpoint, tau, num_corr, device, cfg, records,
                progress, log, replace_stale, export_corr):
    rank, sha = 0, None
    if method == "rgm":
        from rgm_scene.checkpoint import load_model

        dev = runtime.init_distributed(runtime.resolve_device(device))
        rank, world = runtime.dist_info()
        model, cfg_ckpt, dev = load_model(checkpoint, dev)
        sha = hashlib.sha256(Path(checkpoint).read_bytes()).hexdigest()
        cfg = with_settings_of(cfg_ckpt, cfg)
        tau = cfg.matching.tau if tau is None else float(tau)
        num_corr = list(cfg.matching.num_corr if num_corr is None else num_corr)
    else:
        cfg = cfg or Config()
        tau = None
    run = BenchmarkRun(records, fragments_root, out_dir, cfg, BenchmarkStats(), progress, log,
                       identity=run_identity(method, cfg, sha), export_corr=export_corr,
                       benchmark_root=benchmark_root)
    if method == "rgm":
        check_cache_identity(out_dir, cache_identity(sha, cfg), replace_stale, log)
        per_setting = rgm_rows(run, tau, num_corr, model, dev, rank, world)
    else:
        per_setting = fpfh_rows(run)
    if rank != 0:
        return None
    results = _results(split, method, tau, checkpoint, run, per_setting)
    write_outputs(out_dir, results)
    write_est_logs(out_dir, split, records, per_setting)
    log(format_table(results))
    return results


def _results(split, method, tau, checkpoint, run: BenchmarkRun, per_setting) -> dict:
    used = [r for rows in per_setting.values() for r in rows]
    timing = timing_summary(used)
    if method == "rgm" and used:
        # A whole pair = data + network (every pass) + the test-time RANSAC + Soft2Hard + RANSAC for
        # one num-corr setting.
        timing["total_one_num_corr"] = sum(timing.get(k, 0.0) for k in
                                           ("data", "network", "prealign", "soft2hard", "ransac"))
    m = run.cfg.matching
    return {"split": split, "method": method, "tau": tau, "benchmark_root": str(run.benchmark_root),
            "fragments_root": str(run.fragments_root),
            "checkpoint": None if checkpoint is None else str(checkpoint),
            "n_pairs_all": len(run.records),
            "per_num_corr": {k: summarise(rows) for k, rows in per_setting.items()},
            "timing_s_per_pair": timing,
            "ransac": {"backend": m.ransac_backend, "distance": m.ransac_distance,
                       "max_iteration": m.ransac_max_iteration},
            "identity": run.identity,
            "stats": dataclasses.asdict(run.stats)}
