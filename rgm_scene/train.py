"""Training: ``rgm-train --config configs/synthmatch.yaml`` (one process), or
``torchrun --nproc_per_node G -m rgm_scene.cli train --config ...`` (DDP).

Every random choice derives from ``train.seed`` and the epoch, and a checkpoint stores the position
inside the epoch (and the figures of its batches so far), so a resumed run replays exactly the
batches an uninterrupted run would see and logs the same epoch figures.
"""
from __future__ import annotations

import functools
import json
import logging
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, List, Optional

import numpy as np
import torch
from tqdm import tqdm

from rgm_scene.atomic import atomic_write
from rgm_scene.checkpoint import (config_from_checkpoint, inference_payload, load_checkpoint, load_model_weights,
                                  save_checkpoint)
from rgm_scene.config import Config, MatchingConfig, flat_keys, to_dict
from rgm_scene.data.mixed import MixedPairs, mix_subset
from rgm_scene.data.threedmatch import PairDataset, load_pair_list
from rgm_scene.logs import bar_disable
from rgm_scene.loss import batch_targets, feature_loss, matching_loss
from rgm_scene.metrics import inlier_ratio
from rgm_scene.network import RGMNetwork, collate_pairs
from rgm_scene.pipeline import PairOutput, match
from rgm_scene.runtime import dist_info, finish_distributed, init_distributed, loader_options, resolve_device
from rgm_scene.validation import rotated_val_set, validate

_log = logging.getLogger(__name__)


def total_loss(out: dict, gt, valid, corrs, cfg: Config):
    """(total, matching loss, feature loss or None): the loss on C~ plus, when
    cfg.loss.feature_weight > 0, the weighted InfoNCE on backbone superpoints (mean over pairs)."""
    match = matching_loss(out["log_C"][-1], gt, cfg.loss, valid_mask=valid)
    if cfg.loss.feature_weight <= 0:
        return match, match, None
    feat = sum(feature_loss(fs, ft, c, cfg.loss.feature_temperature)
               for fs, ft, c in zip(out["src_feats"], out["tgt_feats"], corrs)) / len(corrs)
    return match + cfg.loss.feature_weight * feat, match, feat


def hard_match_inlier_ratio(out: dict, transforms, cfg: MatchingConfig) -> List[float]:
    """Per pair of a network output: the protocol's inlier ratio (0.10 m) of its Soft2Hard matches."""
    return [inlier_ratio(*_hard(out, b, cfg), T) for b, T in enumerate(transforms)]


def _hard(out: dict, b: int, cfg: MatchingConfig):
    corr = match(PairOutput.from_batch(out, b), cfg)
    return corr.src, corr.tgt


def epoch_indices(n: int, seed: int, epoch: int, rank: int, world: int) -> List[int]:
    """The seeded shuffle of one epoch, this rank's equal share (the remainder is dropped)."""
    perm = np.random.default_rng([seed, epoch]).permutation(n)
    per_rank = n // world
    return perm[rank::world][:per_rank].tolist()


def make_optimizer(cfg: Config, params):
    t = cfg.train
    if t.optimizer == "sgd":
        opt = torch.optim.SGD(params, lr=t.lr, momentum=t.momentum, nesterov=t.nesterov and t.momentum > 0,
                              weight_decay=t.weight_decay)
    else:
        opt = torch.optim.Adam(params, lr=t.lr, weight_decay=t.weight_decay)
    sched = torch.optim.lr_scheduler.MultiStepLR(opt, milestones=t.milestones, gamma=t.lr_gamma)
    return opt, sched


def _datasets(cfg: Config):
    root = Path(cfg.data.root)
    mix_root = None if cfg.data.mix_root is None else Path(cfg.data.mix_root)
    for folder in (root, mix_root):
        if folder is not None and not folder.is_dir():
            raise FileNotFoundError(f"data root not found: {folder} (generate SynthMatch with "
                                    f"'python -m rgm_scene.synthmatch --root {folder} --split train')")

    def records(split, listed, base=root):
        path = Path(listed) if listed else base / f"{split}.pkl"
        if not path.is_file():
            raise FileNotFoundError(f"pair list not found: {path}")
        return load_pair_list(path)
    train = PairDataset(records(cfg.data.train_split, cfg.data.train_list), root, voxel_size=cfg.data.voxel_size,
                        augment=cfg.data.augment, seed=cfg.train.seed, max_points=cfg.data.max_points)
    if mix_root is not None:
        mixed = mix_subset(records(cfg.data.train_split, cfg.data.mix_list, mix_root), cfg.data.mix_max_pairs,
                           cfg.train.seed)
        # its own seed: the mix's pair k is not augmented like the first set's pair k
        train = MixedPairs(train, PairDataset(mixed, mix_root, voxel_size=cfg.data.voxel_size,
                                              augment=cfg.data.augment, seed=cfg.train.seed + 1,
                                              max_points=cfg.data.max_points))
    val_records = records(cfg.data.val_split, cfg.data.val_list)
    if cfg.train.val_max_pairs is not None:
        val_records = val_records[: cfg.train.val_max_pairs]
    val = PairDataset(val_records, root, voxel_size=cfg.data.voxel_size, augment=None,
                      seed=cfg.train.seed, max_points=cfg.data.max_points)
    return train, val


@dataclass
class TrainState:
    """Everything a run carries from step to step; ``net`` is ``model`` wrapped for DDP when world > 1.
    (epoch, batch_in_epoch) is the next batch to run, so a checkpoint resumes exactly there."""
    model: torch.nn.Module
    net: torch.nn.Module
    optimizer: torch.optim.Optimizer
    scheduler: object
    device: torch.device
    rank: int = 0
    world: int = 1
    epoch: int = 0
    batch_in_epoch: int = 0
    step: int = 0
    history: list = field(default_factory=list)
    # figures of the current epoch's batches so far: loss, feature_loss, inlier_ratio lists, seconds
    partial: dict = field(default_factory=dict)
    # the scenes of the training pairs, stored with the weights: a benchmark can then refuse to
    # score a checkpoint on pairs of a scene it was trained on
    trained_scenes: list = field(default_factory=list)

    def checkpoint_payload(self, cfg: Config) -> dict:
        return {"model": self.model.state_dict(), "optimizer": self.optimizer.state_dict(),
                "scheduler": self.scheduler.state_dict(), "epoch": self.epoch,
                "batch_in_epoch": self.batch_in_epoch, "step": self.step, "config": to_dict(cfg),
                "history": self.history, "epoch_partial": self.partial,
                "trained_scenes": list(self.trained_scenes)}


# Config keys a resumed run may change, because the steps it replays and the figures it logs stay
# the same: more epochs extend the schedule, the device, the worker count (tested) and the neighbour
# backend (the same tables from each) only move the same run, and a moved out dir or data root (the
# same files elsewhere: a session that regenerates the seeded data in another folder) is the same run;
# skipping non-finite-gradient steps changes nothing up to the step the run would have stopped at,
# and keeping each epoch's weights only writes more files.
# Any other change would mix two runs in one folder.
RESUME_MAY_CHANGE = ("train.epochs", "train.device", "train.num_workers", "train.out_dir",
                     "backbone.neighbor_backend", "train.skip_nonfinite_grad", "data.root", "data.mix_root",
                     "train.keep_epoch_weights")
# The checkpoint a run started from is read at its first step only, so a resumed run may name it at a
# new path (the shipped width-16 file was renamed when width 32 replaced it), but not drop or add one:
# from scratch and fine-tuned are two runs.
RESUME_MAY_MOVE = ("train.init_from",)


def resume_config_changes(ckpt: dict, cfg: Config, path="checkpoint") -> List[str]:
    """'key: stored -> new' for every config key, outside RESUME_MAY_CHANGE, on which ``cfg``
    differs from the config stored in a training checkpoint (with its legacy keys filled in)."""
    old = flat_keys(to_dict(config_from_checkpoint(ckpt, path)))
    new = flat_keys(to_dict(cfg))
    return [f"{k}: {old.get(k)!r} -> {new.get(k)!r}" for k in sorted(set(old) | set(new))
            if k not in RESUME_MAY_CHANGE and old.get(k) != new.get(k)
            and not (k in RESUME_MAY_MOVE and old.get(k) is not None and new.get(k) is not None)]


def init_weights(model: torch.nn.Module, path, device, cfg: Optional[Config] = None) -> None:
    """Load the weights of checkpoint ``path`` into ``model`` (fine-tuning); the checkpoint must be of
    the same architecture (a mismatch names the first tensor), and, given the run's cfg, of the same
    backbone.local_frames, and with them the same frame_context_sigma and frame_axes (no tensor
    tells these apart, but their weights read offsets in other axes). Its optimiser state is not used."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"train.init_from: checkpoint not found: {path}")
    ckpt = load_checkpoint(path, map_location=device)
    if cfg is not None:
        stored = config_from_checkpoint(ckpt, path).backbone
        have = stored.local_frames
        if have != cfg.backbone.local_frames:
            raise ValueError(f"train.init_from: {path} was trained with backbone.local_frames: {str(have).lower()}, "
                             f"this config has {str(cfg.backbone.local_frames).lower()}")
        for key in ("frame_context_sigma", "frame_axes") if have else ():
            if getattr(stored, key) != getattr(cfg.backbone, key):
                raise ValueError(f"train.init_from: {path} was trained with backbone.{key}: "
                                 f"{getattr(stored, key)}, this config has {getattr(cfg.backbone, key)}")
    load_model_weights(model, ckpt, path)


def start_state(cfg: Config, resume: bool, log: Callable[[str], None]) -> TrainState:
    """Seeded model and optimiser on this rank's device, restored from <out_dir>/last.pt on resume."""
    device = init_distributed(resolve_device(cfg.train.device))
    rank, world = dist_info()
    torch.manual_seed(cfg.train.seed)
    if cfg.train.deterministic:
        # warn_only: a CUDA op without a deterministic kernel warns instead of stopping training.
        torch.use_deterministic_algorithms(True, warn_only=True)
    model = RGMNetwork(cfg).to(device)
    opt, sched = make_optimizer(cfg, model.parameters())
    state = TrainState(model=model, net=model, optimizer=opt, scheduler=sched, device=device,
                       rank=rank, world=world)
    ckpt_path = Path(cfg.train.out_dir) / "last.pt"
    if resume and ckpt_path.is_file():
        ckpt = load_checkpoint(ckpt_path, map_location=device)
        changes = resume_config_changes(ckpt, cfg, ckpt_path)
        if changes:
            raise ValueError(f"{ckpt_path} was trained with another config ({'; '.join(changes)}); resume it "
                             f"with the config it was trained with, pass --overwrite to start afresh, or "
                             f"choose another --out-dir")
        load_model_weights(model, ckpt, ckpt_path)
        opt.load_state_dict(ckpt["optimizer"])
        sched.load_state_dict(ckpt["scheduler"])
        state.epoch, state.batch_in_epoch, state.step = ckpt["epoch"], ckpt["batch_in_epoch"], ckpt["step"]
        state.history = list(ckpt.get("history", []))
        state.partial = dict(ckpt.get("epoch_partial", {}))
        if rank == 0:
            log(f"resumed from {ckpt_path} at epoch {state.epoch}, batch {state.batch_in_epoch}, step {state.step}")
    elif resume and rank == 0:
        log(f"--resume: no checkpoint at {ckpt_path}, starting a new run")
    if not (resume and ckpt_path.is_file()) and cfg.train.init_from:
        init_weights(model, cfg.train.init_from, device, cfg)
        if rank == 0:
            log(f"weights initialised from {cfg.train.init_from}")
    if world > 1:
        state.net = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[device.index] if device.type == "cuda" else None)
    return state


class EpochItems(torch.utils.data.Dataset):
    """A PairDataset indexed by (epoch, index): workers that live across epochs need no set_epoch."""

    def __init__(self, dataset: PairDataset):
        self.dataset = dataset

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, key) -> dict:
        epoch, index = key
        return self.dataset.item(index, epoch)


class EpochBatches:
    """The batch sampler of the training loader: the rest of the current epoch's batches of
    (epoch, index) keys, set before each epoch (it runs in the main process, workers follow)."""

    def __init__(self):
        self.batches: List[list] = []

    def set(self, epoch: int, batches: List[List[int]]) -> None:
        self.batches = [[(epoch, i) for i in b] for b in batches]

    def __iter__(self):
        return iter(list(self.batches))

    def __len__(self) -> int:
        return len(self.batches)


def _collate_cpu(items, cfg: Config):
    return collate_pairs(items, cfg, "cpu")


def make_loader(train_set: PairDataset, cfg: Config):
    """(DataLoader, its EpochBatches): batches (pyramids included) built on CPU by
    cfg.train.num_workers spawned workers (in this process for 0), in order, so a run is the same
    whatever the worker count."""
    sampler = EpochBatches()
    loader = torch.utils.data.DataLoader(EpochItems(train_set), batch_sampler=sampler,
                                         collate_fn=functools.partial(_collate_cpu, cfg=cfg),
                                         **loader_options(cfg.train.num_workers, persistent=True))
    return loader, sampler


def train_step(state: TrainState, batch, cfg: Config) -> dict:
    """One optimiser step on a collated PairBatch; returns the step's figures (the hard-match inlier
    ratios only every cfg.train.hard_match_every steps: Soft2Hard's Hungarian is not free)."""
    every = cfg.train.hard_match_every
    sample = every > 0 and state.step % every == 0
    batch = batch.to(state.device)
    out = state.net(batch)
    gt, valid, corrs = batch_targets(out, batch.transforms, cfg.loss.gt_match_radius, cfg.loss.ignore_radius)
    loss, match_loss, feat_loss = total_loss(out, gt, valid, corrs, cfg)
    if not torch.isfinite(loss):
        raise FloatingPointError(f"non-finite loss at epoch {state.epoch}, step {state.step}")
    state.optimizer.zero_grad(set_to_none=True)
    loss.backward()
    # one device sync for the whole model, not one per parameter (this runs every step)
    grads = [p.grad for p in state.model.parameters() if p.grad is not None]
    finite = not grads or bool(torch.stack([torch.isfinite(g).all() for g in grads]).all())
    if not finite and not cfg.train.skip_nonfinite_grad:
        raise FloatingPointError(f"non-finite gradient at epoch {state.epoch}, step {state.step} (the loss "
                                 f"is finite; train.skip_nonfinite_grad skips such steps)")
    if finite:
        if cfg.train.grad_clip is not None:
            torch.nn.utils.clip_grad_norm_(state.model.parameters(), cfg.train.grad_clip)
        state.optimizer.step()
    else:  # the poisoned gradients are dropped by the next step's zero_grad
        _log.warning(f"non-finite gradient at epoch {state.epoch}, step {state.step}: step skipped")
    state.step += 1
    return {"skipped": not finite, "loss": float(match_loss.detach()),
            "feature_loss": None if feat_loss is None else float(feat_loss.detach()),
            "inlier_ratios": hard_match_inlier_ratio(out, batch.transforms, cfg.matching) if sample else []}


def train_epoch(state: TrainState, train_set, cfg: Config, max_steps: Optional[int],
                progress: bool, loader=None) -> Optional[dict]:
    """Run the rest of epoch ``state.epoch``; the epoch's figures, or None when ``max_steps`` cut
    it short (state then points at the next batch). ``loader``: make_loader's pair (one is made
    when None)."""
    loader, sampler = loader or make_loader(train_set, cfg)
    indices = epoch_indices(len(train_set), cfg.train.seed, state.epoch, state.rank, state.world)
    bsz = cfg.train.batch_size
    batches = [indices[k:k + bsz] for k in range(0, len(indices), bsz)]
    if cfg.train.max_steps_per_epoch is not None:
        batches = batches[: cfg.train.max_steps_per_epoch]
    t0 = time.time()
    part = state.partial
    losses, feat_losses, irs = (part.setdefault(k, []) for k in ("loss", "feature_loss", "inlier_ratio"))
    seconds_before = part.get("seconds", 0.0)
    end = len(batches)
    if max_steps is not None:  # no batch beyond the last step is prepared
        end = min(end, state.batch_in_epoch + max_steps - state.step)
    sampler.set(state.epoch, batches[state.batch_in_epoch:end])
    bar = tqdm(zip(range(state.batch_in_epoch, end), loader), desc=f"epoch {state.epoch}",
               total=end - state.batch_in_epoch, disable=bar_disable(progress and state.rank == 0), leave=False)
    for b, batch in bar:
        fig = train_step(state, batch, cfg)
        state.batch_in_epoch = b + 1
        losses.append(fig["loss"])
        if fig["feature_loss"] is not None:
            feat_losses.append(fig["feature_loss"])
        irs.extend(fig["inlier_ratios"])
        part["skipped_steps"] = part.get("skipped_steps", 0) + int(fig["skipped"])
        bar.set_postfix(loss=f"{losses[-1]:.4f}")
        part["seconds"] = seconds_before + time.time() - t0
        if max_steps is not None and state.step >= max_steps and b + 1 < len(batches):
            return None
    row = {"epoch": state.epoch, "step": state.step, "loss": float(np.mean(losses)) if losses else math.nan,
           "inlier_ratio": float(np.mean(irs)) if irs else math.nan,
           "lr": state.optimizer.param_groups[0]["lr"], "seconds": round(part.get("seconds", 0.0), 2)}
    if feat_losses:
        row["feature_loss"] = float(np.mean(feat_losses))
    if part.get("skipped_steps"):
        row["skipped_steps"] = part["skipped_steps"]
    state.scheduler.step()
    state.epoch, state.batch_in_epoch, state.partial = state.epoch + 1, 0, {}
    return row


RUN_FILES = ("last.pt", "best.pt", "train_log.jsonl")   # what a run leaves in its out dir
EPOCHS_DIR = "epochs"   # with train.keep_epoch_weights: each validated epoch's weights, step_<step>.pt


def is_best_epoch(history: List[dict]) -> bool:
    """Whether the last row of ``history`` has the lowest finite val_loss of all its rows (strictly
    below every earlier one); False without a finite val_loss (no val split, or a diverged run)."""
    if not history or not math.isfinite(history[-1].get("val_loss", math.nan)):
        return False
    return all(history[-1]["val_loss"] < h["val_loss"] for h in history[:-1]
               if math.isfinite(h.get("val_loss", math.nan)))


def prepare_out_dir(out_dir: Path, resume: bool, overwrite: bool, delete: bool = True) -> None:
    """An earlier run's files (RUN_FILES) are continued (resume), removed (overwrite; by the
    process that may ``delete``), or the run is refused: a new run never mixes into old files."""
    old = [p for p in (out_dir / name for name in RUN_FILES) if p.exists()]
    epochs = sorted((out_dir / EPOCHS_DIR).glob("step_*.pt"))
    if epochs:
        old.append(out_dir / EPOCHS_DIR)
    if not old or resume:
        return
    if not overwrite:
        raise ValueError(f"{out_dir} holds an earlier run ({', '.join(p.name for p in old)}); pass --resume "
                         f"to continue it, --overwrite to start afresh, or choose another --out-dir")
    for p in old if delete else ():
        if p.name == EPOCHS_DIR:
            for f in epochs:
                f.unlink(missing_ok=True)
        else:
            p.unlink(missing_ok=True)


def trim_past_resume_point(out_dir: Path, history: List[dict], step: int, log: Callable[[str], None]) -> None:
    """Drop what a stopped run wrote after its last.pt (the epoch's log line and kept weights come
    first): log lines past ``history`` and kept epochs past ``step``, so the resumed run does not
    log an epoch twice or keep a stale epoch file beside the one it writes again."""
    log_path = out_dir / "train_log.jsonl"
    lines = log_path.read_text().splitlines(keepends=True) if log_path.is_file() else []
    if len(lines) > len(history):
        with atomic_write(log_path, "w") as fh:   # replaced whole: a stop here loses no line
            fh.write("".join(lines[:len(history)]))
        log(f"resume: dropped {len(lines) - len(history)} line(s) of {log_path} written after last.pt")
    stale = [p for p in (out_dir / EPOCHS_DIR).glob("step_*.pt")
             if p.stem[len("step_"):].isdigit() and int(p.stem[len("step_"):]) > step]
    for p in stale:
        p.unlink()
    if stale:
        log(f"resume: removed kept epoch(s) past step {step}: {', '.join(sorted(p.name for p in stale))}")


def train(cfg: Config, resume: bool = False, max_steps: Optional[int] = None,
          log: Callable[[str], None] = _log.info, progress: bool = True, overwrite: bool = False) -> dict:
    """Train from ``cfg``; returns the per-epoch history, the step count, the checkpoint path and the
    final TrainState. Checkpoints (last.pt, and best.pt: the resumable state of the epoch with the
    lowest val_loss so far, so a run that later diverges can still be exported from its best
    epoch) and train_log.jsonl go to ``cfg.train.out_dir``; an out
    dir holding an earlier run needs ``resume`` or ``overwrite``, and ``resume`` refuses a run
    trained with another config (keys outside RESUME_MAY_CHANGE). Resuming a finished run (every
    epoch done, or ``max_steps`` reached) trains nothing and returns its stored history. One line
    per epoch goes to ``log`` (default: this module's logger, INFO); ``progress``: tqdm bars over
    the epoch and validation."""
    if max_steps is not None and (int(max_steps) != max_steps or max_steps < 1):
        raise ValueError(f"max_steps must be a positive integer, got {max_steps!r}")
    out_dir = Path(cfg.train.out_dir)
    ckpt_path = out_dir / "last.pt"
    train_set, val_set = _datasets(cfg)
    prepare_out_dir(out_dir, resume, overwrite, delete=int(os.environ.get("RANK", "0")) == 0)
    state = start_state(cfg, resume, log)
    if resume and state.rank == 0 and ckpt_path.is_file():
        trim_past_resume_point(out_dir, state.history, state.step, log)
    state.trained_scenes = sorted({r.scene for r in train_set.records})
    loader = make_loader(train_set, cfg)
    while state.epoch < cfg.train.epochs and (max_steps is None or state.step < max_steps):
        row = train_epoch(state, train_set, cfg, max_steps, progress, loader)
        if row is not None and state.rank == 0:
            if len(val_set) > 0:
                row.update(validate(state.model, val_set, cfg, state.device, progress))
                if cfg.train.val_rotated:
                    rot = validate(state.model, rotated_val_set(val_set), cfg, state.device, progress)
                    row.update({f"{k}_rot": v for k, v in rot.items()})
            state.history.append(row)
            out_dir.mkdir(parents=True, exist_ok=True)
            with open(out_dir / "train_log.jsonl", "a") as fh:
                fh.write(json.dumps(row) + "\n")
            log(" ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items()))
        if state.rank == 0:
            payload = state.checkpoint_payload(cfg)
            # the epoch's kept weights before last.pt: a run stopped between the two redoes the epoch
            if row is not None and cfg.train.keep_epoch_weights:
                save_checkpoint(out_dir / EPOCHS_DIR / f"step_{state.step}.pt", inference_payload(payload))
            save_checkpoint(ckpt_path, payload)
            if row is not None and is_best_epoch(state.history):
                save_checkpoint(out_dir / "best.pt", payload)
    finish_distributed()
    return {"history": state.history, "step": state.step, "checkpoint": str(ckpt_path), "state": state}
