"""PnP: pose recovery in the matcher pixel convention, outliers, degenerate input."""
import numpy as np
import pytest

from deviloc_jax.cameras import Camera, qvec_to_rotmat
from deviloc_jax.pnp import PnPError, PnPOptions, estimate_pose


def _scene(n=200, seed=0):
    rng = np.random.default_rng(seed)
    cam = Camera("SIMPLE_RADIAL", 640, 480, (500.0, 320.0, 240.0, 0.0))
    T = np.eye(4)
    T[:3, :3] = qvec_to_rotmat([0.95, 0.05, -0.2, 0.1])
    T[:3, 3] = [0.3, -0.2, 1.0]
    cam_pts = np.c_[rng.uniform(-2, 2, (n, 2)), rng.uniform(4, 8, n)]
    world = (cam_pts - T[:3, 3]) @ T[:3, :3]
    K = cam.K_center()
    uv = cam_pts[:, :2] / cam_pts[:, 2:] * K[0, 0] + K[:2, 2]  # matcher convention
    return cam, T, world, uv


def test_exact_pose_in_matcher_convention():
    cam, T, world, uv = _scene()
    res = estimate_pose(uv, world, cam)
    np.testing.assert_allclose(res.T, T, atol=1e-6)
    assert res.num_inliers == len(uv) and res.inliers.all()
    # forgetting the +0.5 (feeding COLMAP-convention points twice) shifts the pose
    off = estimate_pose(uv + 0.5, world, cam)
    assert np.abs(off.T - T).max() > 1e-4


def test_outliers_rejected_and_nonfinite_ignored():
    cam, T, world, uv = _scene(seed=1)
    rng = np.random.default_rng(2)
    bad = rng.choice(len(uv), 60, replace=False)
    uv = uv.copy()
    uv[bad] = rng.uniform(0, 480, (60, 2))
    uv[0] = np.nan
    res = estimate_pose(uv, world, cam, PnPOptions(ransac=4.0))
    np.testing.assert_allclose(res.T, T, atol=1e-5)
    expect = np.ones(len(uv), bool)
    expect[bad] = False
    expect[0] = False
    # random outliers can land within 4 px by chance; all true points are inliers
    assert res.inliers[expect].all() and res.inliers.sum() <= expect.sum() + 3
    assert not res.inliers[0]


def test_degenerate_input_raises():
    cam, T, world, uv = _scene(n=10)
    with pytest.raises(PnPError, match="at least 4"):
        estimate_pose(uv[:3], world[:3], cam)
    with pytest.raises(PnPError, match="2D points but"):
        estimate_pose(uv[:5], world[:4], cam)
    with pytest.raises(PnPError, match="no pose"):
        estimate_pose(np.zeros((10, 2)) + 5, np.zeros((10, 3)) + [0, 0, 5], cam)
