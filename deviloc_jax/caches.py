"""The Localizer's caches: a bounded in-memory LRU (features, images, observed points) and the matches
on disk, one npz per image pair in a folder per matcher and its settings (`match_cache_name`)."""
from __future__ import annotations

import hashlib
from collections import OrderedDict
from pathlib import Path
from typing import Any, Callable

import numpy as np

from .atomic import atomic_savez
from .matching import MatchSet


class LRU(OrderedDict):
    """A dict that keeps the `size` most recently used entries (features, images, observed points)."""

    def __init__(self, size: int):
        super().__init__()
        self.size = size

    def get_or(self, key, make: Callable[[], Any]):
        """The value of `key`, made by make() and kept when it is not there (the least recently used
        entry then leaves beyond `size`)."""
        if key in self:
            self.move_to_end(key)
            return self[key]
        val = make()
        self[key] = val
        if len(self) > self.size:
            self.popitem(last=False)
        return val


def load_matches(path: Path | None, key: str) -> MatchSet | None:
    """The MatchSet cached at `path` for pair `key` (None: not there)."""
    if path is None or not path.exists():
        return None
    with np.load(path) as f:
        return MatchSet(f["kq"], f["kr"], f["conf"], f["valid"]) if str(f["pair"]) == key else None


def save_matches(path: Path | None, key: str, m: MatchSet) -> None:
    """Writes MatchSet `m` of pair `key` to `path` (None: nothing)."""
    if path is not None:
        atomic_savez(path, kq=m.kq, kr=m.kr, conf=m.conf, valid=m.valid, pair=np.array(key))


def match_cache_name(matcher) -> str:
    """The match-cache folder of a matcher: its name, image size and match count, readable,
    then a hash of its whole config and weights (every setting that changes matches)."""
    c = matcher.config
    size = getattr(c, "image_size", None)
    tag = hashlib.sha256(f"{c!r}|{matcher.weights_digest}".encode()).hexdigest()[:10]
    return f"{matcher.name}-s{size}-n{matcher.n_matches}-{tag}"
