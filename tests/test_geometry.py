"""Camera geometry and feature sampling against independent numpy references."""
import numpy as np


def test_bilinear_sample_matches_numpy_at_every_border():
    from deviloc_jax.geometry import bilinear_sample

    rng = np.random.default_rng(0)
    H, W, C = 5, 7, 3
    fmap = rng.normal(size=(H, W, C)).astype(np.float32)

    def ref(x, y):                       # zero padding, corners at pixel centres (align_corners=True)
        out = np.zeros(C)
        for xi in (np.floor(x), np.floor(x) + 1):
            for yi in (np.floor(y), np.floor(y) + 1):
                w = (1 - abs(x - xi)) * (1 - abs(y - yi))
                if 0 <= xi <= W - 1 and 0 <= yi <= H - 1:
                    out += w * fmap[int(yi), int(xi)]
        return out

    xy = np.array([[0, 0], [W - 1, H - 1], [W - 1, 0], [0, H - 1], [W - 1.0, 2.3], [W - 1.5, H - 1.25],
                   [-0.5, 1.0], [W - 0.5, 1.0], [3.2, -0.7], [2.0, H - 0.4], [W, H], [-1, -1], [2.5, 1.5]],
                  np.float32)
    got = np.asarray(bilinear_sample(fmap, xy))
    want = np.stack([ref(float(x), float(y)) for x, y in xy])
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(got[1], fmap[H - 1, W - 1], rtol=1e-6)     # the last column and row are read


def _rotation(a):
    a = np.asarray(a, np.float64)
    th = np.linalg.norm(a)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]]) / th
    return np.eye(3) + np.sin(th) * k + (1 - np.cos(th)) * k @ k


def test_camera_transforms_and_projection_against_numpy():
    from deviloc_jax.geometry import cam_to_world, project, world_to_cam

    rng = np.random.default_rng(1)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = _rotation([0.3, -0.5, 0.2]), [0.7, -1.1, 2.3]
    K = np.array([[500.0, 0, 320], [0, 480, 240], [0, 0, 1]])
    X = rng.normal(size=(20, 3)) * 2
    cam = X @ T[:3, :3].T + T[:3, 3]
    f32 = lambda a: np.asarray(a, np.float32)  # noqa: E731
    np.testing.assert_allclose(world_to_cam(f32(T), f32(X)), cam, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(cam_to_world(f32(T), f32(cam)), X, rtol=1e-5, atol=1e-5)
    # depths 0.5 and 2 in front; exactly 0 and negative not
    Xc = np.array([[0.1, 0.2, 0.5], [-0.3, 0.1, 2.0], [0.2, 0.2, 0.0], [0.1, -0.1, -1.0]])
    Xw = (Xc - T[:3, 3]) @ T[:3, :3]
    uv, depth, front = project(f32(K), f32(T), f32(Xw))
    np.testing.assert_array_equal(np.asarray(front), [True, True, False, False])
    np.testing.assert_allclose(np.asarray(depth), Xc[:, 2], atol=1e-5)
    want = Xc[:2, :2] / Xc[:2, 2:] * [500, 480] + [320, 240]
    np.testing.assert_allclose(np.asarray(uv)[:2], want, rtol=1e-5, atol=1e-3)


def test_nearest_sample_zero_pads_each_side_of_a_non_square_map():
    from deviloc_jax.geometry import nearest_sample

    H, W = 3, 5
    fmap = (np.arange(H * W, dtype=np.float32).reshape(H, W, 1) + 1)
    xy = np.array([[0, 0], [W - 1, H - 1], [W - 1.4, H - 1.4], [2.5, 1.0], [3.5, 1.0],        # inside
                   [W - 0.4, 1], [-0.6, 1], [1, H - 0.4], [1, -0.6], [W, 0], [0, H], [W + 1, H + 1]],
                  np.float32)                                                             # outside, one side each
    want = [fmap[0, 0], fmap[H - 1, W - 1], fmap[H - 1, W - 1], fmap[1, 2], fmap[1, 4]] + [[0.0]] * 7
    np.testing.assert_array_equal(np.asarray(nearest_sample(fmap, xy)), np.array(want, np.float32))
