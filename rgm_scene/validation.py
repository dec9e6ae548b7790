"""Validation during training (``train.train`` calls it after each epoch): the val loss, the
hard-match inlier ratio, the registration recall and the backbone's feature top-1 on the val pairs,
and the fixed rotated copy of the val split (config train.val_rotated)."""
from __future__ import annotations

import math

import numpy as np
import torch
from tqdm import tqdm

from rgm_scene.config import AugmentConfig, Config
from rgm_scene.data.threedmatch import PairDataset
from rgm_scene.logs import bar_disable
from rgm_scene.loss import batch_targets, matching_loss
from rgm_scene.metrics import inlier_ratio
from rgm_scene.network import collate_pairs
from rgm_scene.pipeline import PairOutput, estimate, match

# The rotated val copy draws its rotations from its own seed: the same turn of each pair in every
# epoch, run and config, unrelated to the training draws.
VAL_ROTATION_SEED = 20261220


class FixedDrawPairs(PairDataset):
    """A PairDataset whose random draws are epoch 0's whatever the epoch: a fixed evaluation set."""

    def item(self, index: int, epoch: int) -> dict:
        return super().item(index, 0)


def rotated_val_set(val: PairDataset) -> PairDataset:
    """``val`` with each cloud of a pair turned by a rotation uniform over SO(3), fixed per pair
    (seeded by VAL_ROTATION_SEED and the pair's index), no jitter; T updated to match."""
    turn = AugmentConfig(rotation_deg=360.0, noise_std=0.0, rotation_sampling="so3")
    return FixedDrawPairs(val.records, val.fragment_root, voxel_size=val.voxel_size, augment=turn,
                          seed=VAL_ROTATION_SEED, max_points=val.max_points)


@torch.no_grad()
def validate(model, dataset, cfg: Config, device, progress: bool = False) -> dict:
    """Validation loss, hard-match inlier ratio and registration recall (RMSE of gt matches < 0.2 m),
    one network pass per pair (no test-time iteration) and at most 10k RANSAC iterations;
    ``progress``: a tqdm bar over the pairs."""
    model.eval()
    losses, irs, successes, top1 = [], [], [], []
    for idx in tqdm(range(len(dataset)), desc="validation", disable=bar_disable(progress), leave=False):
        item = dataset[idx]
        batch = collate_pairs([item], cfg, device)
        out = model(batch)
        gt, valid, corrs = batch_targets(out, batch.transforms, cfg.loss.gt_match_radius, cfg.loss.ignore_radius)
        losses.append(float(matching_loss(out["log_C"][-1], gt, cfg.loss, valid_mask=valid)))
        if len(corrs[0]):
            top1.append(feature_top1(out["src_feats"][0], out["tgt_feats"][0], corrs[0]))
        corr = match(PairOutput.from_batch(out, 0), cfg.matching)
        irs.append(inlier_ratio(corr.src, corr.tgt, batch.transforms[0]))
        T = estimate(corr, cfg.matching, seed=idx, max_iteration=min(cfg.matching.ransac_max_iteration, 10000),
                     device=device)
        successes.append(T is not None and registration_success(item["src"], T, item["T"]))
    model.train()
    return {"val_loss": float(np.mean(losses)) if losses else math.nan,
            "val_inlier_ratio": float(np.mean(irs)) if irs else math.nan,
            "val_RR": float(np.mean(successes)) if successes else math.nan,
            "val_feature_top1": float(np.mean(top1)) if top1 else math.nan}


def feature_top1(src_feats: torch.Tensor, tgt_feats: torch.Tensor, corr) -> float:
    """Fraction of gt-matched src superpoints whose cosine-nearest tgt feature is their partner.
    src_feats (n, D), tgt_feats (m, D); corr (K >= 1, 2) int."""
    x = torch.nn.functional.normalize(src_feats, dim=1)
    y = torch.nn.functional.normalize(tgt_feats, dim=1)
    corr = torch.as_tensor(np.asarray(corr), dtype=torch.long, device=x.device)
    return float(((x[corr[:, 0]] @ y.T).argmax(1) == corr[:, 1]).float().mean())


def registration_success(src: np.ndarray, T_est: np.ndarray, T_gt: np.ndarray, threshold=0.2) -> bool:
    """RMSE between T_est(src) and T_gt(src) below ``threshold`` metres (the RR used on val pairs)."""
    src = np.asarray(src, dtype=np.float64)
    a = src @ T_est[:3, :3].T + T_est[:3, 3]
    b = src @ T_gt[:3, :3].T + T_gt[:3, 3]
    return bool(np.sqrt(np.mean(np.sum((a - b) ** 2, axis=1))) < threshold)
