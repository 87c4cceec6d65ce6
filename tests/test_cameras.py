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
    assert K1.dtype == np.float32 and d1.dtype == np.float32 and d1.shape == (8,)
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


def test_camera_validation_names_the_problem():
    from deviloc_jax.cameras import Camera

    with pytest.raises(MapError, match=r"SIMPLE_PINHOLE camera has non-finite parameters \(nan"):
        Camera("SIMPLE_PINHOLE", 10, 10, (float("nan"), 5, 5))
    with pytest.raises(MapError, match="PINHOLE camera has a non-positive focal length"):
        Camera("PINHOLE", 10, 10, (100, 0, 5, 5))           # fy only
    with pytest.raises(MapError, match="non-positive focal length"):
        Camera("PINHOLE", 10, 10, (-1, 100, 5, 5))
    with pytest.raises(MapError, match="non-positive focal length"):
        Camera("PINHOLE", 10, 10, (0, 100, 5, 5))
    with pytest.raises(MapError, match="camera size must be positive, got 0x10"):
        Camera("PINHOLE", 0, 10, (100, 100, 5, 5))
    with pytest.raises(MapError, match="camera size must be positive, got 10x0"):
        Camera("PINHOLE", 10, 0, (100, 100, 5, 5))
    assert Camera("PINHOLE", 1, 1, (1, 1, 0, 0)).width == 1  # the smallest valid camera
    c = Camera("SIMPLE_PINHOLE", 10, 10, (100, 5, 5))
    assert c.params == (100.0, 5.0, 5.0) and all(type(p) is float for p in c.params)
    with pytest.raises(MapError, match=r"camera line needs NAME MODEL WIDTH HEIGHT PARAMS..., got 'q PINHOLE 1 1'"):
        Camera.from_line("q PINHOLE 1 1")
    name, one = Camera.from_line("q SIMPLE_PINHOLE 3 4 7 1.5 2")
    assert name == "q" and (one.width, one.height, one.params) == (3, 4, (7.0, 1.5, 2.0))
    with pytest.raises(MapError, match="takes 3 parameters, got 1"):
        Camera.from_line("q SIMPLE_PINHOLE 3 4 7")


def test_intrinsics_of_every_model_and_both_pixel_conventions():
    from deviloc_jax.cameras import MODELS, Camera

    for model, spec in MODELS.items():
        params = tuple(range(10, 10 + spec.n_params))
        K = Camera(model, 640, 480, params).K()
        i_fx, i_fy, i_cx, i_cy = spec.focal_pp
        np.testing.assert_array_equal(K, [[params[i_fx], 0, params[i_cx]], [0, params[i_fy], params[i_cy]], [0, 0, 1]])
        assert K.dtype == np.float64
    cam = Camera("PINHOLE", 640, 480, (500, 510, 320, 240))
    np.testing.assert_array_equal(cam.K_center(), [[500, 0, 319.5], [0, 510, 239.5], [0, 0, 1]])
    np.testing.assert_array_equal(cam.K(), [[500, 0, 320], [0, 510, 240], [0, 0, 1]])   # K_center copies
    back = Camera.from_K_center(cam.K_center(), 640, 480)
    assert back == cam
    Kc = cam.K_center()
    Camera.from_K_center(Kc, 640, 480)
    assert Kc[0, 2] == 319.5                                   # the caller's K is not changed
    ints = Camera.from_K_center([[500, 0, 319], [0, 510, 239], [0, 0, 1]], 640, 480)   # an integer K
    assert ints.params == (500, 510, 319.5, 239.5)
    assert Camera.pinhole([[1, 0, 2], [0, 3, 4], [0, 0, 1]], 5.0, 6.0) == Camera("PINHOLE", 5, 6, (1, 3, 2, 4))


def test_lines_and_pycolmap_roundtrip():
    from deviloc_jax.cameras import Camera

    cam = Camera("OPENCV", 1024, 768, (800.5, 801.25, 512.1, 384.9, -0.1, 0.01, 1e-3, -2e-3))
    line = cam.to_line("a b/q.jpg".replace(" ", "_"))
    assert line.split()[:4] == ["a_b/q.jpg", "OPENCV", "1024", "768"]
    assert Camera.from_line(line) == ("a_b/q.jpg", cam)
    pc = cam.to_pycolmap()
    assert pc.model.name == "OPENCV" and (pc.width, pc.height) == (1024, 768)
    assert Camera.from_pycolmap(pc) == cam
    # pixels in the matcher convention: integer = pixel centre; the principal point's pixel maps to the axis
    pinhole = Camera("PINHOLE", 640, 480, (500, 400, 320, 240))
    np.testing.assert_allclose(pinhole.cam_from_img([[319.5, 239.5], [819.5, 639.5]]), [[0, 0], [1, 1]], atol=1e-12)
    radial = Camera("SIMPLE_RADIAL", 640, 480, (500, 320, 240, 0.1))
    xy = radial.cam_from_img(np.array([519.5, 239.5]))
    x = xy[0, 0]                                               # undistorted: x (1 + 0.1 x^2) = (520 - 320) / 500
    assert xy.shape == (1, 2) and x < 0.4 and x * (1 + 0.1 * x * x) == pytest.approx(0.4) and xy[0, 1] == pytest.approx(0)


def test_scaling_is_x_then_y():
    from deviloc_jax.cameras import Camera

    cam = Camera("PINHOLE", 1000, 600, (800, 810, 500, 300))
    s = cam.scaled(0.5, 0.25)
    assert (s.width, s.height) == (500, 150) and s.params == (400, 202.5, 250, 75)
    assert cam.scaled(0.5) == Camera("PINHOLE", 500, 300, (400, 405, 250, 150))
    odd = Camera("SIMPLE_RADIAL", 1001, 601, (800, 500.5, 300.5, 0.02)).scaled(0.5)
    assert (odd.width, odd.height) == (500, 300) and odd.params == (400, 250.25, 150.25, 0.02)   # half to even
    with pytest.raises(MapError, match=r"SIMPLE_RADIAL has one focal length: cannot scale by \(0.5, 0.25\)"):
        Camera("SIMPLE_RADIAL", 100, 100, (80, 50, 50, 0)).scaled(0.5, 0.25)
    near = Camera("SIMPLE_RADIAL", 100, 100, (80, 50, 50, 0)).scaled(0.5, 0.5 + 5e-7)
    assert near.params[0] == 40                               # within 1e-6: one focal, scaled by sx
    with pytest.raises(MapError, match="one focal length"):
        Camera("SIMPLE_RADIAL", 100, 100, (80, 50, 50, 0)).scaled(0.5, 0.5 + 2e-6)


def test_pose_checks_and_centres():
    from deviloc_jax.cameras import camera_center, check_pose

    T = np.eye(4)
    T[:3, :3] = qvec_to_rotmat([0.9, 0.1, -0.3, 0.2])
    T[:3, 3] = [1, 2, 3]
    out = check_pose(T.astype(np.float32), "x")
    assert out.dtype == np.float64 and out.shape == (4, 4)
    np.testing.assert_allclose(camera_center(T), -T[:3, :3].T @ [1, 2, 3])
    assert camera_center(T.astype(np.float32)).dtype == np.float64
    np.testing.assert_allclose(T[:3, :3] @ camera_center(T) + T[:3, 3], 0, atol=1e-12)
    with pytest.raises(MapError, match=r"pose.txt: a pose is 4x4, got shape \(3, 4\)"):
        check_pose(T[:3], "pose.txt")
    bad = T.copy()
    bad[0, 3] = np.inf
    with pytest.raises(MapError, match="p: the pose has non-finite entries"):
        check_pose(bad, "p")
    mirrored = T.copy()
    mirrored[:3, 0] *= -1
    with pytest.raises(MapError, match=r"p: the rotation is not a rotation \(R R\^T - I up to .*, det -1\)"):
        check_pose(mirrored, "p")
    sheared = T.copy()
    sheared[0, 1] += 2e-3
    R = sheared[:3, :3]
    off = f"{np.abs(R @ R.T - np.eye(3)).max():.2g}"
    assert off.startswith("0.00")
    det = f"{np.linalg.det(R):.3g}"
    with pytest.raises(MapError, match=rf"not a rotation \(R R\^T - I up to {off}, det {det}\)"):
        check_pose(sheared, "p")
    slightly = T.copy()
    slightly[0, 1] += 4e-4                                      # within 1e-3: accepted (ground truth rounding)
    check_pose(slightly, "p")
    last = T.copy()
    last[3, 0] = 1e-6
    with pytest.raises(MapError, match="p: the last row of a pose must be 0 0 0 1"):
        check_pose(last, "p")
    last[3, 0] = 1e-10
    check_pose(last, "p")


def test_quaternion_conventions_of_results_files():
    """(w, x, y, z) order, normalised on the way in, w >= 0 on the way out (the sign
    visuallocalization.net and hloc write)."""
    q = np.array([0.9, 0.1, -0.3, 0.2])
    np.testing.assert_allclose(qvec_to_rotmat(3 * q), qvec_to_rotmat(q), atol=1e-12)
    np.testing.assert_allclose(qvec_to_rotmat(-q), qvec_to_rotmat(q), atol=1e-12)
    R = qvec_to_rotmat(q)
    out = rotmat_to_qvec(R)
    np.testing.assert_allclose(out, q / np.linalg.norm(q), atol=1e-12)
    flip = qvec_to_rotmat([-0.2, 0.5, 0.5, 0.5])                # w < 0 in, w > 0 out
    np.testing.assert_allclose(rotmat_to_qvec(flip), -np.array([-0.2, 0.5, 0.5, 0.5]) / np.linalg.norm([-0.2, .5, .5, .5]),
                               atol=1e-12)
    half = np.sqrt(0.5)                                          # 90 deg about x: (w, x, y, z) not (x, y, z, w)
    np.testing.assert_allclose(rotmat_to_qvec([[1, 0, 0], [0, 0, -1], [0, 1, 0]]), [half, half, 0, 0], atol=1e-12)
    np.testing.assert_allclose(rotmat_to_qvec(np.eye(3)), [1, 0, 0, 0], atol=1e-12)


def test_undistort_inverts_all_eight_coefficients():
    """Every coefficient of OpenCV's rational model (k1, k2, p1, p2, k3, k4, k5, k6), one at a time
    and all together: distorting by the model's definition, then undistorting, gives the points
    back; the default is kornia's 5 iterations."""
    rng = np.random.default_rng(5)
    und = rng.uniform([40, 30], [280, 210], (40, 2))
    full = np.array([-0.2, 0.05, 1e-3, -2e-3, 0.03, 0.1, -0.05, 0.02])

    def distort(p, d):
        k1, k2, p1, p2, k3, k4, k5, k6 = d
        x, y = (p[:, 0] - K[0, 2]) / K[0, 0], (p[:, 1] - K[1, 2]) / K[1, 1]
        r2 = x * x + y * y
        rad = (1 + k1 * r2 + k2 * r2 ** 2 + k3 * r2 ** 3) / (1 + k4 * r2 + k5 * r2 ** 2 + k6 * r2 ** 3)
        xd = x * rad + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * rad + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        return np.stack([xd * K[0, 0] + K[0, 2], yd * K[1, 1] + K[1, 2]], -1)

    for i in range(9):
        d = full if i == 8 else full * np.eye(8)[i] * (30 if i >= 4 else 1)
        dist_pts = distort(und, d)
        assert np.abs(dist_pts - und).max() > 0.05, i
        got = np.asarray(undistort_points(jnp.asarray(dist_pts, jnp.float32), K, d.astype(np.float32), num_iters=40))
        assert got.shape == (40, 2)
        np.testing.assert_allclose(got, und, atol=2e-3, err_msg=f"coefficient {i}")
    strong = distort(und, 3 * full).astype(np.float32)
    five = np.asarray(undistort_points(jnp.asarray(strong), K, (3 * full).astype(np.float32)))
    np.testing.assert_array_equal(five, np.asarray(undistort_points(jnp.asarray(strong), K, (3 * full).astype(np.float32),
                                                                    num_iters=5)))
    six = np.asarray(undistort_points(jnp.asarray(strong), K, (3 * full).astype(np.float32), num_iters=6))
    assert np.abs(five - six).max() > 1e-4


def test_half_turns_keep_pycolmaps_quaternion():
    """w = 0 exactly (a half turn): the quaternion is pycolmap's, not flipped."""
    import pycolmap

    for R in (np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]), np.diag([-1.0, -1, 1])):
        xyzw = pycolmap.Rotation3d(R).quat
        np.testing.assert_array_equal(rotmat_to_qvec(R), [xyzw[3], xyzw[0], xyzw[1], xyzw[2]])
        assert rotmat_to_qvec(R)[0] == 0
