"""Training from posed image sets: the layout readers, undistortion and resizing, triangulated
depth labels, and the whole path from a folder of posed images to training samples."""
import json

import cv2
import numpy as np
import pytest

from deviloc_jax.cameras import Camera
from deviloc_jax.errors import MapError


def _rot(axis, deg):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    a = np.radians(deg)
    Kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(a) * Kx + (1 - np.cos(a)) * Kx @ Kx


def _c2w(i):
    T = np.eye(4)
    T[:3, :3] = _rot([0.2, 1, 0.1], 5 * i)
    T[:3, 3] = [0.3 * i, -0.1 * i, 0.05 * i]
    return T


def _write_png(path, shape, value, dtype=np.uint8):
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), np.full(shape, value, dtype))


def test_dvmvs_layout(tmp_path):
    from deviloc_jax.datasets.posed import detect_layout, read_posed

    K = np.array([[100.0, 0, 31.5], [0, 101.0, 23.5], [0, 0, 1]])
    np.savetxt(tmp_path / "K.txt", K)
    np.savetxt(tmp_path / "poses.txt", np.stack([_c2w(i).ravel() for i in range(3)]))
    for i in range(3):
        _write_png(tmp_path / "images" / f"{i:05d}.png", (48, 64, 3), 10 * i)
        _write_png(tmp_path / "depth" / f"{i:05d}.png", (48, 64), 1500 + i, np.uint16)
    assert detect_layout(tmp_path) == "dvmvs"
    p = read_posed(tmp_path)
    assert p.names == ["00000.png", "00001.png", "00002.png"]
    np.testing.assert_allclose(p.poses["00001.png"] @ _c2w(1), np.eye(4), atol=1e-12)   # camera-to-world on file
    cam = p.cameras["00002.png"]
    assert (cam.model, cam.width, cam.height) == ("PINHOLE", 64, 48)
    np.testing.assert_allclose(cam.K_center(), K)                 # OpenCV centres on file, COLMAP's in Camera
    d = p.depth("00001.png")
    assert d.dtype == np.float32 and d.shape == (48, 64) and d[0, 0] == pytest.approx(1.501)
    bad = np.stack([_c2w(i).ravel() for i in range(3)])
    bad[1, 0] = np.nan
    np.savetxt(tmp_path / "poses.txt", bad)
    with pytest.raises(MapError, match="poses.txt line 2: the pose has non-finite entries"):
        read_posed(tmp_path)


def test_idr_layout(tmp_path):
    from deviloc_jax.datasets.posed import read_posed

    K = np.array([[500.0, 0, 320.0], [0, 505.0, 239.0], [0, 0, 1]])
    mats = {}
    for i in range(2):
        w2c = np.linalg.inv(_c2w(i + 1))
        P = np.eye(4)
        P[:3, :4] = K @ w2c[:3, :4]
        mats[f"world_mat_{i}"] = 3.7 * P                        # any scale: the decomposition normalises
        _write_png(tmp_path / "image" / f"{i:06d}.png", (480, 640, 3), 50)
    np.savez(tmp_path / "cameras.npz", **mats)
    p = read_posed(tmp_path)
    for i, n in enumerate(p.names):
        np.testing.assert_allclose(p.poses[n], np.linalg.inv(_c2w(i + 1)), atol=1e-9)
        np.testing.assert_allclose(p.cameras[n].K_center(), K, atol=1e-9)
    np.savez(tmp_path / "cameras.npz", world_mat_0=mats["world_mat_0"], evil=np.array([object()], dtype=object))
    with pytest.raises(ValueError, match="pickled"):
        read_posed(tmp_path)


def test_nerf_layout_axes(tmp_path):
    from deviloc_jax.datasets.posed import read_posed

    # a camera at (0, 0, 5) looking at the origin: OpenGL looks down its -z axis
    c2w_gl = np.eye(4)
    c2w_gl[:3, 3] = [0, 0, 5]
    frames = [{"file_path": "images/a.jpg", "transform_matrix": c2w_gl.tolist()},
              {"file_path": "images/missing.jpg", "transform_matrix": c2w_gl.tolist()}]
    meta = {"w": 64, "h": 48, "fl_x": 60.0, "fl_y": 61.0, "cx": 32.0, "cy": 24.0, "k1": 0.01, "k2": 0.0,
            "p1": 0.0, "p2": 0.0, "frames": frames}
    (tmp_path / "transforms.json").write_text(json.dumps(meta))
    _write_png(tmp_path / "images" / "a.jpg", (48, 64, 3), 0)
    p = read_posed(tmp_path)
    assert p.names == ["images/a.jpg"]                            # frames without an image are left out
    T = p.poses["images/a.jpg"]
    assert (T[:3, :3] @ [0, 0, 0] + T[:3, 3])[2] == pytest.approx(5.0)   # the origin is 5 m in front
    assert p.cameras["images/a.jpg"].model == "OPENCV"


def test_rectify_undistorts_and_resizes():
    from deviloc_jax.train.scenes import _rectify

    cam = Camera("OPENCV", 400, 300, (300.0, 310.0, 200.0, 150.0, -0.2, 0.05, 0.001, -0.002))
    X = np.array([[0.4, -0.3, 1.0], [-0.5, 0.35, 1.0], [0.0, 0.0, 1.0]])
    img = np.zeros((300, 400), np.uint8)
    for uv in np.asarray(cam.to_pycolmap().img_from_cam(X)) - 0.5:        # dots where the lens puts them
        cv2.circle(img, tuple(np.round(uv * 16).astype(int)), 3 * 16, 255, -1, shift=4)
    out, pin = _rectify(img, cam, image_size=200)
    assert out.shape == (150, 200) and pin.model == "PINHOLE" and (pin.width, pin.height) == (200, 150)
    n, lab, stats, cents = cv2.connectedComponentsWithStats((out > 60).astype(np.uint8))
    want = np.asarray(pin.to_pycolmap().img_from_cam(X)) - 0.5
    found = cents[1:]
    d = np.linalg.norm(found[:, None] - want[None], axis=-1).min(0)
    assert n == 4 and d.max() < 0.35, d


def test_triangulated_depth_labels_match_the_scene():
    """Exact matches of a synthetic scene, each point seen by every reference (so links are
    exact, no affine move): labels (query ray + >= 2 references) equal the true depth at
    their pixels; pixels without a match stay 0."""
    from deviloc_jax.datasets.synthetic import make_scene
    from deviloc_jax.train.features import triangulated_depth

    scene = make_scene(seed=3, n_mapping=6, n_queries=1, hw=(96, 128), max_corners=100)
    sample = scene.query_samples(3)[0]
    H, W = sample.depth.shape
    ys, xs = np.nonzero(sample.depth > 0)
    rng = np.random.default_rng(0)
    pick = rng.choice(len(xs), 300, replace=False)
    kq0 = np.stack([xs[pick], ys[pick]], 1).astype(np.float64)
    d = sample.depth[ys[pick], xs[pick]].astype(np.float64)
    Kq, Tq = sample.K.astype(np.float64), sample.T.astype(np.float64)
    world = ((np.c_[kq0, np.ones(len(kq0))] @ np.linalg.inv(Kq).T) * d[:, None] - Tq[:3, 3]) @ Tq[:3, :3]
    V = len(sample.refs)
    kq, kr, valid = np.zeros((V, 300, 2)), np.zeros((V, 300, 2)), np.zeros((V, 300), bool)
    for v, r in enumerate(sample.refs):
        c = world @ r.T[:3, :3].T.astype(np.float64) + r.T[:3, 3]
        uv = c[:, :2] / c[:, 2:] @ r.K[:2, :2].T + r.K[:2, 2]
        valid[v] = (c[:, 2] > 0) & (uv[:, 0] >= 0) & (uv[:, 0] <= W - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= H - 1)
        kq[v], kr[v] = kq0, uv
    valid[:] = valid.all(0)
    labels = triangulated_depth(sample, kq, kr, valid)
    has = labels > 0
    assert has.sum() > 60
    np.testing.assert_allclose(labels[has], sample.depth[has], rtol=1e-4)
    seen = np.zeros((H, W), bool)
    seen[ys[pick][valid[0]], xs[pick][valid[0]]] = True
    assert not (has & ~seen).any()
