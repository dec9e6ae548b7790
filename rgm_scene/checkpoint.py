"""Checkpoints: written atomically, read with ``torch.load(weights_only=True)``.

A checkpoint is a plain dict of tensors and primitives (no pickled classes), so loading one from
elsewhere cannot run code. It carries the config it was trained with, so evaluation rebuilds the
same architecture and a mismatched model is reported instead of half-loaded.
"""
from __future__ import annotations

import hashlib
import io
from pathlib import Path
from typing import Tuple

import torch

from rgm_scene.atomic import atomic_write, remove_stale_temporaries
from rgm_scene.config import Config, ConfigError, from_dict, upgrade_legacy

FORMAT = "rgm-scene-checkpoint-v1"


class CheckpointError(ValueError):
    """A checkpoint that is missing, corrupt, or does not match the model."""


def save_checkpoint(path, payload: dict) -> None:
    """Write ``payload`` (plus the format tag) to ``path`` via a temporary file and os.replace."""
    remove_stale_temporaries(path)   # left by a save that was killed
    with atomic_write(path, "wb", fsync=True) as fh:
        torch.save({"format": FORMAT, **payload}, fh)


def read_checkpoint(path, map_location="cpu") -> Tuple[dict, str]:
    """(the checkpoint, sha256 hex digest of its file), the file read once; errors name the file
    and the problem."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    data = path.read_bytes()
    if not data:
        raise CheckpointError(f"checkpoint {path} is corrupt: the file is empty")
    try:
        ckpt = torch.load(io.BytesIO(data), map_location=map_location, weights_only=True)
    except Exception as exc:  # torch raises many types for truncated or foreign files
        raise CheckpointError(f"checkpoint {path} is corrupt or not a safe rgm-scene checkpoint "
                              f"({_load_error(exc)})") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise CheckpointError(f"checkpoint {path} is not an rgm-scene checkpoint (format tag missing)")
    for key in ("model", "config"):
        if key not in ckpt:
            raise CheckpointError(f"checkpoint {path} has no '{key}' entry")
    return ckpt, hashlib.sha256(data).hexdigest()


def load_checkpoint(path, map_location="cpu") -> dict:
    """Read and sanity-check a checkpoint; errors name the file and the problem."""
    return read_checkpoint(path, map_location)[0]


def _load_error(exc: Exception) -> str:
    """torch's reason in one line, without its advice to load with weights_only=False (which would
    let a file from elsewhere run code)."""
    if "weights_only" in str(exc) or type(exc).__name__ == "UnpicklingError":
        return "it holds pickled Python objects, which a safe load refuses; only tensors and plain data are allowed"
    first = next((line.strip() for line in str(exc).splitlines() if line.strip()), "")
    return f"{type(exc).__name__}: {first[:200]}" if first else type(exc).__name__


def config_from_checkpoint(ckpt: dict, path="checkpoint") -> Config:
    try:
        return from_dict(Config, upgrade_legacy(ckpt["config"])).validate()
    except ConfigError as exc:
        raise CheckpointError(f"{path}: the stored config is invalid: {exc}") from None


def load_model_weights(model: torch.nn.Module, ckpt: dict, path="checkpoint") -> None:
    """Load the state dict strictly; a shape or key mismatch names the first offending tensor."""
    state = ckpt["model"]
    own = model.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    if missing or unexpected:
        raise CheckpointError(f"checkpoint {path} does not match the model: "
                              f"missing {missing[:3]}, unexpected {unexpected[:3]}")
    for name, tensor in own.items():
        if tuple(state[name].shape) != tuple(tensor.shape):
            raise CheckpointError(f"checkpoint {path} does not match the model: '{name}' has shape "
                                  f"{tuple(state[name].shape)}, the model expects {tuple(tensor.shape)}")
    model.load_state_dict(state)


def inference_payload(ckpt: dict) -> dict:
    """A training checkpoint's entries without its optimiser and scheduler state (and format tag)."""
    return {k: v for k, v in ckpt.items() if k not in ("format", "optimizer", "scheduler")}


def export_for_inference(src, dst) -> None:
    """Copy a training checkpoint without its optimiser state (what the repository ships)."""
    save_checkpoint(dst, inference_payload(load_checkpoint(src)))


def trained_scenes(checkpoint) -> list:
    """The scenes of the pairs a checkpoint (a path, or a checkpoint read already) was trained on,
    as training recorded them; [] for a checkpoint written before the record existed (the shipped
    SynthMatch ones: synthetic scenes)."""
    ckpt = checkpoint if isinstance(checkpoint, dict) else load_checkpoint(checkpoint)
    return list(ckpt.get("trained_scenes", []))


def model_from_checkpoint(ckpt: dict, device="auto", path="checkpoint"):
    """(model on its device, its config, device) from a checkpoint read already (read_checkpoint);
    ``device`` is a name or a torch.device, ``path`` names the file in errors."""
    from rgm_scene.network import RGMNetwork  # lazy: the network imports the whole model stack
    from rgm_scene.runtime import resolve_device

    cfg = config_from_checkpoint(ckpt, path)
    dev = resolve_device(device)
    model = RGMNetwork(cfg)
    load_model_weights(model, ckpt, path)
    return model.to(dev), cfg, dev


def load_model(checkpoint, device="auto"):
    """(model on its device, its config, device, sha256 hex digest of the checkpoint file) from a
    checkpoint file, read once; ``device`` is a name or a torch.device."""
    ckpt, sha256 = read_checkpoint(checkpoint)
    return (*model_from_checkpoint(ckpt, device, checkpoint), sha256)
