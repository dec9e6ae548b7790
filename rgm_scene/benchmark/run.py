"""The benchmark of one split: a :class:`BenchmarkRequest` -> records -> rows (one function per
method, :mod:`rgm_scene.benchmark.rows`) -> summary -> files; the identities a run's cache and rows
are checked against, and the out folder's lock.

RGM rows come in two stages. Stage 1 (:mod:`rgm_scene.benchmark.cache`) runs the network
(``pipeline.infer``, with the test-time iterations) and caches each pair's
:class:`~rgm_scene.pipeline.PairOutput` in ``<out>/cache/<scene>/<i>_<j>.npz``. Stage 2
(:mod:`rgm_scene.benchmark.rows`: Soft2Hard, top-k, RANSAC, metrics) reads only the cache, so another
tau or top-k reruns in seconds. The tau and top-k of stage 2 act on the kept pass's matrix (the
test-time guard, ``pipeline.infer``, chooses which pass is cached); the pre-alignment and the guard
always use the config's tau.

A refined method (``rgm+icp``, ``fpfh+icp``: point-to-plane ICP from each RANSAC estimate, beyond
the paper) shares the out folder's cache and pairs.jsonl (its rows carry its own label) and writes
its results.*, est_traj/ and correspondences/ under ``<out>/<method>/``, so a refined figure never
overwrites or mixes with the paper protocol's.
"""
from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import os
import shutil
from dataclasses import dataclass
from os import PathLike
from pathlib import Path
from typing import Callable, Optional, Sequence, Union

from rgm_scene import confidence, runtime
from rgm_scene.atomic import atomic_write
from rgm_scene.benchmark.context import BenchmarkRun, BenchmarkStats, benchmark_records
from rgm_scene.benchmark.rows import fpfh_rows, rgm_rows
from rgm_scene.config import (ESTIMATORS, Config, check_rotation_args, check_tau, check_voxel_tie, with_matching,
                              with_rotation_search)
from rgm_scene.data.threedmatch import every_nth
from rgm_scene.fragment_cache import DEFAULT_MB, FragmentCache
from rgm_scene.outputs import output_lock
from rgm_scene.protocol import method_estimator, method_label, split_method, uses_checkpoint
from rgm_scene.report import SUMMARY_VERSION, summarise, timing_summary, write_est_logs, write_outputs
from rgm_scene.rotation import (check_rotate_about, check_rotate_seed, rotated_records, target_motions,
                                write_rotated_benchmark)

_log = logging.getLogger("rgm_scene.benchmark")
Folder = Union[str, PathLike]

CACHE_FORMAT = 3      # PairOutput.to_npz's layout (3: guarded passes, pass_kept); an older cache is stale
RESULTS_VERSION = 3   # bump with any code change that alters a per-pair number: old rows become stale
# (results.json's summary layout has its own report.SUMMARY_VERSION: summaries are never reused)
REFINE_KEYS = ("refine", "icp_distance_voxels", "icp_max_iteration")   # matching keys only a refined method uses
ESTIMATOR_KEYS = ("estimator", "sc2")   # matching keys only the final estimate of an sc2 method uses
ROTATION_KEYS = ("rotation_hypotheses", "rotation_beam", "rotation_margin")   # matching keys of the rotation search
FRAME_KEYS = ("rotation_frame", "frame_normal_radius", "frame_angle_deg")     # ... and of its Manhattan frames


def _rotate_identity(rotate: Optional[int], rotate_about: str) -> dict:
    """The --rotate keys of an identity: none for the original pairs, the seed for a turned run,
    and ``rotate_about`` only when it is not so3 (so SO(3) runs made before it existed stay valid)."""
    if rotate is None:
        return {}
    return {"rotate": int(rotate)} if rotate_about == "so3" else {"rotate": int(rotate), "rotate_about": rotate_about}


def cache_identity(checkpoint_sha256: str, cfg: Config, rotate: Optional[int] = None,
                   rotate_about: str = "so3") -> dict:
    """Everything the cached network outputs depend on besides the data: with test-time iterations
    or rotation hypotheses (their keys recorded only above 1, the Manhattan frames' only when on)
    the pre-alignment's Soft2Hard and RANSAC settings too; the moved cloud when it is tgt; the --rotate seed when there is one
    (absent otherwise, so the caches of unrotated runs made before --rotate existed stay valid) and
    ``rotate_about`` when it is heading (:func:`_rotate_identity`)."""
    m = cfg.matching
    ident = {"cache_format": CACHE_FORMAT, "results_version": RESULTS_VERSION,
             "checkpoint_sha256": checkpoint_sha256, "test_time_iterations": m.test_time_iterations,
             "voxel_size": cfg.data.voxel_size}
    ident.update(_rotate_identity(rotate, rotate_about))
    if m.rotation_hypotheses > 1:
        ident.update({k: getattr(m, k) for k in ROTATION_KEYS})
    if m.rotation_frame != "none":
        ident.update({k: getattr(m, k) for k in FRAME_KEYS})
    if m.moved_cloud != "src":
        ident["moved_cloud"] = m.moved_cloud
    if m.test_time_iterations > 1 or m.rotation_hypotheses > 1:
        # the refinement acts after the cache, so rgm and rgm+icp share one
        # the pre-alignment always uses RANSAC, so ransac and sc2 share one too
        pre = {k: v for k, v in _matching_identity(m).items()
               if k not in ("num_corr", "test_time_iterations", "moved_cloud") + ROTATION_KEYS + FRAME_KEYS
               + REFINE_KEYS + ESTIMATOR_KEYS}
        ident["pre_alignment"] = pre
    return ident


def _matching_identity(m) -> dict:
    """The matching section as identities record it: ransac_confidence only when adaptive (below
    1), so caches and rows made before the key existed, which scored every hypothesis, stay valid;
    the rotation search's keys only when it runs (above 1 hypothesis), its frames' only when on."""
    d = dataclasses.asdict(m)
    if d.get("ransac_confidence") == 1.0:
        del d["ransac_confidence"]
    if d.get("rotation_hypotheses") == 1:   # likewise: rows made before the search existed
        for k in ROTATION_KEYS:
            d.pop(k, None)
    if d.get("rotation_frame") == "none":   # and before its frames existed
        for k in FRAME_KEYS:
            d.pop(k, None)
    if d.get("moved_cloud") == "src":       # and before tgt could be the moved cloud
        del d["moved_cloud"]
    return d


def run_identity(method: str, cfg: Config, checkpoint_sha256: Optional[str], rotate: Optional[int] = None,
                 rotate_about: str = "so3") -> dict:
    """Everything a row depends on besides its pair's data and its key (tau, top-k); the ICP
    settings only for a refined method and the SC2 settings only for an sc2 one, so changing them
    never redoes the paper's rows (whose identity is what it was before either existed); the
    --rotate seed only for a rotated run, and its rotate_about only for a heading one (as in
    cache_identity); the confidence rule
    (rgm_scene.confidence.RULE) for every method."""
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
    ident.update(_rotate_identity(rotate, rotate_about))
    # every row carries a confidence verdict drawn with this rule: a new rule recomputes the rows
    ident["confidence_rule"] = dict(confidence.RULE)
    return ident


def _write_json_atomic(path: Path, data) -> None:
    with atomic_write(path, "w") as fh:
        json.dump(data, fh, indent=2)


def check_cache_identity(out_dir: Path, ident: dict, replace_stale: bool = False, log=_log.info) -> None:
    """A cache made with another checkpoint or network setting must not be mixed in: an error, or
    with ``replace_stale`` the stale cache and the per-pair results derived from it are removed."""
    path = out_dir / "cache" / "identity.json"
    if path.is_file():
        old = json.loads(path.read_text())
        if old != ident:
            # both ways: a key only the old cache has (e.g. rotate_about) is a difference too
            diff = [k for k in sorted(set(ident) | set(old)) if old.get(k) != ident.get(k)]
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
    """``cfg`` with train.num_workers set to ``num_workers`` (None: unchanged; BenchmarkRequest.validate has
    checked it)."""
    if num_workers is None:
        return cfg
    return dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, num_workers=num_workers))


def with_estimator(cfg: Config, estimator: str) -> Config:
    """``cfg`` with matching.estimator set to ``estimator``: the method label decides, as for refine."""
    return with_matching(cfg, estimator=estimator)


def with_refine(cfg: Config, refine: str) -> Config:
    """``cfg`` with matching.refine set to ``refine``: in the benchmark the method label decides,
    so a config's refine value can never put refined numbers under a paper label or the reverse."""
    return with_matching(cfg, refine=refine)


@dataclass(frozen=True)
class BenchmarkRequest:
    """What :func:`run_benchmark` is asked to do; :meth:`validate` checks it before any work.

    ``split`` (protocol.SPLITS) is read from ``benchmark_root`` (holding <split>/<scene>/gt.log,
    gt.info) and ``fragments_root`` (holding <scene>/cloud_bin_<k>.*), both defaulting to
    ``data_root``, so Predator's and GeoTransformer's layouts work in place. ``out_dir``: where
    results.{json,csv,md}, pairs.jsonl and the cache go (a refined method, e.g. 'rgm+icp': its
    results.* into ``out_dir/<method>``, see context.results_dir). ``method``: a protocol label
    (rgm, fpfh, rgm+icp, rgm-sc2, ...); an RGM method needs ``checkpoint``. ``tau`` and ``num_corr``:
    stage 2's Soft2Hard threshold and top-k counts (None: the effective config's). ``cfg``: a config
    whose matching and data sections override the checkpoint's (with_settings_of).
    ``every``: every Nth pair of each scene (gt.log order, the first included; 1: all), before
    ``max_pairs``: only the first N pairs. Progress goes to ``log`` (default: this package's logger,
    INFO), with bars when ``progress``. ``replace_stale``: a cache from another checkpoint or network
    setting is removed, not an error. ``export_corr``: each row's correspondences are written too.
    ``num_workers``: loader workers that prepare the pairs beside the network (None: the config's
    train.num_workers); the cache is the same for any count. The network, the test-time passes'
    pyramids and the torch RANSAC run on ``device``. ``rotate``: an integer seed turns every pair's
    target fragment by its own random rotation about its centroid, the ground truth with it
    (rgm_scene.rotation), uniform over SO(3) or, with ``rotate_about='heading'``, about its y axis;
    the seed (and a heading turn) is part of the cache's and the rows' identity. ``estimator``
    ('ransac' | 'sc2'; None: the method label's if it names one, else the effective config's
    matching.estimator) makes the final estimate; it joins the label (rgm-sc2, ...), so its rows and
    results never mix with RANSAC's, while the inference cache is shared (the pre-alignment always
    uses RANSAC). ``rotation_hypotheses`` (None: the effective config's matching.rotation_hypotheses)
    runs pass 1 once per element of that rotation group (rgm_scene.rotation_groups),
    ``rotation_frame`` (None: the config's matching.rotation_frame; 'manhattan' brings 24
    hypotheses) takes them from the pair's Manhattan frames (rgm_scene.manhattan); both are part of
    the cache's and the rows' identity, as is ``moved_cloud`` (None: the config's
    matching.moved_cloud; 'tgt': the hypotheses and later passes move tgt). ``fragment_cache_mb``: each loader process's LRU of
    voxelised fragments (rgm_scene.fragment_cache; 0: off); results do not depend on it. A checkpoint that records the
    scenes it was trained on (``trained_scenes``) is refused on a benchmark holding any of them
    unless ``allow_seen_scenes``; then results.json lists them under ``scored_on_trained_scenes``.
    """
    split: str
    data_root: Optional[Folder]
    out_dir: Folder
    method: str = "rgm"
    checkpoint: Optional[Folder] = None
    tau: Optional[float] = None
    num_corr: Optional[Sequence[int]] = None
    device: str = "auto"
    cfg: Optional[Config] = None
    max_pairs: Optional[int] = None
    every: int = 1
    progress: bool = True
    log: Callable[[str], None] = _log.info
    replace_stale: bool = False
    export_corr: bool = False
    benchmark_root: Optional[Folder] = None
    fragments_root: Optional[Folder] = None
    num_workers: Optional[int] = None
    rotate: Optional[int] = None
    rotate_about: str = "so3"
    estimator: Optional[str] = None
    fragment_cache_mb: float = DEFAULT_MB
    allow_seen_scenes: bool = False
    rotation_hypotheses: Optional[int] = None
    rotation_frame: Optional[str] = None
    moved_cloud: Optional[str] = None

    @property
    def benchmark_dir(self) -> Path:
        return Path(self.data_root if self.benchmark_root is None else self.benchmark_root)

    @property
    def fragments_dir(self) -> Path:
        return Path(self.data_root if self.fragments_root is None else self.fragments_root)

    @property
    def rgm(self) -> bool:
        """Whether the method runs the network (and so needs the checkpoint)."""
        return uses_checkpoint(self.method)

    def validate(self) -> "BenchmarkRequest":
        """Argument checks that must fail before any work starts (ValueError naming the problem);
        the files are checked by run_benchmark, before the out folder is touched. Returns self."""
        split_method(self.method)  # ValueError naming the choices
        check_rotate_seed(self.rotate)
        check_rotate_about(self.rotate_about)
        if self.rotate is None and self.rotate_about != "so3":
            raise ValueError(f"rotate_about {self.rotate_about!r} needs a rotate seed")
        if self.estimator is not None:
            if self.estimator not in ESTIMATORS:
                raise ValueError(f"unknown estimator {self.estimator!r} (choose from {', '.join(ESTIMATORS)})")
            method_label(self.method, self.estimator)  # a label naming another estimator
        if self.tau is not None:
            check_tau(self.tau)
        check_rotation_args(self.rotation_hypotheses, self.rotation_frame, self.moved_cloud,
                            ("rotation_hypotheses", "rotation_frame", "moved_cloud"))
        for name in ("rotation_hypotheses", "rotation_frame", "moved_cloud"):
            if getattr(self, name) is not None and not self.rgm:
                raise ValueError(f"{name}: method {self.method} runs no network")
        num_corr, max_pairs, num_workers = self.num_corr, self.max_pairs, self.num_workers
        if num_corr is not None and (len(num_corr) == 0 or any(int(k) != k or k < 1 for k in num_corr)):
            raise ValueError(f"num_corr must be positive integers, got {list(num_corr)!r}")
        if max_pairs is not None and (int(max_pairs) != max_pairs or max_pairs < 1):
            raise ValueError(f"max_pairs must be a positive integer, got {max_pairs!r}")
        if num_workers is not None and (isinstance(num_workers, bool) or not isinstance(num_workers, int)
                                        or num_workers < 0):
            raise ValueError(f"num_workers must be an integer >= 0, got {num_workers!r}")
        FragmentCache(self.fragment_cache_mb)   # ValueError naming a bad size
        every_nth([], self.every)   # ValueError naming a bad step
        if self.data_root is None and (self.benchmark_root is None or self.fragments_root is None):
            raise ValueError("data_root is needed unless both benchmark_root and fragments_root are given")
        return self


def run_benchmark(request: BenchmarkRequest) -> Optional[dict]:
    """Run one split end to end (see :class:`BenchmarkRequest`); write results.{json,csv,md} and
    pairs.jsonl and return results.json's content (None on torchrun ranks other than 0, which share
    the inference). Nothing is printed: the caller shows the table
    (``rgm_scene.report.format_table(results)``). An RGM method's checkpoint file is read once."""
    req = request.validate()
    records = benchmark_records(req.split, req.benchmark_dir, req.every)[:req.max_pairs]
    motions = target_motions(req.rotate, req.fragments_dir, records, req.rotate_about)
    records = rotated_records(records, motions)
    checkpoint, seen = None, []
    if req.rgm:
        from rgm_scene.checkpoint import config_from_checkpoint, read_checkpoint, trained_scenes

        if req.checkpoint is None:
            raise ValueError(f"method '{req.method}' needs --checkpoint")
        if not Path(req.checkpoint).is_file():
            raise FileNotFoundError(f"checkpoint not found: {req.checkpoint}")
        checkpoint = read_checkpoint(req.checkpoint)   # (its dict, its file's sha256)
        seen = sorted(set(trained_scenes(checkpoint[0])) & {r.scene for r in records})
        if seen and not req.allow_seen_scenes:
            raise ValueError(f"checkpoint {req.checkpoint} was trained on {len(seen)} scene(s) of this benchmark "
                             f"({', '.join(seen)}): its figures there would not be held-out results; pass "
                             f"--allow-seen-scenes to score it anyway (results.json then lists them)")
        if req.cfg is not None:
            # the voxel tie of cfg against the checkpoint's backbone, before the out folder is touched
            with_settings_of(config_from_checkpoint(checkpoint[0], req.checkpoint), req.cfg)
    # torchrun ranks share one run: rank 0 holds the lock for all of them
    out_dir = Path(req.out_dir)
    lock = output_lock(out_dir) if int(os.environ.get("RANK", "0")) == 0 else contextlib.nullcontext()
    with lock:
        return _run_locked(req, records, motions, seen, checkpoint)


def _run_locked(req: BenchmarkRequest, records, motions, seen_scenes, checkpoint) -> Optional[dict]:
    """run_benchmark's work under the out folder's lock; ``checkpoint``: read_checkpoint's
    (dict, sha256) for an RGM method, else None."""
    rank, sha, out_dir, method = 0, None, Path(req.out_dir), req.method
    base, refine = split_method(method)
    tau, num_corr = req.tau, req.num_corr
    if base == "rgm":
        from rgm_scene.checkpoint import model_from_checkpoint

        ckpt, sha = checkpoint
        dev = runtime.init_distributed(runtime.resolve_device(req.device))
        rank, world = runtime.dist_info()
        model, cfg_ckpt, dev = model_from_checkpoint(ckpt, dev, req.checkpoint)
        cfg = with_num_workers(with_settings_of(cfg_ckpt, req.cfg), req.num_workers)
        cfg = with_rotation_search(cfg, req.rotation_hypotheses, req.rotation_frame, req.moved_cloud)
        tau = cfg.matching.tau if tau is None else float(tau)
        num_corr = list(cfg.matching.num_corr if num_corr is None else num_corr)
    else:
        cfg = req.cfg or Config()
        tau = None
    cfg = with_refine(cfg, refine)
    estimator = req.estimator
    if estimator is None:
        named = method_estimator(method)
        estimator = named if named != "ransac" else cfg.matching.estimator
    method = method_label(method, estimator)
    cfg = with_estimator(cfg, estimator)
    if estimator == "sc2":
        cfg.matching.sc2_params()  # ValueError naming the setting, before any work
    run = BenchmarkRun(records, req.fragments_dir, out_dir, cfg, BenchmarkStats(), req.progress, req.log,
                       identity=run_identity(method, cfg, sha, req.rotate, req.rotate_about),
                       export_corr=req.export_corr,
                       benchmark_root=req.benchmark_dir, method=method, motions=dict(motions or {}),
                       fragment_cache_mb=req.fragment_cache_mb)
    if base == "rgm":
        check_cache_identity(out_dir, cache_identity(sha, cfg, req.rotate, req.rotate_about), req.replace_stale,
                             req.log)
        per_setting = rgm_rows(run, tau, num_corr, model, dev, rank, world)
    else:
        per_setting = fpfh_rows(run)
    if rank != 0:
        return None
    # an FPFH run reads no checkpoint: it names none, whatever --checkpoint defaulted to
    results = _results(req.split, method, tau, req.checkpoint if req.rgm else None, run, per_setting)
    results["every"] = req.every
    results["rotate"] = req.rotate
    results["rotate_about"] = None if req.rotate is None else req.rotate_about
    results["scored_on_trained_scenes"] = list(seen_scenes)
    write_outputs(run.results_dir, results)
    write_est_logs(run.results_dir, req.split, records, per_setting)
    if req.rotate is not None:  # est_traj/ holds estimates of the turned problems: their ground truth beside it
        write_rotated_benchmark(run.results_dir / "rotated_benchmark", req.split, records)
    if run.results_dir != out_dir:
        req.log(f"{method} results: {run.results_dir}")
    return results


def pair_timing(method: str, per_setting) -> dict:
    """Mean seconds per pair of each stage over every setting's rows; for RGM also
    ``total_one_num_corr``: a whole pair = data + network (every pass) + the test-time RANSAC +
    Soft2Hard + the estimator (+ ICP) for one num-corr setting."""
    used = [r for rows in per_setting.values() for r in rows]
    timing = timing_summary(used)
    base, refine = split_method(method)
    if base == "rgm" and used:
        timing["total_one_num_corr"] = sum(timing.get(k, 0.0) for k in
                                           ("data", "network", "prealign", "soft2hard", method_estimator(method), refine))
    return timing


def _results(split, method, tau, checkpoint, run: BenchmarkRun, per_setting) -> dict:
    timing = pair_timing(method, per_setting)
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
