"""The per-pair RGM pipeline, the one copy used by the benchmark, validation, ``rgm-register`` and
``rgm_scene.real_pairs``:

    infer (network, test-time iterations) -> PairOutput
    match (Soft2Hard, top-k)              -> Correspondences
    estimate (RANSAC | SC2-PCR)           -> (4, 4) transform, or None with fewer than 3 matches
    refine (none | point-to-plane ICP)    -> the refined transform (register only; beyond the paper)

Test-time iterations: a pass registers with the config's tau and every hard match, moves src by the
estimate and runs the network again. A later pass is kept only if its estimate has at least as many
RANSAC inliers as the kept one's (see :func:`infer`); the returned matrix is the kept pass's, with
its src nodes mapped back to the original src frame.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from typing import Optional, Tuple

import numpy as np
import torch

from rgm_scene.atomic import atomic_write
from rgm_scene.config import ESTIMATORS, REFINEMENTS, Config, MatchingConfig, check_tau
from rgm_scene.estimators import count_inliers, ransac
from rgm_scene.geometry import about_point, apply_transform, check_cloud, voxelize
from rgm_scene.manhattan import frame_hypotheses
from rgm_scene.matching import soft2hard
from rgm_scene.refine import refine_transform
from rgm_scene.rotation_groups import rotation_group

CACHE_FLOOR = 1e-5          # soft-matrix entries below this are cached as exactly 0


@dataclass
class PairOutput:
    """The network's result for one pair.

    C (n, m) float32: the soft matrix C~ without its slack row and column. src_nodes (n, 3) float32
    metres in the original src frame; tgt_nodes (m, 3). T_init (4, 4) float64: the pre-alignment
    the kept pass ran on (identity for pass 1). passes: network passes run; pass_kept: the pass
    (1-based) these come from; t_network: seconds in the network (all passes); t_prealign: seconds
    of the test-time Soft2Hard + RANSAC between and after passes (pre-alignment and guard).
    estimate: the kept pass's own test-time RANSAC, when one was made (test_time_iterations > 1),
    so the benchmark need not repeat it on the same input (see :meth:`PassEstimate.reusable_for`).
    """
    C: np.ndarray
    src_nodes: np.ndarray
    tgt_nodes: np.ndarray
    T_init: np.ndarray = field(default_factory=lambda: np.eye(4))
    passes: int = 1
    pass_kept: int = 1
    t_network: float = 0.0
    t_prealign: float = 0.0
    estimate: Optional["PassEstimate"] = None
    # the pass's tgt and src superpoints (features (m, V), nodes (m, 3) tensors): a later pass on
    # the same cloud reuses them; not cached
    tgt_side: Optional[tuple] = field(default=None, repr=False, compare=False)
    src_side: Optional[tuple] = field(default=None, repr=False, compare=False)

    @classmethod
    def from_batch(cls, out: dict, b: int) -> "PairOutput":
        """Pair b of a padded network output (the dict of RGMNetwork.forward)."""
        n, m = int(out["mask_src"][b].sum()), int(out["mask_tgt"][b].sum())
        return cls(C=out["C"][b, :n, :m].detach().float().cpu().numpy(),
                   src_nodes=out["src_nodes"][b].detach().cpu().numpy(),
                   tgt_nodes=out["tgt_nodes"][b].detach().cpu().numpy())

    def to_npz(self, path, meta: dict) -> None:
        """Write a sparse copy (entries >= CACHE_FLOOR) and ``meta`` (JSON-able) atomically; the
        temporary name is unique, so concurrent writers never mix their bytes."""
        rows, cols = np.nonzero(self.C >= CACHE_FLOOR)
        with atomic_write(path, "wb") as fh:
            np.savez_compressed(fh, rows=rows.astype(np.int32), cols=cols.astype(np.int32),
                                vals=self.C[rows, cols].astype(np.float32), shape=np.array(self.C.shape),
                                src_nodes=self.src_nodes, tgt_nodes=self.tgt_nodes, T_init=self.T_init,
                                passes=np.array(self.passes), pass_kept=np.array(self.pass_kept),
                                t_network=np.array(self.t_network), t_prealign=np.array(self.t_prealign),
                                meta=np.array(json.dumps(meta)), **PassEstimate.arrays(self.estimate))

    @classmethod
    def from_npz(cls, path) -> Tuple["PairOutput", dict]:
        """(PairOutput with the floored matrix, meta) from :meth:`to_npz`'s file."""
        try:
            with np.load(path, allow_pickle=False) as z:
                C = np.zeros(tuple(z["shape"]), dtype=np.float32)
                C[z["rows"], z["cols"]] = z["vals"]
                pair = cls(C=C, src_nodes=z["src_nodes"], tgt_nodes=z["tgt_nodes"], T_init=z["T_init"],
                           passes=int(z["passes"]), pass_kept=int(z["pass_kept"]),
                           t_network=float(z["t_network"]), t_prealign=float(z["t_prealign"]),
                           estimate=PassEstimate.from_arrays(z))
                return pair, json.loads(str(z["meta"]))
        except Exception as exc:
            raise ValueError(f"cache file {path} is unreadable ({exc}); delete it to recompute") from None


@dataclass
class PassEstimate:
    """A test-time pass's RANSAC: transform (4, 4) float64 or None (fewer than 3 matches), on the
    matches src_idx / tgt_idx (K,) int64 (Soft2Hard at the config's tau, every match, in score
    order), with ``seed``, scored on a ``device_type`` ('cpu' | 'cuda') device."""
    transform: Optional[np.ndarray]
    src_idx: np.ndarray
    tgt_idx: np.ndarray
    seed: int
    device_type: str

    @staticmethod
    def arrays(est: Optional["PassEstimate"]) -> dict:
        """to_npz's extra arrays (none without an estimate; an older cache has none either)."""
        if est is None:
            return {}
        return {"est_transform": np.full((4, 4), np.nan) if est.transform is None else est.transform,
                "est_src_idx": est.src_idx, "est_tgt_idx": est.tgt_idx, "est_seed": np.array(est.seed),
                "est_device": np.array(est.device_type)}

    @classmethod
    def from_arrays(cls, z) -> Optional["PassEstimate"]:
        if "est_transform" not in z.files:
            return None
        T = z["est_transform"]
        return cls(None if np.isnan(T).any() else T, z["est_src_idx"], z["est_tgt_idx"], int(z["est_seed"]),
                   str(z["est_device"]))

    def reusable_for(self, corr: "Correspondences", seed: int, device) -> bool:
        """True when RANSAC on ``corr`` with ``seed`` on ``device`` (same matching settings: the
        benchmark's cache identity holds them) repeats this one exactly: the same matches in the
        same order, the same seed, the same kind of device."""
        return (seed == self.seed and _device_type(device) == self.device_type
                and np.array_equal(corr.src_idx, self.src_idx) and np.array_equal(corr.tgt_idx, self.tgt_idx))


def _device_type(device) -> str:
    return torch.device("cpu" if device is None else device).type


@dataclass
class Correspondences:
    """Hard node correspondences sorted by score, descending: src (K, 3) and tgt (K, 3) float32
    metres, scores (K,) float64 (their C~ values), src_idx / tgt_idx (K,) int64 node indices."""
    src: np.ndarray
    tgt: np.ndarray
    scores: np.ndarray
    src_idx: np.ndarray
    tgt_idx: np.ndarray

    def __len__(self) -> int:
        return len(self.scores)

    def top(self, k: Optional[int]) -> "Correspondences":
        """The k best (all when k is None)."""
        if k is None:
            return self
        s = slice(0, int(k))
        return Correspondences(self.src[s], self.tgt[s], self.scores[s], self.src_idx[s], self.tgt_idx[s])


@dataclass
class Registration:
    """One registered pair: transform (4, 4) float64 mapping src into tgt (None: too few matches),
    the correspondences it came from, the network output, the voxelised clouds (N, 3) / (M, 3),
    the refinement applied ('none' | 'icp') and the estimate before it (None: failed; the field keeps
    its name from when RANSAC was the only estimator), the estimator that made it, and the Soft2Hard
    tau and top-k count (num_corr) the correspondences were chosen with."""
    transform: Optional[np.ndarray]
    correspondences: Correspondences
    pair: PairOutput
    src: np.ndarray
    tgt: np.ndarray
    refine: str = "none"
    ransac_transform: Optional[np.ndarray] = None
    estimator: str = "ransac"
    tau: Optional[float] = None
    num_corr: Optional[int] = None


def match(pair: PairOutput, cfg: MatchingConfig, tau: Optional[float] = None,
          top_k: Optional[int] = None) -> Correspondences:
    """Soft2Hard on the pair's matrix (tau from ``cfg`` unless given; pairs scoring below
    cfg.min_score dropped), then the ``top_k`` best. The same call serves the test-time
    pre-alignment and the final stage."""
    si, ti, scores = soft2hard(pair.C, cfg.tau if tau is None else tau, top_k=top_k, min_score=cfg.min_score)
    return Correspondences(pair.src_nodes[si], pair.tgt_nodes[ti], scores, si, ti)


def estimate(corr: Correspondences, cfg: MatchingConfig, seed: int,
             max_iteration: Optional[int] = None, device=None,
             estimator: Optional[str] = None) -> Optional[np.ndarray]:
    """The transform from ``corr``: (4, 4) float64 src -> tgt, or None when fewer than 3
    correspondences exist. ``estimator`` ('ransac' | 'sc2', default cfg.estimator): RANSAC with
    the config's backend and inlier distance (and iterations unless given), or SC2-PCR with
    cfg.sc2 (no random step: ``seed`` and ``max_iteration`` are RANSAC's only). ``device``: where
    the torch code runs, the model's device in the callers (None: CPU); the same seed draws the
    same RANSAC hypotheses on any device, so on CPU the result is what it always was."""
    estimator = cfg.estimator if estimator is None else estimator
    if estimator not in ESTIMATORS:
        raise ValueError(f"unknown estimator {estimator!r} (choose from {', '.join(ESTIMATORS)})")
    if len(corr) < 3:
        return None
    if estimator == "sc2":
        from rgm_scene.sc2 import sc2
        return sc2(corr.src, corr.tgt, cfg.sc2_params(), device=device)
    return ransac(corr.src, corr.tgt, distance=cfg.ransac_distance,
                  max_iteration=cfg.ransac_max_iteration if max_iteration is None else max_iteration,
                  seed=seed, backend=cfg.ransac_backend, device=device, torch_confidence=cfg.ransac_confidence)


def final_estimate(pair: PairOutput, corr: Correspondences, cfg: MatchingConfig, seed: int, device=None,
                   estimator: Optional[str] = None) -> Optional[np.ndarray]:
    """The final stage's transform from ``corr`` (chosen from ``pair``'s matrix), as :func:`estimate`
    makes it; the kept pass's guard already ran RANSAC (pair.estimate), and its result stands for
    the final estimate when that is RANSAC on the same input (PassEstimate.reusable_for)."""
    estimator = cfg.estimator if estimator is None else estimator
    if estimator == "ransac" and pair.estimate is not None and pair.estimate.reusable_for(corr, seed, device):
        return pair.estimate.transform
    return estimate(corr, cfg, seed, device=device, estimator=estimator)


def cloud_superpoints(model, points: np.ndarray, cfg: Config, device, build_on=None):
    """The backbone on one voxelised cloud (N, 3) float32 metres alone: (features (n, V), nodes
    (n, 3)) tensors on ``device``, its pyramid built on ``build_on`` (default ``device``)."""
    from rgm_scene.network import cloud_pyramid  # the network imports the model stack

    feats, nodes = model.superpoints(cloud_pyramid(points, cfg, device if build_on is None else build_on).to(device))
    return feats[0], nodes[0]


@torch.no_grad()
def network_pass(model, src: np.ndarray, tgt: np.ndarray, cfg: Config, device, batch=None,
                 tgt_side=None, src_side=None) -> PairOutput:
    """One forward pass on a voxelised pair, src (N, 3) and tgt (M, 3) float32 metres. ``batch``:
    their collated PairBatch when already built (by a loader worker); else it is built here, its
    pyramid on ``device``. ``tgt_side`` / ``src_side``: that cloud's superpoints (features, nodes)
    already computed (an earlier pass's PairOutput.tgt_side, or a fragment's cached pass-1 output);
    then only the other cloud goes through the backbone, alone (the backbone treats each cloud
    alone, so the features are the ones the stacked pair would give)."""
    from rgm_scene.network import collate_pairs  # the network imports the model stack

    t0 = time.perf_counter()
    if tgt_side is not None or src_side is not None:
        src_side = cloud_superpoints(model, src, cfg, device) if src_side is None else src_side
        tgt_side = cloud_superpoints(model, tgt, cfg, device) if tgt_side is None else tgt_side
        out = model.match([src_side[0]], [tgt_side[0]], [src_side[1]], [tgt_side[1]])
    else:
        if batch is None:
            batch = collate_pairs([{"src": src, "tgt": tgt}], cfg, device)
        out = model(batch.to(device))
    pair = PairOutput.from_batch(out, 0)
    pair.tgt_side = (out["tgt_feats"][0], out["tgt_nodes"][0])
    pair.src_side = (out["src_feats"][0], out["src_nodes"][0])
    pair.t_network = time.perf_counter() - t0
    return pair


def _pass1_sides(model, src, tgt, cfg: Config, device, superpoints, keys):
    """Pass 1's (src_side, tgt_side) from the SuperpointCache ``superpoints`` under ``keys``
    (src_key, tgt_key; None: computed, not stored), each missing one computed alone with its
    pyramid built on CPU, as the benchmark's loader builds the stacked pair's."""
    return tuple(superpoints.get_or_make(key, lambda x=x: cloud_superpoints(model, x, cfg, device, build_on="cpu"))
                 for x, key in zip((src, tgt), keys))


def moved_pass(model, src: np.ndarray, tgt: np.ndarray, T_start: np.ndarray, cfg: Config, device, batch=None,
               move: str = "src", **sides) -> PairOutput:
    """:func:`network_pass` on the pair posed by T_start (4, 4) float64, src -> tgt: src (N, 3)
    moved by T_start, or with ``move`` 'tgt' tgt (M, 3) moved by its inverse (the same relative
    pose, src seen as given); the moved cloud's nodes mapped back to its original frame, T_init
    T_start. ``sides``: network_pass's tgt_side / src_side (the unmoved cloud's)."""
    if move == "src":
        pair = network_pass(model, apply_transform(src, T_start), tgt, cfg, device, batch=batch, **sides)
        pair.src_nodes = apply_transform(pair.src_nodes, np.linalg.inv(T_start))
    else:
        pair = network_pass(model, src, apply_transform(tgt, np.linalg.inv(T_start)), cfg, device, batch=batch, **sides)
        pair.tgt_nodes = apply_transform(pair.tgt_nodes, T_start)
    pair.T_init = T_start
    return pair


def unmoved_side(m: MatchingConfig) -> str:
    """The network_pass keyword (and PairOutput attribute) of the superpoints of the cloud that
    ``m.moved_cloud`` leaves as given: a later pass reuses them."""
    return "tgt_side" if m.moved_cloud == "src" else "src_side"


def score_pass(pair: PairOutput, m: MatchingConfig, seed: int, device) -> Tuple[int, Optional[np.ndarray]]:
    """A pass's pre-alignment and guard score (see :func:`infer`): Soft2Hard at m.tau on every hard
    match, RANSAC (always, whatever m.estimator says) with ``seed``, stored as pair.estimate; returns
    (matches within m.ransac_distance under it, the estimate (4, 4) or None)."""
    corr = match(pair, m)
    T = estimate(corr, m, seed, device=device, estimator="ransac")
    pair.estimate = PassEstimate(T, corr.src_idx.astype(np.int64), corr.tgt_idx.astype(np.int64), int(seed),
                                 _device_type(device))
    return count_inliers(corr.src, corr.tgt, T, m.ransac_distance), T


def start_rotations(src: np.ndarray, tgt: np.ndarray, m: MatchingConfig) -> np.ndarray:
    """Pass 1's turns of src (H, 3, 3) float64, the identity first (src as given): the rotation
    group of order m.rotation_hypotheses, or with m.rotation_frame manhattan the identity and the
    24 Manhattan-frame hypotheses of the voxelised src (N, 3) and tgt (M, 3) metres."""
    if m.rotation_frame == "manhattan":
        turns = frame_hypotheses(src, tgt, m.frame_normal_radius, m.frame_angle_deg)
        return np.concatenate([np.eye(3)[None], turns])
    return rotation_group(m.rotation_hypotheses)


def beam_order(scores, beam: int) -> list:
    """The hypotheses (indices into pass 1's ``scores``, the identity 0) whose chains the later
    passes follow: the ``beam`` best (a tie: the earlier, the identity first), then the identity
    if it is not among them."""
    order = sorted(range(len(scores)), key=lambda h: (-scores[h], h))[:beam]
    return order + ([] if 0 in order else [0])


def pick_chain(beams: list, chain_scores: dict, margin: float) -> int:
    """The chain that stands: the best-scoring of ``beams`` (a tie: the earlier in beam order),
    unless it is not the identity's and scores under ``margin`` times the identity's. The input
    orientation is trusted until clearly beaten: at low overlap a wrong turn often scores close to
    the right one (docs/rotation_search.md)."""
    best = max(beams, key=lambda h: (chain_scores[h], -beams.index(h)))
    return 0 if best != 0 and chain_scores[best] < margin * chain_scores[0] else best


@torch.no_grad()
def infer(model, src: np.ndarray, tgt: np.ndarray, cfg: Config, device, seed: int = 0,
          batch=None, superpoints=None, keys=(None, None)) -> PairOutput:
    """The network with up to ``cfg.matching.test_time_iterations`` guarded passes on a voxelised
    pair (src (N, 3), tgt (M, 3) float32 metres).

    Pass 1 runs on src as given, each later pass on src moved by the kept pass's estimate (with
    ``matching.moved_cloud`` tgt, beyond the paper: on tgt moved by its inverse, src as given; so
    too the rotation hypotheses below). A pass's estimate is the pre-alignment's: Soft2Hard at the
    config's tau on every hard match (no top-k), then RANSAC (the config's backend, distance and
    iterations, ``seed``; RANSAC whatever matching.estimator says, so that the cache does not depend
    on it) on those matches with the moved cloud's nodes mapped back to its original frame. Its
    score: how many of those matches the estimate brings within matching.ransac_distance, counted
    in the original frames. The guard: a later pass replaces the kept one only if its score is at least the
    kept one's (a tie keeps the later pass, as the paper, which always keeps the last). A rejected
    pass ends the loop (a further pass would run on the same pre-alignment again), as does a kept
    pass with fewer than 3 hard matches (no estimate to pre-align with). With one iteration no
    estimate is made.

    Rotation hypotheses (``matching.rotation_hypotheses`` K > 1, beyond the paper): pass 1 runs K
    times, on src turned about its centroid by each element of the rotation group of order K (with
    ``rotation_frame`` manhattan: the identity, then the 24 Manhattan-frame turns of
    :func:`start_rotations`; the unmoved cloud's backbone runs once), each scored as above. The
    later passes then run as chains, one from each hypothesis of :func:`beam_order` (the
    ``rotation_beam`` best and the identity), each with its own guard, and :func:`pick_chain`
    chooses the chain whose kept pass is returned (its T_init the hypothesis's turn for a kept pass
    1). passes / pass_kept are that chain's.

    ``batch``: pass 1's PairBatch of (src, tgt) if it is already built (the benchmark's loader
    builds it beside the network); later passes always build theirs here, on ``device``, since
    they depend on the estimate before them. ``superpoints``: a fragment_cache.SuperpointCache;
    then pass 1 takes each cloud's backbone output from it under ``keys`` (src_key, tgt_key; None:
    computed, not stored) instead of running the stacked batch: the same numbers, bit for bit.

    Returns the kept pass's PairOutput (its src nodes in the original frame, its T_init, pass_kept
    1-based, passes run). The benchmark caches exactly this and re-runs Soft2Hard / top-k / RANSAC
    at its own tau and num_corr on the kept matrix: the guard chooses which pass's matrix (and
    T_init) is cached, not the final estimate.
    """
    model.eval()
    m = cfg.matching
    iters = m.test_time_iterations
    # pass 1's starting poses: each hypothesis about src's centroid (the identity first, so that
    # alone it is the plain pass 1); moved_cloud says which cloud takes the pose
    centre = np.asarray(src, np.float64).mean(axis=0)
    starts = [about_point(R, centre) for R in start_rotations(src, tgt, m)]
    scored = iters > 1 or len(starts) > 1   # a guard or a hypothesis choice needs each pass's estimate
    clock = {"network": 0.0, "prealign": 0.0}
    # a later pass or hypothesis moves one cloud only (matching.moved_cloud): the other's
    # superpoints are the first pass's
    fixed_name, fixed_side = unmoved_side(m), None

    def run(T_start: np.ndarray, first: bool):
        """One pass on the pair posed by T_start: (PairOutput, score, estimate T or None); without
        ``scored`` no estimate is made (score -1, T None)."""
        nonlocal fixed_side
        more = {fixed_name: fixed_side} if fixed_side is not None else {}
        t_sides = 0.0   # pass 1's cached or per-cloud backbone counts as network time
        if first and superpoints is not None:
            t0 = time.perf_counter()
            more = dict(zip(("src_side", "tgt_side"), _pass1_sides(model, src, tgt, cfg, device, superpoints, keys)))
            t_sides = time.perf_counter() - t0
        pair = moved_pass(model, src, tgt, T_start, cfg, device, batch=batch if first else None,
                          move=m.moved_cloud, **more)
        pair.t_network += t_sides
        fixed_side = getattr(pair, fixed_name)
        clock["network"] += pair.t_network
        if not scored:
            return pair, -1, None
        t0 = time.perf_counter()
        score, T = score_pass(pair, m, seed, device)
        clock["prealign"] += time.perf_counter() - t0
        return pair, score, T

    firsts = [run(T, h == 0) for h, T in enumerate(starts)]
    beams = beam_order([f[1] for f in firsts], m.rotation_beam)
    chains = {}
    for h in beams:
        chain_kept, chain_score, T = firsts[h]
        ran, pass_kept = 1, 1
        # T None: fewer than 3 hard matches, no estimate to pre-align with
        while ran < iters and T is not None:
            pair, score, T_next = run(T, False)
            ran += 1
            if score < chain_score:   # rejected: a further pass would repeat this one
                break
            chain_kept, chain_score, pass_kept, T = pair, score, ran, T_next
        chain_kept.passes, chain_kept.pass_kept = ran, pass_kept
        chains[h] = (chain_kept, chain_score)
    kept = chains[pick_chain(beams, {h: c[1] for h, c in chains.items()}, m.rotation_margin)][0]
    kept.t_network, kept.t_prealign = clock["network"], clock["prealign"]
    kept.tgt_side = kept.src_side = None   # tensors the callers do not need (and a loader must not pickle)
    return kept


def register(model, src_full: np.ndarray, tgt_full: np.ndarray, cfg: Config, device, seed: int = 0,
             tau: Optional[float] = None, num_corr: Optional[int] = None,
             refine: Optional[str] = None, estimator: Optional[str] = None) -> Registration:
    """The whole pipeline on one pair of raw clouds (N, 3) / (M, 3) metres, any float dtype.

    Each cloud is centred (in float64, so scans far from the origin keep their precision), voxelised
    at cfg.data.voxel_size, then inferred, matched (``num_corr`` defaults to the largest configured
    top-k), estimated (``estimator``: 'ransac' | 'sc2', default cfg.matching.estimator) and refined
    (``refine``: 'none' | 'icp', default cfg.matching.refine; ICP runs on the voxelised clouds from
    the estimate); the transform and every point returned are in the input frames."""
    refine = cfg.matching.refine if refine is None else refine
    if refine not in REFINEMENTS:  # before the network runs, not after
        raise ValueError(f"unknown refinement {refine!r} (choose from {', '.join(REFINEMENTS)})")
    estimator = cfg.matching.estimator if estimator is None else estimator
    if estimator not in ESTIMATORS:
        raise ValueError(f"unknown estimator {estimator!r} (choose from {', '.join(ESTIMATORS)})")
    src_full, tgt_full = check_cloud(src_full, "src"), check_cloud(tgt_full, "tgt")
    c_src, c_tgt = src_full.mean(axis=0), tgt_full.mean(axis=0)
    src, tgt = (_voxelized(x - c, cfg.data.voxel_size, name)
                for x, c, name in ((src_full, c_src, "src"), (tgt_full, c_tgt, "tgt")))
    for cloud, name in ((src, "src"), (tgt, "tgt")):
        check_superpoints(cloud, cfg, name)
    tau = check_tau(cfg.matching.tau if tau is None else tau)
    num_corr = max(cfg.matching.num_corr) if num_corr is None else int(num_corr)
    pair = infer(model, src, tgt, cfg, device, seed=seed)
    corr = match(pair, cfg.matching, tau=tau, top_k=num_corr)
    T_ransac = final_estimate(pair, corr, cfg.matching, seed, device, estimator)
    T = refine_transform(refine, src, tgt, T_ransac, cfg.matching, cfg.data.voxel_size)
    # Both map src - c_src onto tgt - c_tgt: back to the input frames.
    T_ransac, T = (None if X is None else _translation(c_tgt) @ X @ _translation(-c_src) for X in (T_ransac, T))
    corr.src, corr.tgt = corr.src + c_src, corr.tgt + c_tgt
    pair.src_nodes, pair.tgt_nodes = pair.src_nodes + c_src, pair.tgt_nodes + c_tgt
    pair.T_init = _translation(c_tgt) @ pair.T_init @ _translation(-c_src)
    return Registration(T, corr, pair, src + c_src, tgt + c_tgt, refine=refine, ransac_transform=T_ransac,
                        estimator=estimator, tau=tau, num_corr=num_corr)


def superpoint_count(points: np.ndarray, cfg: Config) -> int:
    """How many superpoints the backbone makes of one voxelised cloud (N, 3) float32 metres: the
    pyramid's grid subsampling down to the superpoint level, without the neighbour searches."""
    from kpconv.fcn import superpoint_level
    from kpconv.grid import grid_subsample

    b = cfg.backbone
    pts, lens = np.ascontiguousarray(points, dtype=np.float32), np.array([len(points)], dtype=np.int64)
    for level in range(1, superpoint_level(b) + 1):
        pts, lens = grid_subsample(pts, lens, b.first_subsampling_dl * 2 ** level)
    return int(lens[0])


def check_superpoints(points: np.ndarray, cfg: Config, name: str) -> None:
    """ValueError, before the network, when a voxelised cloud (N, 3) metres would make more than
    cfg.data.max_superpoints superpoints: the head's memory grows with their square."""
    n = superpoint_count(points, cfg)
    cap = cfg.data.max_superpoints
    if n > cap:
        raise ValueError(f"{name}: {n} superpoints, above the cap of {cap} (data.max_superpoints; a real "
                         f"3DMatch fragment gives 90-455): the cloud is likely not in metres (millimetres?) "
                         f"or far larger than an indoor scan; convert it to metres, or raise the cap with "
                         f"--max-superpoints")


def scan_warnings(points: np.ndarray, cfg: Config, name: str) -> list:
    """One-line warnings when a raw cloud (N, 3) does not look like the checkpoint's training data:
    millimetres instead of metres, or far sparser or denser than its voxel size."""
    from rgm_scene.spatial import kdtree

    out = []
    # the 1st-99th percentile span: a few far outliers must not make a metre scan look like millimetres
    extent = float(np.ptp(np.percentile(points, [1, 99], axis=0), axis=0).max()) if len(points) else 0.0
    if extent > 200.0:
        out.append(f"{name} spans {extent:.0f} units (1st-99th percentile): indoor scans in metres span "
                   f"1-20; is it in millimetres?")
    if len(points) >= 10:
        sample = points[np.random.default_rng(0).choice(len(points), min(len(points), 2000), replace=False)]
        spacing = float(np.median(kdtree(points).query(sample, k=2)[0][:, 1]))
        voxel = cfg.data.voxel_size
        if spacing > 4 * voxel:
            out.append(f"{name}: median point spacing {spacing:.3g} m is far sparser than the checkpoint's "
                       f"{voxel} m voxels; expect poor matches")
        elif 0 < spacing * 1000 < voxel:
            out.append(f"{name}: median point spacing {spacing:.3g} m is over 1000x finer than the "
                       f"checkpoint's {voxel} m voxels: check the units")
    return out


def _voxelized(points: np.ndarray, voxel_size: float, name: str) -> np.ndarray:
    try:
        return voxelize(points, voxel_size)
    except ValueError as exc:
        raise ValueError(f"{name}: {exc}") from None


def _translation(t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = t
    return T
