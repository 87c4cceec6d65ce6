"""The interface every matcher (TopicFM, XFeat*) presents to the rest of the pipeline.

    feats_q = matcher.extract(matcher.read_image(path))   # once per image, reusable across pairs
    feats_r = matcher.extract(matcher.read_image(ref_path))
    m = matcher.match(feats_q, feats_r)         # MatchSet, static size n_matches
    desc = matcher.sample(feats_r, xy)          # [M, dim_feat] visual features for PIN

All keypoints are in ORIGINAL image pixels (x, y), in the matcher convention
(`deviloc_jax.pixels`: integer = pixel centre, as TopicFM and XFeat place them).
"""
from __future__ import annotations

from typing import Any, NamedTuple, Protocol

import numpy as np


class MatchSet(NamedTuple):
    """Matches of one query-reference pair, padded to a static size N (a pytree).

    kq: [N, 2] query keypoints, original query pixels.
    kr: [N, 2] reference keypoints, original reference pixels.
    conf: [N] match confidence (0 on padding).
    valid: [N] bool, False on padding. Valid entries come first, sorted by conf.
    """

    kq: Any
    kr: Any
    conf: Any
    valid: Any


class Matcher(Protocol):
    """What the localization and training code need from a matcher."""

    name: str            # "topicfm" | "xfeat" | "xfeat-lg"
    dim_feat: int        # width of `sample` features (PIN's dim_feat; 0: none, no PIN)
    n_matches: int       # static size of every MatchSet
    config: Any          # a frozen dataclass of every setting that changes matches
    weights_digest: str  # `params_digest` of the weights (a different file = different matches)

    def read_image(self, path) -> np.ndarray:
        """An image file as the matcher's original reads it (`extract`'s input)."""

    def extract(self, image: np.ndarray) -> Any:
        """image: [H, W, 3] uint8 RGB at original size -> per-image features (a pytree)."""

    def match(self, query: Any, ref: Any) -> MatchSet:
        """Matches two images' features; jitted, one compile per image-size pair."""

    def sample(self, ref: Any, xy: Any) -> Any:
        """Visual features of the reference at xy [M, 2] (original pixels) -> [M, dim_feat]."""


def params_digest(params) -> str:
    """A short hash of a params pytree (paths, shapes, dtypes and values)."""
    import hashlib

    import jax

    h = hashlib.sha256()
    for path, leaf in jax.tree_util.tree_flatten_with_path(params)[0]:
        a = np.ascontiguousarray(np.asarray(leaf))
        h.update(f"{jax.tree_util.keystr(path)}|{a.shape}|{a.dtype}|".encode())
        h.update(a.tobytes())
    return h.hexdigest()[:16]


def row_block(n: int, target: int) -> int:
    """Rows per block when scanning an [n, M] similarity matrix in blocks of about `target`
    rows: the largest divisor of n in (target / 2, target] (no padding rows), else target."""
    return next((b for b in range(target, target // 2, -1) if n % b == 0), target)
