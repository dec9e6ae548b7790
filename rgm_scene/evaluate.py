"""The benchmark: inference into a per-pair cache, then registration and metrics from the cache.

Stage 1 (network) writes ``<out>/cache/<scene>/<i>_<j>.npz`` per pair: the final soft matrix
(entries below CACHE_FLOOR stored as 0, sparse), the superpoints, and the test-time pre-alignment.
Stage 2 (Soft2Hard + RANSAC + metrics) reads only the cache, so another tau or num-corr reruns in
seconds; both stages skip pairs already done, so an interrupted run resumes where it stopped.

Test-time iterations: iteration k registers with the config's tau and every hard match, moves src
by the estimate and runs the network again; the cached matrix is the last iteration's. The tau and
num-corr of stage 2 act on that final matrix (the pre-alignment always uses the config's tau).
"""
from __future__ import annotations

import csv
import hashlib
import json
import math
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Sequence

import numpy as np
import torch

from rgm_scene.config import Config
from rgm_scene.data.threedmatch import (PairRecord, fragment_path, load_benchmark, load_fragment,
                                        voxelize)
from rgm_scene.estimators import ransac
from rgm_scene.matching import soft2hard
from rgm_scene.metrics import (FMR_THRESHOLD, RR_THRESHOLD, inlier_ratio, official_rmse,
                               registration_recall)
from rgm_scene.data.transforms import apply_transform, rotation_error_deg

SPLITS = ("3DMatch", "3DLoMatch", "Synth3DMatch", "Synth3DLoMatch")
METHODS = ("rgm", "fpfh")
CACHE_FLOOR = 1e-5          # soft-matrix entries below this are cached as exactly 0


@dataclass
class BenchmarkStats:
    """What a run did, for audits and tests (e.g. that a rerun made no network call)."""
    network_calls: int = 0
    pairs_inferred: int = 0
    pairs_from_cache: int = 0
    pairs_registered: int = 0
    rows_from_jsonl: int = 0
    timing: Dict[str, List[float]] = field(default_factory=dict)

    def add_time(self, stage: str, seconds: float) -> None:
        self.timing.setdefault(stage, []).append(seconds)


def benchmark_records(split: str, data_root) -> List[PairRecord]:
    if split not in SPLITS:
        raise ValueError(f"unknown split '{split}' (choose from {', '.join(SPLITS)})")
    root = Path(data_root)
    if not root.is_dir():
        raise FileNotFoundError(f"data root not found: {root}")
    if not (root / split).is_dir():
        raise FileNotFoundError(f"split folder not found: {root / split} (expected "
                                f"<data-root>/{split}/<scene>/gt.log)")
    return load_benchmark(root, split)


def _pair_seed(rec: PairRecord) -> int:
    digest = hashlib.sha256(f"{rec.scene}/{rec.i}/{rec.j}".encode()).digest()
    return int.from_bytes(digest[:4], "little") & 0x7FFFFFFF  # Open3D takes a signed 32-bit seed


# ---------------------------------------------------------------------------------------------
# Stage 1: inference
# ---------------------------------------------------------------------------------------------

@torch.no_grad()
def infer_pair(model, src: np.ndarray, tgt: np.ndarray, cfg: Config, device, seed: int = 0,
               stats: Optional[BenchmarkStats] = None) -> dict:
    """Run the network with test-time iterations on one voxelised pair.

    src (N, 3), tgt (M, 3) float32 metres. Returns C (n+1, m+1) float32, src_nodes (n, 3) in the
    ORIGINAL src frame, tgt_nodes (m, 3), T_init (4, 4) the pre-alignment used by the last pass.
    """
    from rgm_scene.network import collate_pairs

    model.eval()
    T_acc = np.eye(4)
    iters = cfg.matching.test_time_iterations
    t_net = 0.0
    for it in range(iters):
        t0 = time.perf_counter()
        batch = collate_pairs([{"src": apply_transform(src, T_acc), "tgt": tgt}], cfg, device)
        out = model(batch)
        if stats is not None:
            stats.network_calls += 1
        n, m = int(out["mask_src"][0].sum()), int(out["mask_tgt"][0].sum())
        C = out["C"][0].float().cpu().numpy()
        src_nodes = out["src_nodes"][0].cpu().numpy()
        tgt_nodes = out["tgt_nodes"][0].cpu().numpy()
        t_net += time.perf_counter() - t0
        if it == iters - 1:
            break
        si, ti, _ = soft2hard(C[:n, :m], cfg.matching.tau)
        if len(si) < 3:
            break  # nothing to pre-align with: the last pass stands
        T = ransac(src_nodes[si], tgt_nodes[ti], distance=cfg.matching.ransac_distance,
                   max_iteration=cfg.matching.ransac_max_iteration, seed=seed,
                   backend=cfg.matching.ransac_backend)
        T_acc = T @ T_acc
    src_nodes = apply_transform(src_nodes, np.linalg.inv(T_acc))
    return {"C": C, "n": n, "m": m, "src_nodes": src_nodes,
            "tgt_nodes": tgt_nodes, "T_init": T_acc, "t_network": t_net}


def save_cache(path: Path, result: dict, meta: dict) -> None:
    """Sparse cache of the soft matrix without slack (entries >= CACHE_FLOOR), atomically written."""
    C = result["C"][: result["n"], : result["m"]]
    rows, cols = np.nonzero(C >= CACHE_FLOOR)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez_compressed(tmp, rows=rows.astype(np.int32), cols=cols.astype(np.int32),
                        vals=C[rows, cols].astype(np.float32), shape=np.array(C.shape),
                        src_nodes=result["src_nodes"], tgt_nodes=result["tgt_nodes"],
                        T_init=result["T_init"], meta=np.array(json.dumps(meta)))
    os.replace(tmp, path)


def load_cache(path: Path) -> dict:
    try:
        with np.load(path, allow_pickle=False) as z:
            C = np.zeros(tuple(z["shape"]), dtype=np.float32)
            C[z["rows"], z["cols"]] = z["vals"]
            return {"C": C, "src_nodes": z["src_nodes"], "tgt_nodes": z["tgt_nodes"],
                    "T_init": z["T_init"], "meta": json.loads(str(z["meta"]))}
    except Exception as exc:
        raise ValueError(f"cache file {path} is unreadable ({exc}); delete it to recompute") from None


def cache_path(out_dir: Path, rec: PairRecord) -> Path:
    return Path(out_dir) / "cache" / rec.scene / f"{rec.i}_{rec.j}.npz"


def run_inference(records: Sequence[PairRecord], data_root, out_dir, model, cfg: Config, device,
                  stats: BenchmarkStats, allow_pickle=False, progress=True, rank=0, world=1) -> None:
    from tqdm import tqdm

    mine = list(records)[rank::world]
    for rec in tqdm(mine, desc="inference", disable=not progress, leave=False):
        path = cache_path(out_dir, rec)
        if path.is_file():
            stats.pairs_from_cache += 1
            continue
        t0 = time.perf_counter()
        src = voxelize(load_fragment(fragment_path(data_root, rec.scene, rec.j), allow_pickle=allow_pickle),
                       cfg.data.voxel_size)
        tgt = voxelize(load_fragment(fragment_path(data_root, rec.scene, rec.i), allow_pickle=allow_pickle),
                       cfg.data.voxel_size)
        t_data = time.perf_counter() - t0
        res = infer_pair(model, src, tgt, cfg, device, seed=_pair_seed(rec), stats=stats)
        save_cache(path, res, {"t_data": t_data, "t_network": res["t_network"],
                               "n_src_points": int(len(src)), "n_tgt_points": int(len(tgt))})
        stats.pairs_inferred += 1


# ---------------------------------------------------------------------------------------------
# Stage 2: registration and metrics
# ---------------------------------------------------------------------------------------------

def pair_metrics(rec: PairRecord, T_est: Optional[np.ndarray], src_corr: np.ndarray,
                 tgt_corr: np.ndarray) -> dict:
    """IR, official RMSE, RRE (deg) and RTE (m) of one registration; T_est None = failure."""
    T_gt = rec.transform
    row = {"IR": inlier_ratio(src_corr, tgt_corr, T_gt), "n_corr": int(len(src_corr)), "rmse": None,
           "RRE": None, "RTE": None, "transform": None}
    if T_est is not None:
        row["transform"] = np.asarray(T_est).reshape(-1).tolist()
        if rec.information is not None and np.any(rec.information != 0):
            row["rmse"] = float(official_rmse(T_est, T_gt, rec.information))
        row["RRE"] = float(rotation_error_deg(T_est[:3, :3], T_gt[:3, :3]))
        row["RTE"] = float(np.linalg.norm(T_est[:3, 3] - T_gt[:3, 3]))
    return row


def _row_key(row) -> tuple:
    return (row["scene"], row["i"], row["j"], row["method"], row["tau"], str(row["num_corr"]))


def read_jsonl(path: Path) -> Dict[tuple, dict]:
    rows = {}
    if path.is_file():
        for line in path.read_text().splitlines():
            if not line.strip():
                continue
            try:
                row = json.loads(line)
            except json.JSONDecodeError:
                continue  # a line cut by a kill: recomputed below
            rows[_row_key(row)] = row
    return rows


def register_from_cache(records, out_dir, cfg: Config, tau: float, num_corr: Sequence[int],
                        stats: BenchmarkStats, progress=True) -> Dict[tuple, dict]:
    from tqdm import tqdm

    out_dir = Path(out_dir)
    jsonl = out_dir / "pairs.jsonl"
    done = read_jsonl(jsonl)
    stats.rows_from_jsonl += sum(1 for k in done if k[3] == "rgm" and k[4] == tau)
    with open(jsonl, "a") as fh:
        for rec in tqdm(records, desc=f"registration tau={tau}", disable=not progress, leave=False):
            keys = [(rec.scene, rec.i, rec.j, "rgm", tau, str(k)) for k in num_corr]
            if all(k in done for k in keys):
                continue
            cache = load_cache(cache_path(out_dir, rec))
            t0 = time.perf_counter()
            si, ti, scores = soft2hard(cache["C"], tau)
            t_s2h = time.perf_counter() - t0
            by_count = {}  # a top-k that keeps every match repeats a smaller k's input exactly
            for k, key in zip(num_corr, keys):
                if key in done:
                    continue
                sel = slice(0, k)  # soft2hard sorts by score, descending
                src_c = cache["src_nodes"][si[sel]]
                tgt_c = cache["tgt_nodes"][ti[sel]]
                if len(src_c) not in by_count:
                    t1 = time.perf_counter()
                    T = None
                    if len(src_c) >= 3:
                        T = ransac(src_c, tgt_c, distance=cfg.matching.ransac_distance,
                                   max_iteration=cfg.matching.ransac_max_iteration,
                                   seed=_pair_seed(rec), backend=cfg.matching.ransac_backend)
                    by_count[len(src_c)] = (T, time.perf_counter() - t1)
                T, t_ransac = by_count[len(src_c)]
                row = {"scene": rec.scene, "i": rec.i, "j": rec.j, "method": "rgm", "tau": tau,
                       "num_corr": k, **pair_metrics(rec, T, src_c, tgt_c),
                       "t_data": cache["meta"]["t_data"], "t_network": cache["meta"]["t_network"],
                       "t_soft2hard": t_s2h, "t_ransac": t_ransac}
                fh.write(json.dumps(row) + "\n")
                fh.flush()
                done[key] = row
                stats.pairs_registered += 1
    return done


def register_fpfh_split(records, data_root, out_dir, cfg: Config, stats: BenchmarkStats,
                        allow_pickle=False, progress=True) -> Dict[tuple, dict]:
    from tqdm import tqdm
    from rgm_scene.fpfh import register_fpfh

    jsonl = Path(out_dir) / "pairs.jsonl"
    done = read_jsonl(jsonl)
    with open(jsonl, "a") as fh:
        for rec in tqdm(records, desc="fpfh", disable=not progress, leave=False):
            key = (rec.scene, rec.i, rec.j, "fpfh", None, "all")
            if key in done:
                continue
            t0 = time.perf_counter()
            src = load_fragment(fragment_path(data_root, rec.scene, rec.j), allow_pickle=allow_pickle)
            tgt = load_fragment(fragment_path(data_root, rec.scene, rec.i), allow_pickle=allow_pickle)
            t_data = time.perf_counter() - t0
            res = register_fpfh(src, tgt, voxel_size=cfg.data.voxel_size, seed=_pair_seed(rec),
                                max_iteration=cfg.matching.ransac_max_iteration)
            row = {"scene": rec.scene, "i": rec.i, "j": rec.j, "method": "fpfh", "tau": None,
                   "num_corr": "all",
                   **pair_metrics(rec, res["transform"], res["src_corr"], res["tgt_corr"]),
                   "t_data": t_data, "t_fpfh_ransac": res["seconds"]}
            fh.write(json.dumps(row) + "\n")
            fh.flush()
            done[key] = row
            stats.pairs_registered += 1
    return done


def summarise(records: Sequence[PairRecord], rows: Dict[tuple, dict], method: str, tau,
              num_corr_keys: Sequence) -> dict:
    """results.json's per-num-corr objects: FMR, IR, RR (official, both averagings), RRE, RTE."""
    out = {}
    for k in num_corr_keys:
        per = [rows[(r.scene, r.i, r.j, method, tau, str(k))] for r in records]
        estimates = [None if p["transform"] is None else np.array(p["transform"]).reshape(4, 4) for p in per]
        rr = registration_recall(records, estimates, threshold=RR_THRESHOLD)
        scenes = sorted({r.scene for r in records}, key=[r.scene for r in records].index)
        per_scene = {}
        for s in scenes:
            idx = [n for n, r in enumerate(records) if r.scene == s]
            irs = [per[n]["IR"] for n in idx]
            per_scene[s] = {"n_pairs_all": len(idx), "IR": float(np.mean(irs)),
                            "FMR": float(np.mean([v > FMR_THRESHOLD for v in irs])),
                            "RR": _scene_rr(rr, s)}
        ok = [n for n, success in enumerate(rr["success"]) if success]
        irs_all = [p["IR"] for p in per]
        out[str(k)] = {
            "FMR": float(np.mean([s["FMR"] for s in per_scene.values()])),
            "IR": float(np.mean([s["IR"] for s in per_scene.values()])),
            "RR": float(rr["scene_averaged"]),
            "FMR_pair_averaged": float(np.mean([v > FMR_THRESHOLD for v in irs_all])),
            "IR_pair_averaged": float(np.mean(irs_all)),
            "RR_pair_averaged": float(rr["pair_averaged"]),
            "RRE": float(np.mean([per[n]["RRE"] for n in ok])) if ok else None,
            "RTE": float(np.mean([per[n]["RTE"] for n in ok])) if ok else None,
            "n_pairs": int(rr["n_pairs"]),
            "n_pairs_all": len(records),
            "mean_n_corr": float(np.mean([p["n_corr"] for p in per])),
            "zero_information_pairs": [list(z) for z in rr["zero_information_pairs"]],
            "per_scene": per_scene,
        }
    return out


def _scene_rr(rr: dict, scene: str):
    entry = rr["per_scene"].get(scene)
    if entry is None:
        return None
    return float(entry["recall"]) if isinstance(entry, dict) else float(entry)


def timing_summary(rows: Sequence[dict]) -> dict:
    keys = sorted({k for r in rows for k in r if k.startswith("t_")})
    return {k[2:]: float(np.mean([r[k] for r in rows if k in r])) for k in keys}


def write_outputs(out_dir: Path, results: dict) -> None:
    out_dir = Path(out_dir)
    (out_dir / "results.json").write_text(json.dumps(results, indent=2))
    cols = ["num_corr", "FMR", "IR", "RR", "RR_pair_averaged", "RRE", "RTE", "n_pairs"]
    with open(out_dir / "results.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["scene"] + cols)
        for k, res in results["per_num_corr"].items():
            w.writerow(["overall"] + [k] + [res[c] for c in cols[1:]])
            for s, v in res["per_scene"].items():
                w.writerow([s, k, v["FMR"], v["IR"], v["RR"], "", "", "", v["n_pairs_all"]])
    (out_dir / "results.md").write_text(format_table(results, markdown=True))


def _pct(v) -> str:
    return "  n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{100 * v:5.1f}"


def format_table(results: dict, markdown=False) -> str:
    head = ["#corr", "FMR %", "IR %", "RR % (scene-avg)", "RR % (pair-avg)", "RRE deg", "RTE cm", "RR pairs"]
    lines = []
    title = (f"{results['method'].upper()} on {results['split']} (tau={results['tau']}): official RR "
             f"(gt.info RMSE <= 0.2 m, pairs with j-i>1); FMR/IR on all {results['n_pairs_all']} pairs; "
             f"FMR/IR scene-averaged; RRE/RTE over successful pairs")
    rows = []
    for k, r in results["per_num_corr"].items():
        rows.append([k, _pct(r["FMR"]), _pct(r["IR"]), _pct(r["RR"]), _pct(r["RR_pair_averaged"]),
                     "n/a" if r["RRE"] is None else f"{r['RRE']:.2f}",
                     "n/a" if r["RTE"] is None else f"{100 * r['RTE']:.1f}", str(r["n_pairs"])])
    if markdown:
        lines = [f"**{title}**", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        lines += ["| " + " | ".join(r) + " |" for r in rows]
    else:
        widths = [max(len(h), *(len(r[c]) for r in rows)) for c, h in enumerate(head)]
        lines = [title, "  ".join(h.rjust(w) for h, w in zip(head, widths))]
        lines += ["  ".join(v.rjust(w) for v, w in zip(r, widths)) for r in rows]
    zero = next(iter(results["per_num_corr"].values()))["zero_information_pairs"]
    if zero:
        lines.append(f"{'' if not markdown else chr(10)}Excluded from RR (all-zero gt.info matrix): "
                     + ", ".join(f"{s} {i}-{j}" for s, i, j in zero))
    t = results.get("timing_s_per_pair", {})
    if t:
        lines.append(("" if not markdown else "\n") + "Seconds per pair: " +
                     ", ".join(f"{k} {v:.3f}" for k, v in t.items()))
    return "\n".join(lines) + "\n"


def run_benchmark(split: str, data_root, out_dir, method: str = "rgm", checkpoint=None,
                  tau: Optional[float] = None, num_corr: Optional[Sequence[int]] = None,
                  device: str = "auto", cfg: Optional[Config] = None, max_pairs: Optional[int] = None,
                  allow_pickle: bool = False, progress: bool = True, log=print,
                  replace_stale: bool = False) -> dict:
    """Run one split end to end and write results.{json,csv,md} and pairs.jsonl into ``out_dir``.
    ``replace_stale``: a cache from another checkpoint or network setting is removed, not an error."""
    import torch.distributed as dist
    from rgm_scene.train import _dist_info, _init_distributed, resolve_device

    if method not in METHODS:
        raise ValueError(f"unknown method '{method}' (choose from {', '.join(METHODS)})")
    records = benchmark_records(split, data_root)
    if max_pairs is not None:
        records = records[:max_pairs]
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    stats = BenchmarkStats()

    if method == "rgm":
        from rgm_scene.checkpoint import load_model

        if checkpoint is None:
            raise ValueError("method 'rgm' needs --checkpoint")
        dev = _init_distributed(resolve_device(device))
        rank, world = _dist_info()
        model, cfg_ckpt, dev = load_model(checkpoint, dev)
        if cfg is not None:  # matching / data settings of the caller, architecture of the checkpoint
            cfg_ckpt.matching, cfg_ckpt.data = cfg.matching, cfg.data
        cfg = cfg_ckpt
        tau = cfg.matching.tau if tau is None else float(tau)
        num_corr = list(cfg.matching.num_corr if num_corr is None else num_corr)
        _check_cache_identity(out_dir, checkpoint, cfg, replace_stale, log)
        t0 = time.perf_counter()
        if any(not cache_path(out_dir, r).is_file() for r in records):
            run_inference(records, data_root, out_dir, model, cfg, dev, stats, allow_pickle,
                          progress and rank == 0, rank, world)
        else:
            stats.pairs_from_cache += len(records)
        if world > 1:
            dist.barrier()
            if rank != 0:
                dist.destroy_process_group()
                return {"rank": rank}
            dist.destroy_process_group()
        log(f"[{split}] inference: {stats.pairs_inferred} pairs run, {stats.pairs_from_cache} from cache "
            f"({time.perf_counter() - t0:.1f} s)")
        rows = register_from_cache(records, out_dir, cfg, tau, num_corr, stats, progress)
        keys = num_corr
    else:
        cfg = cfg or Config()
        tau, keys = None, ["all"]
        rows = register_fpfh_split(records, data_root, out_dir, cfg, stats, allow_pickle, progress)
    per = summarise(records, rows, method, tau, keys)
    used = [rows[(r.scene, r.i, r.j, method, tau, str(k))] for r in records for k in keys]
    timing = timing_summary(used)
    if method == "rgm" and used:
        # A whole pair = data + network (once) + Soft2Hard + RANSAC for one num-corr setting.
        timing["total_one_num_corr"] = sum(timing.get(k, 0.0) for k in ("data", "network", "soft2hard", "ransac"))
    results = {"split": split, "method": method, "tau": tau, "data_root": str(data_root),
               "checkpoint": None if checkpoint is None else str(checkpoint),
               "n_pairs_all": len(records), "per_num_corr": per, "timing_s_per_pair": timing,
               "ransac": {"backend": cfg.matching.ransac_backend, "distance": cfg.matching.ransac_distance,
                          "max_iteration": cfg.matching.ransac_max_iteration},
               "stats": {k: v for k, v in stats.__dict__.items() if k != "timing"}}
    write_outputs(out_dir, results)
    log(format_table(results))
    return results


def _check_cache_identity(out_dir: Path, checkpoint, cfg: Config, replace_stale: bool = False,
                          log=print) -> None:
    """A cache made with another checkpoint or network setting must not be mixed in: an error, or
    with ``replace_stale`` the stale cache and the per-pair results derived from it are removed."""
    ident = {"checkpoint_sha256": hashlib.sha256(Path(checkpoint).read_bytes()).hexdigest(),
             "test_time_iterations": cfg.matching.test_time_iterations,
             "pre_alignment_tau": cfg.matching.tau if cfg.matching.test_time_iterations > 1 else None,
             "voxel_size": cfg.data.voxel_size}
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
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(ident, indent=2))
