"""Cameras: the COLMAP model table, OpenCV forms, quaternions, undistortion."""
import jax.numpy as jnp
import numpy as np
import pytest

from deviloc_jax.cameras import qvec_to_rotmat, rotmat_to_qvec, undistort_points
from deviloc_jax.errors import MapError

K = np.array([[400.0, 0, 160], [0, 420, 120], [0, 0, 1]], np.float32)


def test_undistort_inverts_opencv_distortion():
    rng = np.random.default_rng(4)
    dist = np.array([-0.12, 0.03, 1e-3, -5e-4, 0, 0, 0, 0], np.float32)
    und = rng.uniform([20, 20], [300, 220], (50, 2)).astype(np.float32)
    x = (und[:, 0] - K[0, 2]) / K[0, 0]
    y = (und[:, 1] - K[1, 2]) / K[1, 1]
    r2 = x * x + y * y
    rad = 1 + dist[0] * r2 + dist[1] * r2 ** 2
    xd = x * rad + 2 * dist[2] * x * y + dist[3] * (r2 + 2 * x * x)
    yd = y * rad + dist[2] * (r2 + 2 * y * y) + 2 * dist[3] * x * y
    distorted = np.stack([xd * K[0, 0] + K[0, 2], yd * K[1, 1] + K[1, 2]], -1)
    assert np.abs(distorted - und).max() > 1.0
    np.testing.assert_allclose(undistort_points(jnp.asarray(distorted), K, dist, num_iters=20), und, atol=1e-3)
    np.testing.assert_allclose(undistort_points(jnp.asarray(und), K, np.zeros(8, np.float32)), und, atol=1e-4)



def test_opencv_form_of_colmap_cameras():
    from deviloc_jax.cameras import Camera

    K1, d1 = Camera("SIMPLE_RADIAL", 640, 480, (500, 320, 240, -0.1)).opencv()
    np.testing.assert_array_equal(K1, [[500, 0, 320], [0, 500, 240], [0, 0, 1]])
    np.testing.assert_allclose(d1, [-0.1, 0, 0, 0, 0, 0, 0, 0])
    K2, d2 = Camera("OPENCV", 640, 480, (500, 510, 320, 240, -0.1, 0.01, 1e-3, 2e-3)).opencv()
    assert K2[1, 1] == 510
    np.testing.assert_allclose(d2[:4], [-0.1, 0.01, 1e-3, 2e-3])
    _, d3 = Camera("RADIAL", 640, 480, (500, 320, 240, -0.1, 0.02)).opencv()
    np.testing.assert_allclose(d3[:2], [-0.1, 0.02])
    _, d4 = Camera("FULL_OPENCV", 640, 480, (500, 510, 320, 240, -0.1, 0.01, 1e-3, 2e-3, 1e-4, 0.2, 0.3, 0.4)).opencv()
    np.testing.assert_allclose(d4, [-0.1, 0.01, 1e-3, 2e-3, 1e-4, 0.2, 0.3, 0.4], rtol=1e-6)
    with pytest.raises(MapError, match="OPENCV_FISHEYE has no OpenCV radial-tangential form"):
        Camera("OPENCV_FISHEYE", 640, 480, (500, 510, 320, 240, 0, 0, 0, 0)).opencv()
    with pytest.raises(MapError, match="takes 4 parameters"):
        Camera("SIMPLE_RADIAL", 640, 480, (500, 320, 240))
    with pytest.raises(MapError, match="unsupported camera model 'FISHEYE'"):
        Camera("FISHEYE", 640, 480, (1, 2, 3))


def test_quaternions_are_pycolmaps():
    R = qvec_to_rotmat([0.9, 0.1, -0.3, 0.2])
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(qvec_to_rotmat(rotmat_to_qvec(R)), R, atol=1e-12)
    half = np.sqrt(0.5)                                   # 90 deg about z, worked out by hand
    np.testing.assert_allclose(qvec_to_rotmat([half, 0, 0, half]), [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    np.testing.assert_allclose(rotmat_to_qvec([[0, -1, 0], [1, 0, 0], [0, 0, 1]]), [half, 0, 0, half], atol=1e-12)
    assert rotmat_to_qvec(-np.diag([1.0, 1, -1]) @ np.diag([1.0, -1, -1]))[0] >= 0
