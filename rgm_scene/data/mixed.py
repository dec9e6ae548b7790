"""Two training sets as one (``data.mix_root``, beyond the paper): e.g. SynthMatch pairs mixed
into a real fold's, each set read from its own fragment root.

The mix's share is set by how many of its pairs take part: ``mix_subset`` keeps a seeded subset,
so the same run draws the same pairs. Indices below ``len(first)`` are the first set's pairs, the
rest the mix's; the training loop's per-epoch permutation then interleaves them.
"""
from __future__ import annotations

from typing import List, Optional, Sequence

import numpy as np

from rgm_scene.data.threedmatch import PairDataset, PairRecord


def mix_subset(records: Sequence[PairRecord], max_pairs: Optional[int], seed: int) -> List[PairRecord]:
    """At most ``max_pairs`` of ``records`` (None: all), a seeded subset in their own order."""
    if max_pairs is not None and max_pairs < 1:   # before the shortcut: a bad size is bad for any list
        raise ValueError(f"mix_max_pairs must be >= 1 or None, got {max_pairs}")
    records = list(records)
    if max_pairs is None or max_pairs >= len(records):
        return records
    keep = np.sort(np.random.default_rng([seed, 1]).choice(len(records), max_pairs, replace=False))
    return [records[k] for k in keep]


class MixedPairs:
    """``first`` then ``mix`` (two PairDatasets) behind the PairDataset interface the training loop
    uses: ``records`` (both lists, so a checkpoint records every scene it saw), ``len`` and
    ``item(index, epoch)``."""

    def __init__(self, first: PairDataset, mix: PairDataset):
        self.first, self.mix = first, mix
        self.records = first.records + mix.records

    def __len__(self) -> int:
        return len(self.first) + len(self.mix)

    def item(self, index: int, epoch: int) -> dict:
        n = len(self.first)
        if not 0 <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} pairs")
        return self.first.item(index, epoch) if index < n else self.mix.item(index - n, epoch)
