"""Resizing images to a long side (DeViLoc's rule)."""
from __future__ import annotations

import numpy as np


def long_side_size(h: int, w: int, size: int | None, enlarge: bool = False, min_side: int = 1) -> tuple[int, int]:
    """(h, w) scaled so that the long side is `size` (DeViLoc's rule: scale = size / max(h, w),
    each side rounded half to even, as Python's round); None or a smaller image (unless
    enlarge) keeps its size. Each side is at least min_side."""
    if size is not None and (max(h, w) > size or enlarge):
        s = size / max(h, w)
        h, w = int(round(h * s)), int(round(w * s))
    return max(min_side, h), max(min_side, w)


def resize_long_side(image: np.ndarray, size: int | None, enlarge: bool = True, interpolation: int | None = None,
                     min_side: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """`image` [H, W, ...] resized to `long_side_size` (interpolation: default cv2.INTER_AREA
    down, INTER_LINEAR up).

    Returns (image, scale [2] float32 = original / resized, x then y).
    """
    import cv2

    H, W = image.shape[:2]
    h, w = long_side_size(H, W, size, enlarge, min_side)
    if (h, w) == (H, W):
        return image, np.ones(2, np.float32)
    if interpolation is None:
        interpolation = cv2.INTER_AREA if h < H else cv2.INTER_LINEAR
    return cv2.resize(image, (w, h), interpolation=interpolation), np.array([W / w, H / h], np.float32)
