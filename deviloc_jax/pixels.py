"""Pixel conventions, and the one resize routine.

Two conventions for (x, y) image coordinates:
- the matcher convention, used throughout the package (matchers' keypoints, maps' observations,
  PIN, the sub-pixel step, `Camera.K_center`): integer = pixel centre, the top-left pixel's centre
  at (0, 0), as TopicFM, XFeat and OpenCV's remap / warpAffine place it;
- COLMAP's (camera parameters, COLMAP models, pycolmap, results of other tools): the image's
  top-left corner at (0, 0), so pixel centres at +0.5 and the image centre at (w / 2, h / 2).
`to_colmap` and `from_colmap` convert between them.

An image resized by scale s = original / resized pixels per axis keeps its outer edges, so the
pixel centre x of the resized image is (x + 0.5) s - 0.5 in the original (`to_original`), and back
(`to_resized`).

`resize` is the one resize routine: every matcher (through `resize_long_side`: long side `size`,
DeViLoc's rounding `long_side_size`) and the sub-pixel step fit their images with it.
"""
from __future__ import annotations

import numpy as np


def to_colmap(xy):
    """Matcher-convention pixels -> COLMAP's.

    xy: [..., 2] (x, y) (numpy, JAX or torch array).
    Returns xy + 0.5, same shape and dtype.
    """
    return xy + 0.5


def from_colmap(xy):
    """COLMAP-convention pixels -> the matcher's.

    xy: [..., 2] (x, y) (numpy, JAX or torch array).
    Returns xy - 0.5, same shape and dtype.
    """
    return xy - 0.5


def to_original(xy, scale):
    """Pixels of a resized image -> pixels of the original (integer = pixel centre in both).

    xy: [..., 2] (x, y) in the resized image; scale: [2] or broadcastable, original / resized (x, y).
    Returns (xy + 0.5) * scale - 0.5, in the original image.
    """
    return (xy + 0.5) * scale - 0.5


def to_resized(xy, scale):
    """Pixels of an original image -> pixels of its resized copy (the inverse of `to_original`).

    xy: [..., 2] (x, y) in the original image; scale: [2] or broadcastable, original / resized (x, y).
    Returns (xy + 0.5) / scale - 0.5, in the resized image.
    """
    return (xy + 0.5) / scale - 0.5


def long_side_size(h: int, w: int, size: int | None, enlarge: bool = False, min_side: int = 1) -> tuple[int, int]:
    """(h, w) scaled so that the long side is `size` (DeViLoc's rule: scale = size / max(h, w),
    each side rounded half to even, as Python's round); None or a smaller image (unless
    enlarge) keeps its size. Each side is at least min_side."""
    if size is not None and (max(h, w) > size or enlarge):
        s = size / max(h, w)
        h, w = int(round(h * s)), int(round(w * s))
    return max(min_side, h), max(min_side, w)


def resize(image: np.ndarray, hw: tuple[int, int], interpolation: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """`image` [H, W, ...] resized to hw = (h, w) with cv2.resize.

    interpolation: a cv2.INTER_* flag; None: INTER_AREA to shrink, INTER_LINEAR to enlarge.
    Returns (image [h, w, ...] (the input itself when hw is its size), scale [2] float32 =
    original / resized, x then y: `to_original` takes its pixels back).
    """
    import cv2

    H, W = image.shape[:2]
    h, w = hw
    if (h, w) == (H, W):
        return image, np.ones(2, np.float32)
    if interpolation is None:
        interpolation = cv2.INTER_AREA if h < H else cv2.INTER_LINEAR
    return cv2.resize(image, (w, h), interpolation=interpolation), np.array([W / w, H / h], np.float32)


def resize_long_side(image: np.ndarray, size: int | None, enlarge: bool = True, interpolation: int | None = None,
                     min_side: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """`image` [H, W, ...] resized (`resize`) to `long_side_size(H, W, size, enlarge, min_side)`.

    Returns (image, scale [2] float32 = original / resized, x then y).
    """
    return resize(image, long_side_size(*image.shape[:2], size, enlarge, min_side), interpolation)
