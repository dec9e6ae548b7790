"""Stage 2 of the benchmark: the rows. RGM rows come from the cache alone (Soft2Hard at the run's
tau, top-k, the final estimate, the optional refinement, the metrics), so another tau or top-k reruns
in seconds; FPFH rows from the fragments. Every row is appended to ``pairs.jsonl`` as it is made,
so an interrupted run resumes where it stopped."""
from __future__ import annotations

import time
from pathlib import Path
from typing import Dict, List, Optional, Sequence

import numpy as np

from rgm_scene import runtime
from rgm_scene.benchmark.cache import cache_path, run_inference, stale_records
from rgm_scene.benchmark.context import BenchmarkRun, load_target, pair_seed, progress_bar, read_rows
from rgm_scene.confidence import evidence
from rgm_scene.data.threedmatch import PairRecord, fragment_path
from rgm_scene.fragment_cache import FragmentCache
from rgm_scene.geometry import voxelize
from rgm_scene.pipeline import PairOutput, final_estimate, match
from rgm_scene.refine import refine_transform
from rgm_scene.report import PairRow, RowKey, score_pair


def register_from_cache(run: BenchmarkRun, tau: float, num_corr: Sequence[int],
                        device=None) -> Dict[RowKey, PairRow]:
    """Stage 2: one row per record and top-k setting, from the cache (for a refined method, ICP
    also reads the fragments, voxelised as stage 1 did); the torch RANSAC scores on ``device``
    (the model's; None: CPU)."""
    jsonl = run.out_dir / "pairs.jsonl"
    done = read_rows(jsonl)
    m = run.cfg.matching
    with open(jsonl, "a") as fh:
        for rec in progress_bar(run.records, f"registration {run.method} tau={tau}", run):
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
                    T = final_estimate(pair, corr, m, pair_seed(rec), device, run.estimator)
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
    # a fragment's FPFH features (and voxelised points) once per run, keyed by its file's content
    # and the voxel; a turned target (--rotate) is voxelised after the turn: never cached
    features = FragmentCache(run.fragment_cache_mb)
    with open(jsonl, "a") as fh:
        for rec in progress_bar(run.records, run.method, run):
            key = RowKey(rec.scene, rec.i, rec.j, run.method, None, "all")
            ident = run.row_identity(rec)
            if key in done and done[key].identity == ident and (
                    not run.export_corr or export_path(run.results_dir, rec, "all").is_file()):
                run.stats.rows_from_jsonl += 1
                continue
            t0 = time.perf_counter()
            feats = _fpfh_pair_features(run, rec, features, voxel)
            t_data = time.perf_counter() - t0
            res = register_fpfh(feats[0][0], feats[1][0], voxel_size=voxel, seed=pair_seed(rec),
                                max_iteration=run.cfg.matching.ransac_max_iteration,
                                estimator=run.estimator, sc2_params=sc2_params, features=feats)
            # data: loading and the FPFH features of the fragments not cached yet; fpfh_<estimator>:
            # the feature matching and the estimator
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
    run.stats.fpfh_from_cache += features.lru.hits
    return {"all": [done[RowKey(r.scene, r.i, r.j, run.method, None, "all")] for r in run.records]}


def _fpfh_pair_features(run: BenchmarkRun, rec: PairRecord, cache: FragmentCache, voxel: float):
    """(src, tgt) fpfh.fpfh_features of the pair (src = fragment j, tgt = fragment i, turned when
    --rotate turns it), each from ``cache`` when an earlier pair computed it."""
    from rgm_scene.fpfh import fpfh_features

    def cached(k: int):
        return cache.derived_with_key(fragment_path(run.fragments_root, rec.scene, k), voxel, fpfh_features)[1]

    if (rec.scene, rec.i, rec.j) in run.motions:   # a turned target is voxelised after the turn: never cached
        return cached(rec.j), fpfh_features(load_target(run.fragments_root, rec, run.motions), voxel)
    return cached(rec.j), cached(rec.i)
