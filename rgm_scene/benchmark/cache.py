"""Stage 1 of the RGM benchmark: the network (``pipeline.infer``, with the test-time iterations)
on every pair whose cache file is missing or stale, each pair's
:class:`~rgm_scene.pipeline.PairOutput` cached in ``<out>/cache/<scene>/<i>_<j>.npz`` (entries below
``pipeline.CACHE_FLOOR`` stored as 0)."""
from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Dict, Optional, Sequence

import numpy as np

from rgm_scene import runtime
from rgm_scene.benchmark.context import BenchmarkRun, load_target, pair_data_identity, pair_seed, progress_bar
from rgm_scene.config import Config
from rgm_scene.data.threedmatch import PairRecord, fragment_path
from rgm_scene.fragment_cache import DEFAULT_MB, FragmentCache, SuperpointCache
from rgm_scene.geometry import voxelize
from rgm_scene.pipeline import infer


def cache_path(out_dir: Path, rec: PairRecord) -> Path:
    return Path(out_dir) / "cache" / rec.scene / f"{rec.i}_{rec.j}.npz"


class InferenceItems:
    """Stage 1's input, one item per record to infer (a map-style dataset for a DataLoader):
    the pair voxelised and (with the fragment cache off) its pass-1 batch, the pyramid built on CPU
    with the config's neighbour backend, so that an item is the same in whichever process it is
    built."""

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
        if (rec.scene, rec.i, rec.j) in self.motions:   # --rotate turns the raw target first: no cache
            tgt_key, tgt = None, voxelize(load_target(self.fragments_root, rec, self.motions), voxel)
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
    for item in progress_bar(loader, "inference", run):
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

