"""Per-fragment work done once: a bounded LRU of voxelised fragments for the benchmark.

A fragment of the official lists appears in about 8 pairs (3DMatch + 3DLoMatch: 1,623 + 1,781
pairs over 433 fragments), and loading a .pth fragment and voxelising it does not depend on the
partner. The cache maps (sha256 of the file's bytes, voxel size) to the voxelised (N, 3) float32
cloud, so a changed file or another voxel size never hits, and holds at most ``max_mb`` MB of
arrays, evicting the least recently used fragment first. Each process keeps its own (a loader
worker gets a copy of the empty cache when it starts), so with W workers the bound is W x max_mb.

The backbone's pass-1 output is cached too (:class:`SuperpointCache`, in the process that runs the
network): the KPFCN is separable per cloud (per-element instance norm, per-element subsampling and
neighbour search), so a fragment's superpoint features and nodes are the same in every pair it
appears in, bit for bit (tests/harness/test_throughput.py), and pass 1 of a later pair needs only
the head. Keyed by the same file digest and voxel size; one run has one model, so the key need not
name it. The later test-time passes move src and always run its backbone.
"""
from __future__ import annotations

import hashlib
from collections import OrderedDict
from pathlib import Path
from typing import Callable, Hashable, Optional

import numpy as np

DEFAULT_MB = 256   # per process; ~300 KB per 3DMatch fragment at 2.5 cm, ~100 KB at 5 cm


def _nbytes(value) -> int:
    """Bytes held by a numpy array, a torch tensor, or a tuple of them."""
    if isinstance(value, tuple):
        return sum(_nbytes(v) for v in value)
    if isinstance(value, np.ndarray):
        return value.nbytes
    return value.element_size() * value.nelement()   # a torch tensor


class LRUCache:
    """At most ``max_bytes`` of numpy arrays or torch tensors (or tuples of them), least recently
    used evicted first; 0 stores nothing. A value larger than the whole bound is returned but not
    stored."""

    def __init__(self, max_bytes: int):
        if isinstance(max_bytes, bool) or not isinstance(max_bytes, (int, np.integer)) or max_bytes < 0:
            raise ValueError(f"LRUCache: max_bytes must be an integer >= 0, got {max_bytes!r}")
        self.max_bytes, self.bytes = int(max_bytes), 0
        self._items: "OrderedDict[Hashable, np.ndarray]" = OrderedDict()
        self.hits = self.misses = 0

    def __len__(self) -> int:
        return len(self._items)

    def get_or_make(self, key: Hashable, make: Callable[[], np.ndarray]) -> np.ndarray:
        """The cached value of ``key``, else ``make()`` stored (numpy arrays read-only, so no caller
        can change what a later hit returns; tensors cannot be locked: callers must not write to
        them, as the network's head does not)."""
        if key in self._items:
            self.hits += 1
            self._items.move_to_end(key)
            return self._items[key]
        self.misses += 1
        value = make()
        size = _nbytes(value)
        if self.max_bytes and size <= self.max_bytes:
            if isinstance(value, np.ndarray):
                value.setflags(write=False)
            self._items[key] = value
            self.bytes += size
            while self.bytes > self.max_bytes:
                _, old = self._items.popitem(last=False)
                self.bytes -= _nbytes(old)
        return value


def file_digest(path) -> str:
    """sha256 of a file's bytes (hex)."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


class FragmentCache:
    """Voxelised fragments keyed by file content and voxel size, at most ``max_mb`` MB (0: off,
    every call loads and voxelises)."""

    def __init__(self, max_mb: float = DEFAULT_MB):
        if isinstance(max_mb, bool) or not isinstance(max_mb, (int, float)) or not max_mb >= 0:
            raise ValueError(f"fragment cache size must be a number of MB >= 0, got {max_mb!r}")
        self.max_mb = max_mb
        self.lru = LRUCache(int(max_mb * 2 ** 20))

    def voxelized(self, path, voxel_size: float, loader: Optional[Callable] = None) -> np.ndarray:
        """The fragment at ``path`` loaded and voxelised at ``voxel_size`` metres: (N, 3) float32,
        read-only. ``loader``: path -> raw (M, 3) array (default threedmatch.load_fragment)."""
        return self.voxelized_with_key(path, voxel_size, loader)[1]

    def voxelized_with_key(self, path, voxel_size: float, loader: Optional[Callable] = None):
        """(key, cloud): :meth:`voxelized`'s cloud and the key it is cached under, (file sha256,
        voxel size), which also names the fragment's superpoints (:class:`SuperpointCache`); key
        None when the cache is off (no hashing then)."""
        from rgm_scene.geometry import voxelize

        return self.derived_with_key(path, voxel_size, voxelize, loader)

    def derived_with_key(self, path, voxel_size: float, make: Callable, loader: Optional[Callable] = None):
        """(key, ``make(raw cloud, voxel_size)``) of the fragment at ``path``, cached under (file
        sha256, voxel size); key None when the cache is off (no hashing then). One instance holds
        one kind of value (voxelised clouds, or e.g. FPFH features), since the key does not name it."""
        from rgm_scene.data.threedmatch import load_fragment

        load = load_fragment if loader is None else loader
        if self.lru.max_bytes == 0:
            return None, make(load(path), voxel_size)
        key = (file_digest(path), float(voxel_size))
        return key, self.lru.get_or_make(key, lambda: make(load(Path(path)), voxel_size))


class SuperpointCache:
    """Pass 1's backbone output per fragment, at most ``max_mb`` MB (0: off): key -> (features
    (n, V), nodes (n, 3)) tensors on the model's device. About 70 KB per real fragment with the
    shipped checkpoint (~300 superpoints x (128 + 3) float32), 2.8 MB at the paper's 1.3k x 531."""

    def __init__(self, max_mb: float = DEFAULT_MB):
        self.lru = FragmentCache(max_mb).lru   # the same size check and message

    def get_or_make(self, key, make: Callable):
        """The cached superpoints of ``key``, else ``make()`` (stored unless key is None)."""
        if key is None:
            return make()
        return self.lru.get_or_make(key, make)
