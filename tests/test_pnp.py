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


def test_pycolmap_gets_every_option_and_the_finite_matches_in_colmap_pixels(monkeypatch):
    import pycolmap

    cam, T, world, uv = _scene(n=60, seed=3)
    uv, world = uv.copy(), world.copy()
    uv[5] = np.inf
    world[9, 2] = np.nan
    seen = {}
    real = pycolmap.estimate_and_refine_absolute_pose

    def spy(p2, p3, camera, est, ref):
        seen.update(p2=np.array(p2), p3=np.array(p3), est=est.ransac.todict(), ref=ref, camera=camera)
        return real(p2, p3, camera, est, ref)

    monkeypatch.setattr(pycolmap, "estimate_and_refine_absolute_pose", spy)
    opts = PnPOptions(ransac=7.5, max_num_trials=321, min_num_trials=12, confidence=0.875, min_inlier_ratio=0.03,
                      random_seed=4)
    res = estimate_pose(uv.astype(np.float32), world.tolist(), cam, opts)
    keep = np.setdiff1d(np.arange(60), [5, 9])
    np.testing.assert_array_equal(seen["p2"], uv[keep].astype(np.float32).astype(np.float64) + 0.5)
    np.testing.assert_array_equal(seen["p3"], world[keep])
    est = seen["est"]
    assert (est["max_error"], est["max_num_trials"], est["min_num_trials"], est["confidence"],
            est["min_inlier_ratio"], est["random_seed"]) == (7.5, 321, 12, 0.875, 0.03, 4)
    assert not seen["ref"].refine_focal_length and not seen["ref"].refine_extra_params
    assert Camera.from_pycolmap(seen["camera"]) == cam
    assert res.inliers.shape == (60,) and res.inliers.dtype == bool and not res.inliers[5] and not res.inliers[9]
    assert res.inliers[keep].all() and res.num_inliers == 58
    np.testing.assert_allclose(res.T, T, atol=1e-5)
    assert res.T.shape == (4, 4) and res.T[3].tolist() == [0, 0, 0, 1]
    d = PnPOptions()
    assert (d.ransac, d.max_num_trials, d.min_num_trials, d.confidence, d.min_inlier_ratio, d.random_seed) == \
           (12.0, 10000, 1000, 0.99999, 0.01, 0)


def test_pnp_errors_say_how_many():
    cam, T, world, uv = _scene(n=10)
    uv = uv.copy()
    uv[:7] = np.nan
    with pytest.raises(PnPError, match="at least 4 finite 2D-3D matches, got 3"):
        estimate_pose(uv, world, cam)
    with pytest.raises(PnPError, match="^5 2D points but 4 3D points$"):
        estimate_pose(uv[:5], world[:4], cam)
    with pytest.raises(PnPError, match=r"^RANSAC found no pose from 10 matches \(RANSAC threshold 3.5 px\)$"):
        estimate_pose(np.zeros((10, 2)) + 5, np.zeros((10, 3)) + [0, 0, 5], cam, PnPOptions(ransac=3.5))


def test_four_matches_are_enough():
    cam, T, world, uv = _scene(n=4, seed=5)
    res = estimate_pose(uv, world, cam)
    assert res.num_inliers == 4
    np.testing.assert_allclose(res.T, T, atol=1e-4)
