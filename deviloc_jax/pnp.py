"""Absolute pose from 2D-3D matches: pycolmap LO-RANSAC + non-linear refinement.

Input keypoints are in the matcher convention; they go `to_colmap` (`deviloc_jax.pixels`) before
pycolmap sees them.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import DevilocError
from .cameras import Camera
from .pixels import to_colmap

MIN_POINTS = 4


class PnPError(DevilocError, RuntimeError):
    """Pose estimation impossible (too few or degenerate matches) or failed."""


@dataclass(frozen=True)
class PnPOptions:
    """RANSAC settings: those upstream's evaluate.py runs (at most 10000 trials, confidence
    0.99999, the threshold by dataset) on the defaults of its pycolmap 0.4 (at least 1000 trials,
    min inlier ratio 0.01; today's pycolmap has 100 and 0.1)."""

    ransac: float = 12.0         # inlier threshold in pixels (pycolmap's ransac.max_error)
    max_num_trials: int = 10000
    min_num_trials: int = 1000
    confidence: float = 0.99999
    min_inlier_ratio: float = 0.01
    random_seed: int = 0         # fixed seed: reproducible poses


@dataclass
class PnPResult:
    """T: [4,4] world-to-camera; inliers: [N] bool mask over the input matches."""

    T: np.ndarray
    num_inliers: int
    inliers: np.ndarray


def estimate_pose(pts2d, pts3d, camera: Camera, options: PnPOptions = PnPOptions()) -> PnPResult:
    """Robust camera pose of a query.

    pts2d: [N,2] query keypoints (matcher convention: integer = pixel centre).
    pts3d: [N,3] world points. camera: the query's Camera (COLMAP parameters).
    Raises PnPError on fewer than 4 finite matches or when RANSAC finds no pose.
    """
    import pycolmap

    pts2d = np.asarray(pts2d, np.float64).reshape(-1, 2)
    pts3d = np.asarray(pts3d, np.float64).reshape(-1, 3)
    if len(pts2d) != len(pts3d):
        raise PnPError(f"{len(pts2d)} 2D points but {len(pts3d)} 3D points")
    finite = np.isfinite(pts2d).all(1) & np.isfinite(pts3d).all(1)
    if finite.sum() < MIN_POINTS:
        raise PnPError(f"PnP needs at least {MIN_POINTS} finite 2D-3D matches, got {int(finite.sum())}")
    est = pycolmap.AbsolutePoseEstimationOptions()
    est.ransac.max_error = float(options.ransac)
    est.ransac.max_num_trials = int(options.max_num_trials)
    est.ransac.min_num_trials = int(options.min_num_trials)
    est.ransac.confidence = float(options.confidence)
    est.ransac.min_inlier_ratio = float(options.min_inlier_ratio)
    est.ransac.random_seed = int(options.random_seed)
    ref = pycolmap.AbsolutePoseRefinementOptions()
    ref.refine_focal_length = False
    ref.refine_extra_params = False
    ret = pycolmap.estimate_and_refine_absolute_pose(to_colmap(pts2d[finite]), pts3d[finite],
                                                     camera.to_pycolmap(), est, ref)
    if ret is None:
        raise PnPError(f"RANSAC found no pose from {int(finite.sum())} matches "
                       f"(RANSAC threshold {options.ransac} px)")
    T = np.eye(4)
    T[:3] = ret["cam_from_world"].matrix()
    inliers = np.zeros(len(pts2d), bool)
    inliers[np.flatnonzero(finite)] = np.asarray(ret["inlier_mask"], bool)
    return PnPResult(T, int(ret["num_inliers"]), inliers)
