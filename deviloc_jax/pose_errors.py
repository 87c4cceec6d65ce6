"""Pose maths for evaluation: rotation, direction and pose errors, AUC of pose errors, similarity
alignment of camera centres, reprojection residuals and errors under a pose."""
from __future__ import annotations

import numpy as np

from .cameras import camera_center
from .pixels import from_colmap


def nearest_rotation(R) -> np.ndarray:
    """The rotation matrix closest to R [3,3] (Frobenius; SVD projection onto SO(3))."""
    U, _, Vt = np.linalg.svd(np.asarray(R, np.float64))
    return U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt


def rotation_error_deg(R_est, R_gt) -> float:
    """Angle in degrees of the rotation taking R_gt to R_est ([3,3] each).

    Both are first projected onto SO(3) (ground truth is often orthonormal only to ~1e-6), and
    the angle is atan2(|skew part|, (trace - 1) / 2): exact near 0 and 180 deg, where arccos of
    the trace loses half the digits (it returns 0 or ~0.06 deg for 0.02 deg)."""
    R = nearest_rotation(R_gt).T @ nearest_rotation(R_est)
    s = 0.5 * np.linalg.norm([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    return float(np.degrees(np.arctan2(s, 0.5 * (np.trace(R) - 1.0))))


def direction_error_deg(a, b) -> float:
    """Angle in degrees between vectors a and b ([3] each), atan2 form (exact near 0 and 180)."""
    a, b = np.asarray([a, b], np.float64)
    return float(np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b)), a @ b)))


def pose_error(T_est, T_gt) -> tuple[float, float]:
    """(camera-centre error in map units, rotation error in degrees) of world-to-camera poses."""
    return (float(np.linalg.norm(camera_center(T_est) - camera_center(T_gt))),
            rotation_error_deg(np.asarray(T_est)[:3, :3], np.asarray(T_gt)[:3, :3]))

def angular_errors(R_est, t_est, R_gt, t_gt, up_to_sign: bool = False) -> tuple[float, float]:
    """Angular errors of an estimated pose against the true one (relative poses, upstream DeViLoc's
    pose AUC).

    R_est, R_gt: [3, 3] rotations; t_est, t_gt: [3] translations (only their directions compared).
    up_to_sign: the translation direction counts up to its sign, min(e, 180 - e), as upstream
      DeViLoc's `absolute_pose_error` does.
    Returns (rotation error, translation-direction error) in degrees.
    """
    t_err = direction_error_deg(t_est, t_gt)
    return rotation_error_deg(R_est, R_gt), min(t_err, 180 - t_err) if up_to_sign else t_err


def similarity_from_centres(src, dst) -> tuple[float, np.ndarray, np.ndarray]:
    """The similarity x -> s R x + t that best maps camera centres src [n, 3] onto dst [n, 3]
    (least squares, Umeyama; n >= 3 not all on a line). Returns (s, R [3, 3], t [3])."""
    src, dst = np.asarray(src, np.float64), np.asarray(dst, np.float64)
    if len(src) < 3 or src.shape != dst.shape:
        raise ValueError(f"a similarity needs >= 3 matching centres, got {src.shape} and {dst.shape}")
    ms, md = src.mean(0), dst.mean(0)
    a, b = src - ms, dst - md
    U, S, Vt = np.linalg.svd(b.T @ a / len(src))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    s = float(np.trace(np.diag(S) @ D) / np.mean(np.sum(a * a, axis=1)))
    return s, R, md - s * R @ ms


def transform_pose(T, s: float, R, t) -> np.ndarray:
    """A world-to-camera pose [4, 4] expressed in the frame x' = s R x + t."""
    T = np.asarray(T)        # float64 from the products below
    out = np.eye(4)
    out[:3, :3] = T[:3, :3] @ R.T
    out[:3, 3] = -out[:3, :3] @ (s * R @ camera_center(T) + t)
    return out


def pose_auc(errors, thresholds) -> dict[str, float]:
    """Area under the recall curve of pose errors (deg, inf = failure) up to each threshold,
    normalised to [0, 1] (trapezoids, as LoFTR / upstream DeViLoc) -> {"auc@<t>": value}."""
    e = np.sort(errors)
    if len(e) == 0:
        raise ValueError("pose_auc of no errors")
    e = np.concatenate([[0.0], e])   # float64 from here
    recall = np.linspace(0, 1, len(e))
    out = {}
    for t in thresholds:
        last = int(np.searchsorted(e, t))
        x = np.concatenate([e[:last], [t]])
        y = np.concatenate([recall[:last], [recall[last - 1]]])
        out[f"auc@{t:g}"] = float(np.trapezoid(y, x) / t)
    return out


def reprojection_residuals(pts2d, pts3d, camera, T) -> np.ndarray:
    """Projection minus observation of each 2D-3D match under a (ground-truth) pose: pts2d [M, 2]
    in the matcher convention, pts3d [M, 3], camera a maps.Camera (distortion applied), T [4, 4]
    world-to-camera. Points behind the camera get inf. Returns [M, 2] float64 pixels."""
    T = np.asarray(T, np.float64)          # the rest promotes to float64 from here
    cam = np.reshape(pts3d, (-1, 3)) @ T[:3, :3].T + T[:3, 3]
    res = np.full((len(cam), 2), np.inf)
    front = cam[:, 2] > 1e-9
    if front.any():
        uv = from_colmap(camera.to_pycolmap().img_from_cam(cam[front]))
        res[front] = uv - np.reshape(pts2d, (-1, 2))[front]
    return res


def reprojection_errors(pts2d, pts3d, camera, T) -> np.ndarray:
    """Pixel distance of each 2D-3D match under a pose (`reprojection_residuals`' arguments); inf
    behind the camera. Returns [M] float64."""
    return np.linalg.norm(reprojection_residuals(pts2d, pts3d, camera, T), axis=1)
