"""Typed configuration read from YAML.

Every section is a dataclass; loading checks that each key is known and each value has the
declared type, so a typo in a YAML file is an error naming the key instead of a silent default.
"""
from __future__ import annotations

import dataclasses
import math
import numbers
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import List, Optional

import yaml

from kpconv.config import FRAME_AXES, NEIGHBOR_BACKENDS
from kpconv.config import KPFCNConfig as BackboneConfig
from rgm_scene.rotation_groups import GROUP_ORDERS, MOVED_CLOUDS, ROTATION_FRAMES, check_group_order


class ConfigError(ValueError):
    """A configuration file or dict that does not match the schema."""


REFINEMENTS = ("none", "icp")
ESTIMATORS = ("ransac", "sc2")    # matching.estimator: RANSAC (the paper's) | SC2-PCR (rgm_scene.sc2)
# ICP's coarse-to-fine correspondence distances in input voxels, chosen on the SynthMatch val split
# (docs/results.md, "ICP refinement"): 2, 1, 0.5 voxels keep RANSAC's val RR and make its successes ~10x more
# precise. A first stage of 6 voxels (1.5 superpoint spacings) lost ~10 points of val RR on low
# overlap: that far out, ICP slides a right estimate onto another surface.
ICP_DISTANCE_VOXELS = (2.0, 1.0, 0.5)


def check_tau(tau, name: str = "tau") -> float:
    """The Soft2Hard confidence threshold as a float; ValueError unless a real number in [0, 1),
    the one rule (and message) of the config, the CLI, the benchmark and soft2hard."""
    if isinstance(tau, bool) or not isinstance(tau, numbers.Real) or not 0.0 <= float(tau) < 1.0:
        raise ValueError(f"{name} must be a number in [0, 1), got {tau!r}")
    return float(tau)


def icp_distances_m(voxels, voxel_size: float) -> List[float]:
    """ICP distances in input voxels (coarse to fine) as metres for clouds voxelised at
    ``voxel_size`` metres, rounded to the micrometre."""
    return [round(f * voxel_size, 6) for f in voxels]


def default_icp_distances(voxel_size: float) -> List[float]:
    """ICP_DISTANCE_VOXELS in metres for clouds voxelised at ``voxel_size`` metres."""
    return icp_distances_m(ICP_DISTANCE_VOXELS, voxel_size)


@dataclass
class HeadConfig:
    """RGM matching head (rgm_scene.model)."""
    in_dim: int = 528                 # must equal backbone.final_feats_dim
    hidden_dim: int = 528             # Q: node feature size inside the blocks
    num_heads: int = 4
    ff_dim: int = 1024
    num_blocks: int = 2               # L
    sinkhorn_iterations: int = 20
    # rpm: the paper's slack (ones, never normalised); ot: optimal transport with slack marginals
    # m and n (SuperGlue), a much stronger slack. See rgm_scene.model.graph_matching.sinkhorn.
    sinkhorn_slack: str = "rpm"


@dataclass
class LossConfig:
    type: str = "focal"               # focal | ce
    alpha: float = 0.25
    gamma: float = 2.0
    gt_match_radius: float = 0.15     # metres; mutual nearest superpoints closer than this match
    # The paper supervises the real n x m entries only; true adds the slack row and column, with
    # every unmatched node a slack positive.
    supervise_slack: bool = False
    # Metres (0 = off): unmatched node pairs closer than this under T_gt are left out of the loss,
    # neither positive nor negative, so nodes on the shared surface are not trained as non-matches.
    ignore_radius: float = 0.0
    # Optional InfoNCE on the backbone superpoint features of the gt matches (0 = off, the paper).
    # A training aid for small CPU runs: it feeds the backbone a direct signal while Sinkhorn is flat.
    feature_weight: float = 0.0
    feature_temperature: float = 0.1


@dataclass
class SC2Config:
    """SC2-PCR's settings (rgm_scene.sc2.SC2Params; defaults: the SC2-PCR paper's 3DMatch values)."""
    d_thr: float = 0.1                # metres: two correspondences are compatible below this length change
    inlier_distance: float = 0.1      # metres: a hypothesis's inliers
    seed_ratio: float = 0.2           # seeds: this fraction of the correspondences
    nms_radius: float = 0.1           # metres: a seed is its neighbourhood's best second-order score
    k1: int = 30                      # first-stage consensus set
    k2: int = 20                      # second-stage consensus set
    refine_iterations: int = 10       # reweighted SVD rounds on the winner's inliers


@dataclass
class MatchingConfig:
    tau: float = 0.7
    min_score: float = 0.0            # Soft2Hard drops Hungarian pairs whose C~ value is below this
    num_corr: List[int] = field(default_factory=lambda: [250, 500, 1000, 2500, 5000])
    ransac_backend: str = "torch"     # torch | open3d
    ransac_distance: float = 0.05     # metres
    ransac_max_iteration: int = 50000
    # Torch backend: adaptive termination at this confidence (the standard bound from the best
    # inlier ratio so far, ransac_max_iteration the cap); 1.0 = off, every hypothesis scored as the
    # published protocol does. The open3d backend keeps its own 0.999 criterion either way.
    ransac_confidence: float = 1.0
    test_time_iterations: int = 2
    # Beyond the paper: 1 (off) | 12 | 24 | 60. Pass 1 runs once per element of that rotation group
    # (src turned about its centroid), each scored by its estimate's RANSAC inliers, for a model
    # that registers only roughly aligned orientations (rgm_scene.rotation_groups). The later
    # test-time passes then follow each of the rotation_beam best hypotheses and the identity, and
    # the best chain's kept pass stands; another hypothesis's chain replaces the identity's (src as given)
    # only with rotation_margin times its score. A stored config without them: 1, 8 and 1.5.
    rotation_hypotheses: int = 1
    rotation_beam: int = 8
    rotation_margin: float = 1.5
    # Beyond the paper: none | manhattan. manhattan (with rotation_hypotheses 24): the hypotheses
    # after the identity are M_tgt G M_src^T for the 24 G of the octahedral group, M each cloud's
    # Manhattan frame (rgm_scene.manhattan: its normals within frame_normal_radius metres, axes
    # fitted to the normals within frame_angle_deg), so one is near the truth however the clouds
    # are turned. A stored config without them: none, 0.25 and 10.
    rotation_frame: str = "none"
    frame_normal_radius: float = 0.25
    frame_angle_deg: float = 10.0
    # src (the paper: pass 2 runs on src pre-aligned by pass 1's estimate) | tgt: the cloud that the
    # later test-time passes and the rotation hypotheses move; the network sees the other as given.
    # tgt keeps src in the orientation it was scanned in: the shipped model depends on the absolute
    # orientation, not only on the relative one (docs/rotation_search.md). A stored config without it: src.
    moved_cloud: str = "src"
    # Beyond the paper: ransac | sc2, the final estimate's estimator (the test-time pre-alignment
    # always uses RANSAC, so one inference cache serves both). A stored config without it: ransac.
    estimator: str = "ransac"
    sc2: SC2Config = field(default_factory=SC2Config)
    # Beyond the paper: none | icp (point-to-plane ICP from the RANSAC estimate, rgm_scene.refine).
    # The benchmark's method label decides it there (rgm vs rgm+icp), so the paper's figures stay apart.
    refine: str = "none"
    # Input voxels (data.voxel_size), coarse to fine: one ICP stage per distance, each from the
    # previous result; in voxels so that the schedule follows the model's resolution (Config.icp_distances).
    icp_distance_voxels: List[float] = field(default_factory=lambda: list(ICP_DISTANCE_VOXELS))
    icp_max_iteration: int = 30       # per stage

    def sc2_params(self):
        """matching.sc2 as rgm_scene.sc2.SC2Params, checked (ValueError naming the setting)."""
        from rgm_scene.sc2 import SC2Params  # torch: only when asked
        return SC2Params(**dataclasses.asdict(self.sc2)).check("matching.sc2")


ROTATION_SAMPLINGS = ("axis_angle", "so3", "yaw")


@dataclass
class AugmentConfig:
    rotation_deg: float = 360.0       # maximum rotation angle (uniform axis); 360 = full SO(3)
    # axis_angle: a uniform axis and an angle uniform in [0, rotation_deg] (reaches every rotation at
    # >= 180 but favours small angles over the Haar measure); so3: uniform over the rotation group
    # (needs rotation_deg 360), each cloud of a pair independently; yaw (beyond the paper): any turn
    # about the camera's vertical (y) axis, then axis_angle at rotation_deg (geometry.yaw_rotation).
    rotation_sampling: str = "axis_angle"
    noise_std: float = 0.005          # metres, Gaussian jitter per point
    scale_range: float = 0.0          # reserved: 0 keeps the scale exact


@dataclass
class DataConfig:
    root: str = "data/synthmatch"
    train_split: str = "train"
    val_split: str = "val"
    # pair lists (pkl, Predator or GeoTransformer format); null: <root>/<train_split>.pkl and
    # <root>/<val_split>.pkl. Relative paths are relative to the current folder.
    train_list: Optional[str] = None
    val_list: Optional[str] = None
    # Beyond the paper: a second training set mixed in (e.g. SynthMatch pairs into a real fold's;
    # rgm_scene.data.mixed), read from its own root; null: none. Its pair list (null:
    # <mix_root>/<train_split>.pkl) and a seeded subset of at most mix_max_pairs of its pairs (null:
    # all) set its share. Validation stays on the first set's val pairs.
    mix_root: Optional[str] = None
    mix_list: Optional[str] = None
    mix_max_pairs: Optional[int] = None
    voxel_size: float = 0.025
    max_points: int = 30000           # a random subset above this keeps memory bounded
    # rgm-register stops before the network above this many superpoints per cloud (the head's
    # attention is quadratic in them): the shipped model makes 90-455 on real 3DMatch fragments,
    # a scan in millimetres about 19000; --max-superpoints overrides it
    max_superpoints: int = 3000
    augment: AugmentConfig = field(default_factory=AugmentConfig)


@dataclass
class TrainConfig:
    optimizer: str = "sgd"            # sgd | adam
    lr: float = 1e-3
    momentum: float = 0.9
    nesterov: bool = True
    weight_decay: float = 1e-6
    milestones: List[int] = field(default_factory=lambda: [120, 140])
    lr_gamma: float = 0.2
    epochs: int = 200
    batch_size: int = 1
    max_steps_per_epoch: Optional[int] = None
    grad_clip: Optional[float] = None
    num_workers: int = 0              # DataLoader workers building batches (pyramids) beside the network
    hard_match_every: int = 10        # Soft2Hard + Hungarian inlier ratio every N steps (0: validation only)
    seed: int = 0
    deterministic: bool = True        # torch deterministic kernels: resumed runs replay bit for bit
    device: str = "auto"              # auto | cpu | cuda | cuda:N
    out_dir: str = "out/train"
    val_max_pairs: Optional[int] = 20
    # weights to start from (a checkpoint of the same architecture; fine-tuning), null = random init;
    # a resumed run takes its weights from last.pt instead
    init_from: Optional[str] = None
    # validation also on a rotated copy of the val pairs (each cloud turned by a seeded rotation
    # uniform over SO(3), fixed per pair), logged as val_*_rot: rotation robustness per epoch
    val_rotated: bool = False
    # a step whose gradients hold NaN or inf (the loss itself finite) is skipped and counted in the
    # epoch's log row (skipped_steps) instead of stopping the run; off: such a step is an error
    skip_nonfinite_grad: bool = False
    # each epoch's weights (after its validation), exported for inference (no optimiser), kept as
    # <out_dir>/epochs/step_<step>.pt, so the epoch that a stopping rule by val RR picks can be
    # scored; best.pt keeps the epoch of the lowest val loss only
    keep_epoch_weights: bool = False


@dataclass
class Config:
    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    head: HeadConfig = field(default_factory=HeadConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    matching: MatchingConfig = field(default_factory=MatchingConfig)
    data: DataConfig = field(default_factory=DataConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def icp_distances(self) -> List[float]:
        """matching.icp_distance_voxels in metres at data.voxel_size."""
        return icp_distances_m(self.matching.icp_distance_voxels, self.data.voxel_size)

    def validate(self, rgm: bool = True) -> "Config":
        """Check every value; ``rgm`` (a config that drives the RGM network, every use but an FPFH
        benchmark, whose voxel is its own) also requires data.voxel_size == backbone.first_subsampling_dl."""
        _check(self.loss.type in ("focal", "ce"), "loss.type", f"must be 'focal' or 'ce', got {self.loss.type!r}")
        _check(0.0 < self.loss.alpha < 1.0, "loss.alpha", "must be in (0, 1)")
        _check(self.loss.gamma >= 0.0, "loss.gamma", "must be >= 0")
        _check(self.loss.gt_match_radius > 0, "loss.gt_match_radius", "must be > 0")
        _check(self.loss.ignore_radius >= 0.0, "loss.ignore_radius", "must be >= 0 metres (0 = off)")
        _check(self.loss.feature_weight >= 0.0, "loss.feature_weight", "must be >= 0")
        _check(self.loss.feature_temperature > 0.0, "loss.feature_temperature", "must be > 0")
        _check(self.head.in_dim == self.backbone.final_feats_dim, "head.in_dim",
               f"must equal backbone.final_feats_dim ({self.backbone.final_feats_dim})")
        _check(self.head.hidden_dim % self.head.num_heads == 0, "head.hidden_dim",
               "must be divisible by head.num_heads")
        _check(self.head.num_blocks >= 1, "head.num_blocks", "must be >= 1")
        _check(self.head.sinkhorn_iterations >= 1, "head.sinkhorn_iterations", "must be >= 1")
        _check(self.head.sinkhorn_slack in ("rpm", "ot"), "head.sinkhorn_slack",
               f"must be 'rpm' or 'ot', got {self.head.sinkhorn_slack!r}")
        try:
            check_tau(self.matching.tau, "config key 'matching.tau'")
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
        _check(0.0 <= self.matching.min_score < 1.0, "matching.min_score", "must be in [0, 1)")
        _check(len(self.matching.num_corr) >= 1, "matching.num_corr", "must list at least one top-k count")
        _check(all(k > 0 for k in self.matching.num_corr), "matching.num_corr", "must be positive")
        _check(self.matching.ransac_backend in ("torch", "open3d"), "matching.ransac_backend",
               "must be 'torch' or 'open3d'")
        _check(self.matching.ransac_distance > 0, "matching.ransac_distance", "must be > 0")
        _check(self.matching.estimator in ESTIMATORS, "matching.estimator",
               f"must be one of {', '.join(ESTIMATORS)}, got {self.matching.estimator!r}")
        try:
            self.matching.sc2_params()
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
        _check(0.0 < self.matching.ransac_confidence <= 1.0, "matching.ransac_confidence",
               f"must be in (0, 1] (1 = off), got {self.matching.ransac_confidence!r}")
        _check(self.matching.test_time_iterations >= 1, "matching.test_time_iterations", "must be >= 1")
        _check(self.matching.rotation_hypotheses in GROUP_ORDERS, "matching.rotation_hypotheses",
               f"must be one of {', '.join(map(str, GROUP_ORDERS))} (1 = off), got {self.matching.rotation_hypotheses!r}")
        _check(self.matching.rotation_beam >= 1, "matching.rotation_beam", "must be >= 1")
        _check(self.matching.rotation_frame in ROTATION_FRAMES, "matching.rotation_frame",
               f"must be one of {', '.join(ROTATION_FRAMES)}, got {self.matching.rotation_frame!r}")
        _check(self.matching.rotation_frame == "none" or self.matching.rotation_hypotheses == 24,
               "matching.rotation_frame", "manhattan needs rotation_hypotheses 24 (the octahedral group: "
               f"a frame's axes have no names or signs), got {self.matching.rotation_hypotheses}")
        _check(self.matching.moved_cloud in MOVED_CLOUDS, "matching.moved_cloud",
               f"must be one of {', '.join(MOVED_CLOUDS)}, got {self.matching.moved_cloud!r}")
        _check(math.isfinite(self.matching.frame_normal_radius) and self.matching.frame_normal_radius > 0,
               "matching.frame_normal_radius", f"must be > 0 metres, got {self.matching.frame_normal_radius!r}")
        _check(0.0 < self.matching.frame_angle_deg < 45.0, "matching.frame_angle_deg",
               f"must be in (0, 45) degrees, got {self.matching.frame_angle_deg!r}")
        _check(math.isfinite(self.matching.rotation_margin) and self.matching.rotation_margin >= 1.0,
               "matching.rotation_margin", f"must be >= 1 (1: the best chain), got {self.matching.rotation_margin!r}")
        _check(self.matching.refine in REFINEMENTS, "matching.refine",
               f"must be one of {', '.join(REFINEMENTS)}, got {self.matching.refine!r}")
        d = self.matching.icp_distance_voxels
        _check(len(d) > 0, "matching.icp_distance_voxels", "must list at least one distance (input voxels)")
        _check(all(math.isfinite(v) and v > 0 for v in d), "matching.icp_distance_voxels",
               f"must be positive (input voxels), got {d}")
        _check(all(a >= b for a, b in zip(d, d[1:])), "matching.icp_distance_voxels",
               f"must run coarse to fine (non-increasing), got {d}")
        _check(self.matching.icp_max_iteration >= 1, "matching.icp_max_iteration", "must be >= 1")
        _check(self.backbone.first_subsampling_dl > 0, "backbone.first_subsampling_dl", "must be > 0")
        _check(self.backbone.norm in ("instance", "group", "batch"), "backbone.norm",
               "must be instance, group or batch")
        _check(self.backbone.neighbor_backend in NEIGHBOR_BACKENDS, "backbone.neighbor_backend",
               f"must be one of {', '.join(NEIGHBOR_BACKENDS)}, got {self.backbone.neighbor_backend!r}")
        fs = self.backbone.frame_context_sigma
        _check(fs is None or fs > 0, "backbone.frame_context_sigma", f"must be > 0 (metres) or null, got {fs!r}")
        _check(self.backbone.frame_axes in FRAME_AXES, "backbone.frame_axes",
               f"must be one of {', '.join(FRAME_AXES)}, got {self.backbone.frame_axes!r}")
        nl = self.backbone.neighbor_limits
        _check(nl is None or len(nl) == self.backbone.num_layers, "backbone.neighbor_limits",
               f"needs one limit per layer ({self.backbone.num_layers})")
        _check(self.data.voxel_size > 0, "data.voxel_size", "must be > 0")
        aug = self.data.augment
        _check(aug.rotation_sampling in ROTATION_SAMPLINGS, "data.augment.rotation_sampling",
               f"must be one of {', '.join(ROTATION_SAMPLINGS)}, got {aug.rotation_sampling!r}")
        _check(aug.rotation_sampling != "so3" or aug.rotation_deg == 360.0, "data.augment.rotation_deg",
               f"must be 360 with rotation_sampling so3 (it draws from the whole group), got {aug.rotation_deg}")
        if rgm:
            check_voxel_tie(self.data.voxel_size, self.backbone.first_subsampling_dl)
        _check(self.data.max_superpoints >= 1, "data.max_superpoints", "must be >= 1")
        for key in ("mix_list", "mix_max_pairs"):
            _check(getattr(self.data, key) is None or self.data.mix_root is not None, f"data.{key}",
                   "needs data.mix_root (the folder of the mixed-in pairs' fragments)")
        _check(self.data.mix_max_pairs is None or self.data.mix_max_pairs >= 1, "data.mix_max_pairs",
               "must be >= 1 (or null: every pair of the mix)")
        _check(self.train.optimizer in ("sgd", "adam"), "train.optimizer", "must be 'sgd' or 'adam'")
        _check(self.train.lr > 0, "train.lr", "must be > 0")
        _check(self.train.epochs >= 1, "train.epochs", "must be >= 1")
        _check(self.train.batch_size >= 1, "train.batch_size", "must be >= 1")
        _check(self.train.num_workers >= 0, "train.num_workers", "must be >= 0")
        _check(self.train.hard_match_every >= 0, "train.hard_match_every", "must be >= 0")
        return self


def check_voxel_tie(voxel_size: float, first_subsampling_dl: float, where: str = "") -> None:
    """The RGM network sees clouds voxelised at data.voxel_size through a pyramid whose first grid is
    backbone.first_subsampling_dl: one length written twice, so two values are an error naming both
    (``where`` says where each came from)."""
    if voxel_size != first_subsampling_dl:
        raise ConfigError(f"data.voxel_size ({voxel_size} m) and backbone.first_subsampling_dl "
                          f"({first_subsampling_dl} m) must be equal for the RGM methods{where}")


def _check(ok: bool, key: str, msg: str) -> None:
    if not ok:
        raise ConfigError(f"config key '{key}' {msg}")


def _coerce(value, tp, key: str, require_all: bool = False):
    """Check ``value`` against the annotation ``tp``; ints are accepted where floats are declared."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin is typing.Union:  # Optional[X]
        if value is None:
            return None
        inner = [a for a in args if a is not type(None)][0]
        return _coerce(value, inner, key, require_all)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"config key '{key}' must be a mapping, got {type(value).__name__}")
        return from_dict(tp, value, prefix=key + ".", require_all=require_all)
    if origin in (list, List):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"config key '{key}' must be a list, got {type(value).__name__}")
        return [_coerce(v, args[0], f"{key}[{i}]") for i, v in enumerate(value)]
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"config key '{key}' must be a number, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"config key '{key}' must be an integer, got {value!r}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"config key '{key}' must be true or false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"config key '{key}' must be a string, got {value!r}")
        return value
    raise ConfigError(f"config key '{key}': unsupported type {tp}")


def from_dict(cls, data: dict, prefix: str = "", require_all: bool = False):
    """Build dataclass ``cls`` from ``data``; unknown keys (and, if asked, missing ones) are errors."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(f"unknown config key '{prefix}{unknown[0]}' (known: {', '.join(sorted(names))})")
    if require_all:
        missing = sorted(names - set(data))
        if missing:
            raise ConfigError(f"missing config key '{prefix}{missing[0]}'")
    kwargs = {k: _coerce(v, hints[k], prefix + k, require_all) for k, v in data.items()}
    return cls(**kwargs)


# What a stored config written before a key existed meant by its absence: the values that
# reproduce the behaviour the checkpoint was trained and benchmarked with.
LEGACY_DEFAULTS = {
    "backbone": {"local_frames": False, "frame_context_sigma": 0.5, "frame_axes": "xyz"},
    "train": {"keep_epoch_weights": False},
    "head": {"sinkhorn_slack": "ot"},
    "loss": {"supervise_slack": True, "ignore_radius": 0.0},
    "matching": {"min_score": 0.0},
}


def upgrade_legacy(data: dict) -> dict:
    """A copy of a stored config dict (as in a checkpoint) with the keys of LEGACY_DEFAULTS that it
    lacks filled in with their legacy values, and the old matching.icp_distances (metres) turned
    into matching.icp_distance_voxels at its data.voxel_size (the same distances once scaled back;
    without either key the default voxels apply); keys it has are kept. For stored configs only:
    a YAML file (with its base chain) must spell out every key."""
    out = {k: dict(v) if isinstance(v, dict) else v for k, v in data.items()}
    for section, values in LEGACY_DEFAULTS.items():
        if isinstance(out.setdefault(section, {}), dict):
            for key, value in values.items():
                out[section].setdefault(key, value)
    # Checkpoints written while ICP's schedule was stored in metres (the shipped one among them).
    data_section = out.get("data")
    voxel = data_section.get("voxel_size") if isinstance(data_section, dict) else None
    matching = out["matching"]
    if isinstance(matching, dict) and "icp_distances" in matching:
        metres = matching.pop("icp_distances")
        if "icp_distance_voxels" in matching:
            raise ConfigError("matching has both icp_distances (metres, the old key) and icp_distance_voxels")
        if not (isinstance(voxel, (int, float)) and not isinstance(voxel, bool) and voxel > 0):
            raise ConfigError("matching.icp_distances (metres) needs a positive data.voxel_size to become "
                              "matching.icp_distance_voxels")
        if not isinstance(metres, list) or not all(isinstance(d, (int, float)) and not isinstance(d, bool)
                                                   for d in metres):
            raise ConfigError(f"matching.icp_distances must be a list of metres, got {metres!r}")
        # rounded to 1e-9 voxel so 0.13 m at 0.04 m reads 3.25, not 3.2500000000000004
        matching["icp_distance_voxels"] = [round(d / float(voxel), 9) for d in metres]
    return out


def _merge(base: dict, overrides: dict) -> None:
    """Write ``overrides`` into ``base`` key by key, into nested mappings too (data.augment)."""
    for key, value in overrides.items():
        if isinstance(value, dict) and isinstance(base.get(key), dict):
            _merge(base[key], value)
        else:
            base[key] = value


def parse_overrides(items) -> dict:
    """``section.key=value`` strings (``data.augment.noise_std=0`` for a nested key) as a
    load_config overrides dict; each value is read as YAML, as the config file is (0.3, ot, true,
    null, [1, 2]), and typed and checked by load_config like the file's own values."""
    out: dict = {}
    for item in items:
        key, sep, text = item.partition("=")
        parts = key.strip().split(".")
        if not sep or len(parts) < 2 or not all(parts):
            raise ConfigError(f"override {item!r}: expected section.key=value, e.g. loss.ignore_radius=0.15")
        try:
            value = yaml.safe_load(text)
        except yaml.YAMLError as exc:
            raise ConfigError(f"override {item!r}: the value is not valid YAML ({exc})") from None
        node = out
        for part in parts[:-1]:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ConfigError(f"override {item!r}: {part} is set to a value by another override")
        node[parts[-1]] = value
    return out


def with_matching(cfg: Config, **changes) -> Config:
    """``cfg`` with the matching settings ``changes`` (keyword = MatchingConfig field) replaced."""
    return dataclasses.replace(cfg, matching=dataclasses.replace(cfg.matching, **changes))


def check_rotation_args(hypotheses: Optional[int], frame: Optional[str], moved: Optional[str] = None,
                        names=("--rotation-hypotheses", "--rotation-frame", "--moved-cloud")) -> None:
    """ValueError naming the argument (``names``: the three as the caller spells them) unless the
    rotation hypotheses (None or one of GROUP_ORDERS), the rotation frame (None or one of
    ROTATION_FRAMES) and the moved cloud (None or one of MOVED_CLOUDS) are known and can go
    together: manhattan needs 24."""
    if hypotheses is not None:
        check_group_order(hypotheses, names[0])
    if frame is not None and frame not in ROTATION_FRAMES:
        raise ValueError(f"{names[1]} must be one of {', '.join(ROTATION_FRAMES)}, got {frame!r}")
    if frame == "manhattan" and hypotheses not in (None, 24):
        raise ValueError(f"{names[1]} manhattan needs {names[0]} 24 (the octahedral group), got {hypotheses}")
    if moved is not None and moved not in MOVED_CLOUDS:
        raise ValueError(f"{names[2]} must be one of {', '.join(MOVED_CLOUDS)}, got {moved!r}")


def with_rotation_search(cfg: Config, hypotheses: Optional[int] = None, frame: Optional[str] = None,
                         moved: Optional[str] = None) -> Config:
    """``cfg`` with --rotation-hypotheses / --rotation-frame / --moved-cloud (None: the config's)
    in its matching section; manhattan without hypotheses brings the 24 it needs. ValueError naming
    the flags when the result pairs manhattan with another group (a config's frame, another flag's
    order)."""
    check_rotation_args(hypotheses, frame, moved)
    changes = {} if hypotheses is None else {"rotation_hypotheses": int(hypotheses)}
    if moved is not None:
        changes["moved_cloud"] = moved
    if frame is not None:
        changes["rotation_frame"] = frame
        if frame == "manhattan" and hypotheses is None:
            changes["rotation_hypotheses"] = 24
    out = with_matching(cfg, **changes)
    m = out.matching
    if m.rotation_frame == "manhattan" and m.rotation_hypotheses != 24:
        raise ValueError(f"matching.rotation_frame manhattan needs 24 rotation hypotheses, got "
                         f"{m.rotation_hypotheses} (--rotation-hypotheses 24, or --rotation-frame none)")
    return out


BASE_KEY = "base"   # a config file may name the file it changes; its own values win


def _read_mapping(path: Path) -> dict:
    if not path.is_file():
        raise ConfigError(f"config file not found: {path}")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        raise ConfigError(f"config file {path} is not valid YAML: {exc}") from exc
    if not isinstance(data, dict):
        raise ConfigError(f"config file {path} must hold a mapping at the top level")
    return data


def read_config_dict(path, _chain: tuple = ()) -> dict:
    """The YAML mapping of config file ``path`` with its ``base:`` chain resolved: ``base`` (a path
    relative to the file) names another config file, read the same way; this file's sections are
    merged into it key by key (nested sections too, a list replaces a list). So a variant states
    only what it changes, and the result must still hold every key. ConfigError for a missing or
    cyclic base, or a base that is not a path."""
    path = Path(path)
    data = _read_mapping(path)
    if BASE_KEY not in data:
        return data
    base = data.pop(BASE_KEY)
    if not isinstance(base, str) or not base.strip():
        raise ConfigError(f"{path}: {BASE_KEY} must be the path of another config file (relative to "
                          f"this one), got {base!r}")
    base_path = path.parent / base
    chain = _chain + (path.resolve(),)
    if base_path.resolve() in chain:
        raise ConfigError(f"{path}: {BASE_KEY} {base} leads back to {base_path.resolve().name} (a cycle)")
    if not base_path.is_file():
        raise ConfigError(f"{path}: {BASE_KEY} config file not found: {base_path}")
    merged = read_config_dict(base_path, chain)
    _merge(merged, data)
    return merged


def load_config(path, overrides: Optional[dict] = None, rgm: bool = True) -> Config:
    """Read a YAML file (and its ``base:`` chain, :func:`read_config_dict`) into a validated
    :class:`Config`; every section and key must be present once the chain is merged.
    ``overrides`` ({section: {key: value}}, nested for nested sections) replace the file's values.
    ``rgm``: see :meth:`Config.validate` (False only for a config that drives FPFH alone)."""
    path = Path(path)
    data = read_config_dict(path)
    _merge(data, overrides or {})
    matching = data.get("matching")
    if isinstance(matching, dict) and "icp_distances" in matching:
        raise ConfigError(f"{path}: matching.icp_distances (metres) is now matching.icp_distance_voxels, in "
                          f"input voxels (data.voxel_size): e.g. [2, 1, 0.5] for [0.1, 0.05, 0.025] m at 0.05 m")
    try:
        return from_dict(Config, data, require_all=True).validate(rgm)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None


def to_dict(cfg) -> dict:
    return dataclasses.asdict(cfg)


def flat_keys(d: dict, prefix: str = "") -> dict:
    """A nested config dict as {"section.key": value} (nested sections too: "data.augment.noise_std")."""
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(flat_keys(v, f"{prefix}{k}."))
        else:
            out[prefix + k] = v
    return out
