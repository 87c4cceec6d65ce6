"""Synthetic scene generator: determinism, exact depth, point-cloud geometry, export."""
import cv2
import numpy as np
import pytest

from deviloc_jax.datasets.synthetic import make_scene, visible_points

SMALL = dict(n_mapping=4, n_queries=2, hw=(120, 160), tex_size=128, n_boxes=2, max_corners=150)


@pytest.fixture(scope="module")
def scene():
    return make_scene(3, **SMALL)


def test_deterministic_from_seed(scene):
    again = make_scene(3, **SMALL)
    for a, b in zip(scene.mapping + scene.queries, again.mapping + again.queries):
        np.testing.assert_array_equal(a.image, b.image)
        np.testing.assert_array_equal(a.depth, b.depth)
        np.testing.assert_array_equal(a.T, b.T)
    np.testing.assert_array_equal(scene.points3d, again.points3d)
    for a, b in zip(scene.obs_xy, again.obs_xy):
        np.testing.assert_array_equal(a, b)
    other = make_scene(4, **SMALL)
    assert not np.array_equal(other.mapping[0].image, scene.mapping[0].image)


def test_depth_is_exact_surface_distance(scene):
    """Back-projected depth pixels lie on the plane of some quad, within the quad."""
    v = scene.mapping[1]
    ys, xs = np.nonzero(v.depth > 0)
    pick = np.random.default_rng(0).choice(len(xs), 300, replace=False)
    pix = np.stack([xs[pick], ys[pick], np.ones(300)], 1)
    cam = pix @ np.linalg.inv(v.K.astype(np.float64)).T * v.depth[ys[pick], xs[pick], None]
    R, t = v.T[:3, :3].astype(np.float64), v.T[:3, 3].astype(np.float64)
    world = (cam - t) @ R
    best = np.full(300, np.inf)
    for q in scene.quads:
        rel = world - q.origin
        s, tt = rel @ q.u / (q.u @ q.u), rel @ q.v / (q.v @ q.v)
        inside = (s > -1e-3) & (s < 1 + 1e-3) & (tt > -1e-3) & (tt < 1 + 1e-3)
        best = np.where(inside, np.minimum(best, np.abs(rel @ q.normal)), best)
    # float32 depth of surfaces 2-25 m away: 1e-6 relative
    assert np.all(best < 1e-4 * np.linalg.norm(cam, axis=1))
    assert (v.depth == 0).mean() < 0.5        # sky is a minority of the view


def test_observations_land_where_depth_says(scene):
    """Exact points project onto their 2D observations (up to the detector noise) with the
    rendered depth; noisy inliers stay close; outliers are far off along the ray."""
    assert len(scene.points3d) > 100
    for i, m in enumerate(scene.mapping):
        ids, xy = scene.obs_ids[i], scene.obs_xy[i]
        assert len(ids) > 20 and visible_points(scene.points_true[ids], m).all()
        cam = scene.points_true[ids].astype(np.float64) @ m.T[:3, :3].T + m.T[:3, 3]
        uv = (cam / cam[:, 2:]) @ m.K.T.astype(np.float64)
        err = np.linalg.norm(uv[:, :2] - xy, axis=1)
        assert np.median(err) < 1.5 and err.max() < 5.0            # 0.7 px noise
        px = np.clip(np.round(xy).astype(int), 0, [m.depth.shape[1] - 1, m.depth.shape[0] - 1])
        d = m.depth[px[:, 1], px[:, 0]]
        inl = ~scene.outlier[ids]
        noisy = scene.points3d[ids].astype(np.float64) @ m.T[:3, :3].T + m.T[:3, 3]
        rel = np.abs(noisy[:, 2] - d) / d
        assert np.median(rel[inl]) < 0.02                         # jittered inliers on the surface
    assert 0 < scene.outlier.mean() < 0.15
    off = np.linalg.norm(scene.points3d - scene.points_true, axis=1)
    assert np.median(off[scene.outlier]) > 5 * np.median(off[~scene.outlier])


def test_textures_are_matchable():
    """SIFT matches between neighbouring views are many and mostly geometrically correct."""
    scene = make_scene(3, n_mapping=5, n_queries=0, hw=(240, 320), tex_size=256, n_boxes=2, max_corners=50)
    a, b = scene.mapping[1], scene.mapping[2]
    sift = cv2.SIFT_create()
    ka, da = sift.detectAndCompute(cv2.cvtColor(a.image, cv2.COLOR_RGB2GRAY), None)
    kb, db = sift.detectAndCompute(cv2.cvtColor(b.image, cv2.COLOR_RGB2GRAY), None)
    pairs = [m for m, n in cv2.BFMatcher().knnMatch(da, db, k=2) if m.distance < 0.8 * n.distance]
    assert len(pairs) > 60
    pa = np.array([ka[m.queryIdx].pt for m in pairs])
    pb = np.array([kb[m.trainIdx].pt for m in pairs])
    d = a.depth[np.round(pa[:, 1]).astype(int), np.round(pa[:, 0]).astype(int)].astype(np.float64)
    ok = d > 0
    cam = np.c_[pa, np.ones(len(pa))] @ np.linalg.inv(a.K.astype(np.float64)).T * d[:, None]
    world = (cam - a.T[:3, 3]) @ a.T[:3, :3]
    cb = world @ b.T[:3, :3].T + b.T[:3, 3]
    uv = (cb / cb[:, 2:]) @ b.K.T.astype(np.float64)
    err = np.linalg.norm(uv[:, :2] - pb, axis=1)[ok]
    assert np.mean(err < 3.0) > 0.6


def test_samples_and_export(scene, tmp_path):
    samples = scene.query_samples(topk=2)
    assert len(samples) == 2 and all(len(s.refs) == 2 for s in samples)
    s = samples[0]
    assert s.image.shape == (120, 160, 3) and s.depth.shape == (120, 160)
    assert s.refs[0].obs_pts2d.shape[0] == s.refs[0].obs_pts3d.shape[0] > 0
    cov = scene.covisibility(scene.queries[0])
    names = [r.name for r in s.refs]
    assert names == [scene.mapping[i].name for i in np.argsort(-cov, kind="stable")[:2]]

    import pycolmap

    from deviloc_jax.maps import SceneMap

    out = scene.write(tmp_path / "scene")
    rec = pycolmap.Reconstruction(str(out / "sfm"))
    assert rec.num_images() == 4
    assert rec.num_points3D() == len(np.unique(np.concatenate(scene.obs_ids)))
    img = next(im for im in rec.images.values() if im.name == "map001.png")
    T = np.eye(4)
    T[:3] = img.cam_from_world().matrix()
    np.testing.assert_allclose(T, scene.mapping[1].T, atol=1e-5)
    smap = SceneMap.from_colmap(out / "sfm", out / "images")
    obs = smap.observed("map001.png", max_obs=10_000)
    np.testing.assert_allclose(np.sort(obs.xy[obs.valid][:, 0]), np.sort(scene.obs_xy[1][:, 0]), atol=1e-4)
    assert (out / "queries.json").exists() and (out / "images" / "query000.png").exists()
