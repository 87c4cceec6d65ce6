"""Scene maps: COLMAP reading, observed-point padding, covisibility, persistence, SIFT builder."""
import numpy as np
import pycolmap
import pytest

from deviloc_jax.cameras import Camera, qvec_to_rotmat, rotmat_to_qvec
from deviloc_jax.errors import MapError
from deviloc_jax.maps import SceneMap
from deviloc_jax.sfm import SiftMapOptions, build_sift_map


@pytest.fixture(scope="module")
def maupertuis(datasets):
    d = datasets / "maupertuis_colmap"
    return SceneMap.from_colmap(d / "reconstruction", d / "images")


def test_from_colmap_counts_and_conventions(maupertuis, datasets):
    rec = pycolmap.Reconstruction(str(datasets / "maupertuis_colmap" / "reconstruction"))
    assert maupertuis.names == ["00.jpg", "01.jpg", "02.jpg", "03.jpg"]
    assert maupertuis.points3d.shape == (1039, 3)
    assert sum(len(v) for v in maupertuis.obs_ids.values()) == 3355
    img = next(i for i in rec.images.values() if i.name == "01.jpg")
    first = next(p for p in img.points2D if p.has_point3D())
    # observations are stored in the matcher convention: COLMAP xy - 0.5
    np.testing.assert_allclose(maupertuis.obs_xy["01.jpg"][0], np.asarray(first.xy) - 0.5)
    np.testing.assert_allclose(maupertuis.points3d[maupertuis.obs_ids["01.jpg"][0]], rec.points3D[first.point3D_id].xyz)
    # reprojection with K_center lands on the observations (SfM model: sub-pixel)
    for n in maupertuis.names:
        K, T = maupertuis.cameras[n].K_center(), maupertuis.poses[n]
        X = maupertuis.points3d[maupertuis.obs_ids[n]]
        c = X @ T[:3, :3].T + T[:3, 3]
        uv = c[:, :2] / c[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2]
        assert np.median(np.linalg.norm(uv - maupertuis.obs_xy[n], axis=1)) < 1.0


def test_observed_padding_and_subsampling(maupertuis):
    n = len(maupertuis.obs_ids["00.jpg"])
    obs = maupertuis.observed("00.jpg", n + 50)
    assert obs.valid.sum() == n and not obs.valid[n:].any()
    assert np.all(obs.xyz[n:] == 0) and np.all(obs.point_id[n:] == -1)
    np.testing.assert_allclose(obs.xyz[:n], maupertuis.points3d[maupertuis.obs_ids["00.jpg"]], rtol=1e-6)
    small = maupertuis.observed("00.jpg", 100)
    assert small.valid.all() and len(set(small.point_id.tolist())) == 100
    again = maupertuis.observed("00.jpg", 100)
    np.testing.assert_array_equal(small.point_id, again.point_id)  # reproducible
    with pytest.raises(MapError, match="fewer than"):
        maupertuis.observed("00.jpg", 10, min_obs=n + 1)
    with pytest.raises(MapError, match="not a map image"):
        maupertuis.observed("nope.jpg", 10)


def test_thinned_map_is_seeded_and_drops_whole_tracks(maupertuis):
    import dataclasses

    # label every point by its index (x coordinate): the model has repeated coordinates
    m = dataclasses.replace(maupertuis, points3d=np.c_[np.arange(1039.0), maupertuis.points3d[:, 1:]])
    thin = m.thinned(0.1, seed=3)
    assert len(thin.points3d) == round(0.1 * 1039)
    again, other = m.thinned(0.1, seed=3), m.thinned(0.1, seed=4)
    np.testing.assert_array_equal(again.points3d, thin.points3d)
    assert not np.array_equal(other.points3d, thin.points3d)
    # every kept point keeps all its observations, a dropped one keeps none
    kept = thin.points3d[:, 0].astype(int)
    for n in m.names:
        want = np.isin(m.obs_ids[n], kept)
        assert 0 < want.sum() < len(want)
        np.testing.assert_array_equal(thin.obs_xy[n], m.obs_xy[n][want])
        np.testing.assert_array_equal(thin.points3d[thin.obs_ids[n]], m.points3d[m.obs_ids[n][want]])
    assert thin.names == m.names and thin.poses.keys() == m.poses.keys()
    assert len(maupertuis.thinned(1.0).points3d) == 1039
    for bad in (0.0, -0.5, 1.5, float("nan")):
        with pytest.raises(MapError, match="map fraction"):
            maupertuis.thinned(bad)


def test_subset_covisibility_and_roundtrips(maupertuis, tmp_path):
    sub = maupertuis.subset(["00.jpg", "02.jpg"])
    assert sub.names == ["00.jpg", "02.jpg"]
    seen = set(maupertuis.obs_ids["00.jpg"].tolist()) | set(maupertuis.obs_ids["02.jpg"].tolist())
    assert len(sub.points3d) == len(seen)
    np.testing.assert_allclose(sub.points3d[sub.obs_ids["02.jpg"]],
                               maupertuis.points3d[maupertuis.obs_ids["02.jpg"]])
    assert maupertuis.covisibility_clusters(["03.jpg", "00.jpg"]) == [["03.jpg", "00.jpg"]]
    # two images sharing no point form two clusters
    lonely = SceneMap(["a", "b"], {k: maupertuis.cameras["00.jpg"] for k in "ab"},
                      {k: np.eye(4) for k in "ab"}, np.zeros((2, 3)), {k: np.zeros((1, 2)) for k in "ab"},
                      {"a": np.array([0]), "b": np.array([1])}, tmp_path)
    assert lonely.covisibility_clusters(["a", "b"]) == [["a"], ["b"]]
    maupertuis.save(tmp_path / "m.npz")
    back = SceneMap.load(tmp_path / "m.npz")
    assert back.names == maupertuis.names and back.cameras == maupertuis.cameras
    np.testing.assert_array_equal(back.obs_ids["01.jpg"], maupertuis.obs_ids["01.jpg"])
    maupertuis.to_colmap(tmp_path / "txt")
    again = SceneMap.from_colmap(tmp_path / "txt", maupertuis.image_dir)
    np.testing.assert_allclose(again.points3d, maupertuis.points3d, atol=1e-9)
    for n in maupertuis.names:
        np.testing.assert_allclose(again.poses[n], maupertuis.poses[n], atol=1e-6)
        np.testing.assert_allclose(again.obs_xy[n], maupertuis.obs_xy[n], atol=1e-9)
    with pytest.raises(MapError, match="no COLMAP model"):
        SceneMap.from_colmap(tmp_path, tmp_path)


def test_camera_helpers():
    name, cam = Camera.from_line("q.jpg SIMPLE_RADIAL 1024 768 800 512 384 0.01")
    assert name == "q.jpg" and cam.model == "SIMPLE_RADIAL" and cam.params[3] == 0.01
    np.testing.assert_allclose(cam.K(), [[800, 0, 512], [0, 800, 384], [0, 0, 1]])
    np.testing.assert_allclose(cam.K_center()[:2, 2], [511.5, 383.5])
    half = cam.scaled(0.5)
    assert (half.width, half.height) == (512, 384) and half.params == (400, 256, 192, 0.01)
    with pytest.raises(MapError, match="takes 4 parameters"):
        Camera("PINHOLE", 10, 10, (1, 2, 3))
    with pytest.raises(MapError, match="unsupported camera model"):
        Camera("FOO", 10, 10, (1,))
    R = qvec_to_rotmat([0.9, 0.1, -0.3, 0.2])
    np.testing.assert_allclose(qvec_to_rotmat(rotmat_to_qvec(R)), R, atol=1e-12)


def test_sift_map_from_known_poses_is_cached(datasets, tmp_path):
    from deviloc_jax.datasets.strecha import load_scene

    scene = load_scene(datasets / "strecha" / "fountain-P11")
    names = scene.names[4:7]
    opts = SiftMapOptions(max_image_size=400, max_num_features=600)
    smap = build_sift_map(scene.image_dir, names, scene.cameras, scene.poses, opts, cache_dir=tmp_path)
    assert smap.names == names and len(smap.points3d) > 100
    for n in names:  # triangulated with the GT poses: they reproject onto their observations
        np.testing.assert_allclose(smap.poses[n], scene.poses[n], atol=1e-6)
        K, T = smap.cameras[n].K_center(), smap.poses[n]
        c = smap.points3d[smap.obs_ids[n]] @ T[:3, :3].T + T[:3, 3]
        uv = c[:, :2] / c[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2]
        assert np.median(np.linalg.norm(uv - smap.obs_xy[n], axis=1)) < 1.5
    cached = list((tmp_path / "sift_maps").glob("*.npz"))
    assert len(cached) == 1
    calls = []
    with pytest.MonkeyPatch.context() as mp:   # a cached map runs no feature extraction at all
        mp.setattr(pycolmap, "extract_features", lambda *a, **k: calls.append(a))
        again = build_sift_map(scene.image_dir, names, scene.cameras, scene.poses, opts, cache_dir=tmp_path)
    assert calls == []
    np.testing.assert_array_equal(again.points3d, smap.points3d)
    with pytest.raises(MapError, match="not found"):
        build_sift_map(scene.image_dir, ["missing.jpg", names[0]], scene.cameras, scene.poses, opts, tmp_path)


def test_broken_inputs_are_named(datasets, tmp_path):
    import shutil

    from deviloc_jax.datasets.evalset import read_query_list
    from deviloc_jax.datasets.strecha import read_camera_file
    from deviloc_jax.images import ImageReadError

    model = tmp_path / "model"
    shutil.copytree(datasets / "maupertuis_colmap" / "reconstruction", model)
    text = (model / "images.txt").read_text()
    (model / "images.txt").write_text(text[: len(text) // 3])
    with pytest.raises(MapError, match="cannot read the COLMAP model .* truncated or malformed"):
        SceneMap.from_colmap(model, datasets / "maupertuis_colmap" / "images")
    # a zero-byte map image: named before pycolmap sees it
    imgs = tmp_path / "imgs"
    shutil.copytree(datasets / "maupertuis_colmap" / "images", imgs)
    (imgs / "02.jpg").write_bytes(b"")
    cams = {n: Camera("PINHOLE", 1919, 1079, (1000.0, 1000.0, 960.0, 540.0)) for n in ("00.jpg", "02.jpg")}
    with pytest.raises(ImageReadError, match="02.jpg is an empty file"):
        build_sift_map(imgs, ["00.jpg", "02.jpg"], cams, {n: np.eye(4) for n in cams}, cache_dir=tmp_path / "c")
    # Strecha camera files: NaN focal, a non-rotation, an infinite centre
    good = (datasets / "strecha" / "fountain-P11" / "gt_dense_cameras" / "0000.jpg.camera").read_text().splitlines()
    cases = {"nan_focal": (0, "nan 0 760.3"), "not_rotation": (4, "2 0 0"), "inf_centre": (7, "inf 0 0")}
    for name, (line, value) in cases.items():
        lines = list(good)
        lines[line] = value
        f = tmp_path / f"{name}.camera"
        f.write_text("\n".join(lines) + "\n")
        with pytest.raises(MapError, match=f"{name}.camera"):
            read_camera_file(f)
    q = tmp_path / "queries.txt"
    q.write_text("a.jpg PINHOLE 640 480 500 500 320 240\nb.jpg PINHOLE 640 480 nan 500 320 240\n")
    with pytest.raises(MapError, match="queries.txt:2: PINHOLE camera has non-finite parameters"):
        read_query_list(q)
    q.write_text("a.jpg SIMPLE_PINHOLE 640 480 -5 320 240\n")
    with pytest.raises(MapError, match="non-positive focal"):
        read_query_list(q)


def _tiny(tmp_path):
    """Three images, four points: a sees 0, 1; b sees 1, 2; c sees 3 (its own cluster)."""
    cam = Camera("PINHOLE", 64, 48, (50, 50, 32, 24))
    poses = {}
    for i, n in enumerate("abc"):
        T = np.eye(4)
        T[:3, 3] = [i, 0, 0]
        poses[n] = T
    return SceneMap(list("abc"), {n: cam for n in "abc"}, poses, np.arange(12.0).reshape(4, 3),
                    {"a": np.array([[1.0, 2], [3, 4]]), "b": np.array([[5.0, 6], [7, 8]]), "c": np.array([[9.0, 9]])},
                    {"a": np.array([0, 1]), "b": np.array([2, 1]), "c": np.array([3])}, tmp_path)


def test_tracks_group_observations_by_point(tmp_path):
    m = _tiny(tmp_path)
    tr = m.tracks()
    np.testing.assert_array_equal(tr.start, [0, 1, 3, 4, 5])
    np.testing.assert_array_equal(tr.image, [0, 0, 1, 1, 2])           # point 1: a then b (stable)
    np.testing.assert_array_equal(tr.xy, [[1, 2], [3, 4], [7, 8], [5, 6], [9, 9]])
    assert tr.xy.dtype == np.float64 and m.tracks() is tr                # built once
    assert m.covisibility_clusters(["c", "b", "a"]) == [["b", "a"], ["c"]]   # largest first, order of names
    assert m.covisibility_clusters(["a", "c"]) == [["a"], ["c"]]          # b is not asked for: no bridge
    assert m.covisibility_clusters(["a"]) == [["a"]]
    np.testing.assert_array_equal(m.center("b"), [-1, 0, 0])
    assert m.image_path("b") == tmp_path / "b"


def test_observed_keeps_the_files_order_and_types(tmp_path):
    m = _tiny(tmp_path)
    full = m.observed("b", 2, min_obs=2)                                  # exactly max_obs: no subsampling
    np.testing.assert_array_equal(full.point_id, [2, 1])
    assert full.xy.dtype == np.float32 and full.xyz.dtype == np.float32 and full.point_id.dtype == np.int32
    np.testing.assert_array_equal(full.xyz, [[6, 7, 8], [3, 4, 5]])
    one = m.observed("b", 1)                                              # subsampled: one of the two
    assert one.valid.tolist() == [True] and one.point_id[0] in (1, 2)
    np.testing.assert_array_equal(one.xy[0], m.obs_xy["b"][list(m.obs_ids["b"]).index(one.point_id[0])])
    rng_pick = m.observed("b", 1, rng=np.random.default_rng(0))
    np.testing.assert_array_equal(rng_pick.point_id, one.point_id)        # default: seed 0
    with pytest.raises(MapError, match="reference 'c' observes 1 points, fewer than 2"):
        m.observed("c", 4, min_obs=2)


def test_subsampled_observations_stay_in_file_order(maupertuis):
    ids = maupertuis.obs_ids["00.jpg"]
    obs = maupertuis.observed("00.jpg", 200)
    pos = [int(np.flatnonzero(ids == p)[0]) for p in obs.point_id]
    assert pos == sorted(pos)
    np.testing.assert_array_equal(obs.xy, maupertuis.obs_xy["00.jpg"][pos].astype(np.float32))


def test_maps_refuse_what_they_cannot_hold(tmp_path, datasets, maupertuis):
    m = _tiny(tmp_path)
    with pytest.raises(MapError, match=r"1 map images lack a camera or pose, e.g. \['d'\]"):
        SceneMap(list("abcd"), m.cameras, m.poses, m.points3d, m.obs_xy, m.obs_ids, tmp_path)
    with pytest.raises(MapError, match=r"2 names are not in the map, e.g. \['x', 'y'\]"):
        m.subset(["a", "x", "y"])
    sub = m.subset(["c"])
    np.testing.assert_array_equal(sub.points3d, [[9, 10, 11]])
    np.testing.assert_array_equal(sub.obs_ids["c"], [0])
    assert len(m.subset([]).points3d) == 0
    d = datasets / "maupertuis_colmap"
    part = SceneMap.from_colmap(d / "reconstruction", d / "images", names=["02.jpg", "00.jpg", "02.jpg"])
    assert part.names == ["00.jpg", "02.jpg"]                            # sorted, once each
    one = SceneMap.from_colmap(d / "reconstruction", d / "images", names=["01.jpg"])
    assert len(one.points3d) == 1039                                     # every point: ids index the model's array
    np.testing.assert_array_equal(one.obs_ids["01.jpg"], maupertuis.obs_ids["01.jpg"])
    seen = np.unique(one.obs_ids["01.jpg"])
    assert len(one.subset(one.names).points3d) == len(seen) < 1039       # subset drops the points 01 does not see
    with pytest.raises(MapError, match=r"1 images are not registered in the model, e.g. \['zz.jpg'\]"):
        SceneMap.from_colmap(d / "reconstruction", d / "images", names=["00.jpg", "zz.jpg"])
    bad = tmp_path / "bad"
    bad.mkdir()
    for f in ("cameras.txt", "images.txt", "points3D.txt"):
        (bad / f).write_text("# header\n1 2\n")
    with pytest.raises(MapError, match="cannot read the COLMAP model in .*bad"):
        SceneMap.from_colmap(bad, tmp_path)


def test_saved_and_colmap_maps_hold_everything(tmp_path):
    m = _tiny(tmp_path)
    m.save(tmp_path / "deep" / "er" / "m.npz")
    back = SceneMap.load(tmp_path / "deep" / "er" / "m.npz")
    assert back.names == m.names and back.cameras == m.cameras and back.image_dir == tmp_path
    for n in m.names:
        np.testing.assert_array_equal(back.poses[n], m.poses[n])
        np.testing.assert_array_equal(back.obs_xy[n], m.obs_xy[n])
        np.testing.assert_array_equal(back.obs_ids[n], m.obs_ids[n])
    np.testing.assert_array_equal(back.points3d, m.points3d)
    rec = m.to_reconstruction()
    assert sorted(rec.images) == [1, 2, 3] and sorted(rec.cameras) == [1, 2, 3]
    assert [rec.images[i].name for i in (1, 2, 3)] == ["a", "b", "c"]
    assert all(rec.images[i].camera_id == i for i in (1, 2, 3))
    np.testing.assert_allclose(rec.images[2].points2D[0].xy, [5.5, 6.5])      # COLMAP pixels: + 0.5
    np.testing.assert_allclose(rec.images[2].cam_from_world().matrix(), m.poses["b"][:3])
    tracks = {tuple(np.round(p.xyz).astype(int)): sorted((e.image_id, e.point2D_idx) for e in p.track.elements)
              for p in rec.points3D.values()}
    assert tracks == {(0, 1, 2): [(1, 0)], (3, 4, 5): [(1, 1), (2, 1)], (6, 7, 8): [(2, 0)], (9, 10, 11): [(3, 0)]}
    m.to_colmap(tmp_path / "new" / "model")
    again = SceneMap.from_colmap(tmp_path / "new" / "model", tmp_path)
    assert again.names == m.names
    np.testing.assert_allclose(again.obs_xy["b"], m.obs_xy["b"])


def test_map_details_that_users_see(tmp_path, maupertuis, datasets):
    m = _tiny(tmp_path)
    with pytest.raises(MapError, match=r"^1 map images lack a camera or pose, e.g. \['d'\]$"):
        SceneMap(list("abcd"), {**m.cameras, "d": m.cameras["a"]}, m.poses, m.points3d, m.obs_xy, m.obs_ids, tmp_path)
    with pytest.raises(MapError, match=r"^4 names are not in the map, e.g. \['w', 'x', 'y'\]$"):
        m.subset(["a", "w", "x", "y", "z"])
    with pytest.raises(MapError, match=r"^4 map images lack a camera or pose, e.g. \['d', 'e', 'f'\]$"):
        SceneMap(list("abcdefg"), m.cameras, m.poses, m.points3d, m.obs_xy, m.obs_ids, tmp_path)
    d = datasets / "maupertuis_colmap"
    with pytest.raises(MapError, match=r"^4 images are not registered in the model, e.g. \['w', 'x', 'y'\]$"):
        SceneMap.from_colmap(d / "reconstruction", d / "images", names=["00.jpg", "w", "x", "y", "z"])
    assert SceneMap.from_colmap(d / "reconstruction", d / "images").image_dir == d / "images"
    # a binary model reads like a text one
    maupertuis.to_reconstruction().write_binary(str(tmp_path))
    assert (tmp_path / "images.bin").is_file() and not (tmp_path / "images.txt").exists()
    binary = SceneMap.from_colmap(tmp_path, maupertuis.image_dir)
    np.testing.assert_allclose(binary.points3d, maupertuis.points3d)
    # seeds: thinned's default is 0, observed's rng is the one given
    np.testing.assert_array_equal(maupertuis.thinned(0.5).points3d, maupertuis.thinned(0.5, seed=0).points3d)
    assert maupertuis.thinned(0.5).image_dir == maupertuis.image_dir
    mine = maupertuis.observed("00.jpg", 100, rng=np.random.default_rng(1))
    assert not np.array_equal(mine.point_id, maupertuis.observed("00.jpg", 100).point_id)
    assert mine.valid.dtype == bool
    # an image observing nothing: all padding, by default no minimum
    empty = SceneMap(["e"], {"e": m.cameras["a"]}, {"e": np.eye(4)}, np.zeros((0, 3)), {"e": np.zeros((0, 2))},
                     {"e": np.zeros(0, np.int64)}, tmp_path)
    assert not empty.observed("e", 4).valid.any()


def test_tracks_list_each_points_images_in_map_order(maupertuis):
    tr = maupertuis.tracks()
    for p in range(0, len(maupertuis.points3d), 7):
        imgs = tr.image[tr.start[p]:tr.start[p + 1]]
        assert list(imgs) == sorted(imgs) and len(imgs) >= 2
    assert tr.start[-1] == sum(len(v) for v in maupertuis.obs_ids.values())


def test_clusters_visit_every_name_and_colmap_points_are_grey(tmp_path):
    m = _tiny(tmp_path)
    assert m.covisibility_clusters(["a", "b", "c"]) == [["a", "b"], ["c"]]
    rec = m.to_reconstruction()
    assert all(np.asarray(p.color).tolist() == [128, 128, 128] for p in rec.points3D.values())
    m.to_colmap(tmp_path / "out")
    m.to_colmap(tmp_path / "out")                          # writing again into the same folder
    assert SceneMap.from_colmap(tmp_path / "out", tmp_path).names == m.names
