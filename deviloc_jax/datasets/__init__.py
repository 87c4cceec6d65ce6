"""Data sources for training and demos, all reduced to one sample type.

A benchmark (`evalset.EvalSet`) holds `query.Query`s (the localizer's input, defined below
it), `PosedImages` is a set of images with cameras and poses as every posed-image reader
returns it (`posed`).

A `QuerySample` is what PIN training (and a localization demo) consumes: one
query image with its ground-truth camera and depth, plus V reference views,
each with the sparse observed 3D points of a SfM-like map and their 2D
observations in that reference image.

Conventions (as in deviloc_jax.geometry): K [3,3] maps camera coordinates to
pixels of the image it comes with (integer = pixel centre); T [4,4] is
world-to-camera; depth is the camera-frame z in the query's pixels, 0 = unknown.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np


@dataclass
class RefView:
    """A reference (mapping) view with its observed SfM points.

    image: [H, W, 3] uint8 RGB.  K: [3, 3] float32.  T: [4, 4] float32 world-to-camera.
    obs_pts2d: [n, 2] float32 observations of the points in this image (pixels).
    obs_pts3d: [n, 3] float32 world coordinates of the observed points (noisy, as SfM has them).
    name: an identifier (file name or generated).
    """

    image: np.ndarray
    K: np.ndarray
    T: np.ndarray
    obs_pts2d: np.ndarray
    obs_pts3d: np.ndarray
    name: str = ""


@dataclass
class QuerySample:
    """A query with ground truth and its V reference views.

    image: [H, W, 3] uint8 RGB.  K: [3, 3].  T: [4, 4] world-to-camera (ground truth).
    depth: [H, W] float32 camera-frame z at each query pixel, 0 where unknown.
    refs: V `RefView`s, most co-visible first.
    """

    image: np.ndarray
    K: np.ndarray
    T: np.ndarray
    depth: np.ndarray
    refs: list[RefView] = field(default_factory=list)
    name: str = ""


@dataclass
class PosedImages:
    """Images with cameras and world-to-camera poses.

    image_dir: folder of the images; names: relative image names (sorted);
    cameras: name -> Camera (COLMAP convention); poses: name -> [4,4] world-to-camera;
    depth: None, or name -> [H, W] float32 camera-frame z in metres at each pixel of the
      image (0 = unknown), for images with measured depth.
    """

    image_dir: Path
    names: list[str]
    cameras: dict[str, Camera]
    poses: dict[str, np.ndarray]
    depth: Callable[[str], np.ndarray] | None = None

    def subset(self, names) -> "PosedImages":
        names = list(names)
        return PosedImages(self.image_dir, names, {n: self.cameras[n] for n in names},
                           {n: self.poses[n] for n in names}, self.depth)


def pad_points(pts2d: np.ndarray, pts3d: np.ndarray, n_max: int, rng: np.random.Generator | None):
    """Samples (without replacement, if more than n_max) and pads observed points to n_max.

    pts2d: [n, 2], pts3d: [n, 3]; rng chooses the subset (None = first n_max).
    Returns (pts2d [n_max, 2], pts3d [n_max, 3], mask [n_max] bool), valid entries first.
    """
    n = len(pts2d)
    if len(pts3d) != n:
        raise ValueError(f"pad_points: {n} 2D observations but {len(pts3d)} 3D points")
    if n > n_max:
        ids = rng.choice(n, n_max, replace=False) if rng is not None else np.arange(n_max)
        pts2d, pts3d, n = pts2d[ids], pts3d[ids], n_max
    out2d = np.zeros((n_max, 2), np.float32)
    out3d = np.zeros((n_max, 3), np.float32)
    mask = np.zeros(n_max, bool)
    out2d[:n], out3d[:n], mask[:n] = pts2d, pts3d, True
    return out2d, out3d, mask
