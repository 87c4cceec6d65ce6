"""Deterministic, resumable batches over cached feature files.

The order of epoch e is a permutation drawn from (seed, e); batch i of it, and the
random choice of topk references among each sample's stored candidates
(upstream random_topk), are drawn from (seed, e, i). The iterator's whole state is
its position (epoch, index): saving it with a checkpoint resumes the exact stream.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .features import FEATURE_KEYS, QUERY_KEYS


def load_sample(path: Path) -> dict:
    """One cached sample -> dict of arrays (see train/features.py)."""
    with np.load(path) as z:
        missing = [k for k in FEATURE_KEYS + QUERY_KEYS if k not in z]
        if missing:
            raise ValueError(f"{path}: cached sample lacks {missing}; rebuild the cache")
        return {k: z[k] for k in FEATURE_KEYS + QUERY_KEYS}


def select_refs(sample: dict, topk: int, rng: np.random.Generator | None) -> dict:
    """Keeps topk of the stored candidate references: a random subset (rng) or the first ones."""
    V = sample["kq"].shape[0]
    if V < topk:
        ids = (list(range(V)) * topk)[:topk]          # upstream: repeat when too few
    elif rng is not None and V > topk:
        ids = sorted(rng.choice(V, topk, replace=False).tolist())
    else:
        ids = list(range(topk))
    return {k: (v[ids] if k in FEATURE_KEYS else v) for k, v in sample.items()}


def collate(samples: list[dict]) -> dict:
    return {k: np.stack([s[k] for s in samples]) for k in samples[0]}


class Batches:
    """Batches of `batch_size` samples from `files`, epoch after epoch (last partial batch dropped).

    files: cached samples; topk: references per query; random_refs: choose them at random
    among the stored candidates; seed: the stream's seed.
    position: (epoch, index of the next batch in the epoch), settable for resuming.
    """

    def __init__(self, files: list[Path], batch_size: int, topk: int, random_refs: bool, seed: int):
        if len(files) < batch_size:
            raise ValueError(f"{len(files)} samples cannot fill one batch of {batch_size}")
        self.files, self.batch_size, self.topk = list(files), batch_size, topk
        self.random_refs, self.seed = random_refs, seed
        self.position = (0, 0)

    @property
    def steps_per_epoch(self) -> int:
        return len(self.files) // self.batch_size

    def batch(self, epoch: int, index: int) -> dict:
        """Batch `index` of epoch `epoch` (pure function of the arguments and seed)."""
        perm = np.random.default_rng([self.seed, epoch]).permutation(len(self.files))
        ids = perm[index * self.batch_size:(index + 1) * self.batch_size]
        rng = np.random.default_rng([self.seed, epoch, index]) if self.random_refs else None
        return collate([select_refs(load_sample(self.files[i]), self.topk, rng) for i in ids])

    def __iter__(self):
        return self

    def __next__(self) -> dict:
        epoch, index = self.position
        if index >= self.steps_per_epoch:
            epoch, index = epoch + 1, 0
        out = self.batch(epoch, index)
        self.position = (epoch, index + 1)
        return out
