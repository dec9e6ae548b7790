"""Runtime concerns shared by training and the benchmark: device choice, torch.distributed and the
DataLoader workers that build batches beside the network.

Kept apart so that ``train``, ``checkpoint`` and ``benchmark`` depend on this module, never on each
other's internals.
"""
from __future__ import annotations

import contextlib
import os
from typing import Iterator, Tuple

import numpy as np
import torch
import torch.distributed as dist


def resolve_device(name) -> torch.device:
    """``auto`` (CUDA when available, else CPU), ``cpu``, ``cuda`` or ``cuda:N`` (N below the GPU
    count), ``mps`` where PyTorch has it (macOS), or a torch.device. Any other name (xpu, meta, ...)
    is a ValueError here, before any work, so that every command refuses it the same way."""
    if isinstance(name, torch.device):
        return name
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(name)
    except (RuntimeError, TypeError):
        dev = None
    if dev is None or dev.type not in ("cpu", "cuda", "mps"):
        raise ValueError(f"unknown device '{name}' (use auto, cpu, cuda or cuda:N)")
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"device '{name}' was asked for but CUDA is not available")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ValueError(f"device '{name}' was asked for but there are {torch.cuda.device_count()} GPUs")
    if dev.type == "mps" and not (getattr(torch.backends, "mps", None) and torch.backends.mps.is_available()):
        raise ValueError(f"device '{name}' was asked for but MPS (Apple GPUs, macOS) is not available")
    if dev.type == "cpu" and dev.index not in (None, 0):
        raise ValueError(f"unknown device '{name}' (use auto, cpu, cuda or cuda:N)")
    return dev


def dist_info() -> Tuple[int, int]:
    """(rank, world size); (0, 1) outside torch.distributed."""
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def init_distributed(device: torch.device) -> torch.device:
    """Join the process group when started by torchrun (WORLD_SIZE > 1); returns this rank's device."""
    if int(os.environ.get("WORLD_SIZE", "1")) > 1 and not dist.is_initialized():
        backend = "nccl" if device.type == "cuda" else "gloo"
        dist.init_process_group(backend=backend)
        if device.type == "cuda":
            local = int(os.environ.get("LOCAL_RANK", "0"))
            torch.cuda.set_device(local)
            return torch.device("cuda", local)
    return device


def finish_distributed() -> None:
    """Wait for every rank, then leave the process group (no-op outside torch.distributed)."""
    if dist.is_available() and dist.is_initialized():
        dist.barrier()
        dist.destroy_process_group()


def flush_denormals() -> bool:
    """Treat denormal floats as zero on CPU (FTZ/DAZ). The attention backward of a trained head
    works through many denormals, at ~100x the cost of normal floats: a training step measured
    3-4x faster with it, its loss equal to 8 digits. Per thread and inherited by threads started
    later, so the commands call it first thing. Returns whether the CPU supports it."""
    return bool(torch.set_flush_denormal(True))


def denormals_flushed() -> bool:
    """Whether this thread's CPU treats denormal floats as zero (FTZ/DAZ) now: a denormal times
    one comes out 0 only then (torch offers a setter, no getter)."""
    return bool(np.multiply(np.array([1e-310]), 1.0)[0] == 0.0)


@contextlib.contextmanager
def denormals_kept() -> Iterator[None]:
    """Run the block with IEEE denormals, then restore FTZ/DAZ if it was on. For code that breaks
    under it: scipy's cKDTree build segfaults on some FPFH feature sets with DAZ on (scipy 1.17;
    tests/data/fpfh_features_ftz.npz). Threads started inside inherit the mode."""
    if not denormals_flushed():
        yield
        return
    torch.set_flush_denormal(False)
    try:
        yield
    finally:
        torch.set_flush_denormal(True)


def worker_threads(_worker_id: int = 0) -> None:
    """A DataLoader worker's init: one torch and one Numba thread, since on a small CPU the
    network's threads and the workers share the cores."""
    import numba
    torch.set_num_threads(1)
    numba.set_num_threads(1)


def loader_options(num_workers: int, persistent: bool = False) -> dict:
    """DataLoader keyword arguments for ``num_workers`` batch-building workers (none for 0): spawned
    (a forked child would inherit torch's and Numba's thread pools and a CUDA context), one thread
    each, two batches ahead. ``persistent``: workers live across iterations (training's epochs)."""
    if num_workers <= 0:
        return {}
    return dict(num_workers=num_workers, multiprocessing_context="spawn", persistent_workers=persistent,
                prefetch_factor=2, worker_init_fn=worker_threads)
