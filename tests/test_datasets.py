"""Dataset loaders on the shared data and on tiny files in each benchmark's exact layout."""
import shutil

import cv2
import numpy as np
import pytest

from deviloc_jax.cameras import Camera, rotmat_to_qvec
from deviloc_jax.errors import MapError
from deviloc_jax.maps import SceneMap
from deviloc_jax.retrieval import write_pairs


def test_strecha_scene_and_split(datasets):
    from deviloc_jax.datasets.strecha import load_scene, split_even_odd

    s = load_scene(datasets / "strecha" / "fountain-P11")
    assert len(s.names) == 11
    m, q = split_even_odd(s)
    assert m == [f"{i:04d}.jpg" for i in range(0, 11, 2)] and q == [f"{i:04d}.jpg" for i in range(1, 11, 2)]
    cam, T = s.cameras["0000.jpg"], s.poses["0000.jpg"]
    assert cam.model == "PINHOLE" and (cam.width, cam.height) == (1536, 1024)
    np.testing.assert_allclose(cam.params, (1379.74, 1382.08, 760.345, 503.405))
    # the file's t is the camera centre: world-to-camera maps it to the origin
    np.testing.assert_allclose(T[:3, :3] @ [-7.28137, -7.57667, 0.204446] + T[:3, 3], 0, atol=1e-9)
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-5)
    with pytest.raises(MapError, match="not a Strecha scene"):
        load_scene(datasets / "7scenes_stairs_sample")


def test_sevenscenes_splits_poses_depth(datasets):
    from deviloc_jax.datasets.sevenscenes import COLOR_CAMERA, load_split, read_depth, read_split

    root = datasets / "7scenes_stairs_sample"
    assert read_split(root / "TrainSplit.txt") == ["seq-02", "seq-03"]
    train, test = load_split(root, "train"), load_split(root, "test")
    assert train.names[0] == "seq-02/frame-000000.color.jpg" and len(train.names) == 6 and len(test.names) == 6
    c2w = np.loadtxt(root / "seq-01" / "frame-000000.pose.txt")
    np.testing.assert_allclose(test.poses["seq-01/frame-000000.color.jpg"] @ c2w, np.eye(4), atol=1e-9)
    assert test.cameras["seq-01/frame-000000.color.jpg"] == COLOR_CAMERA
    d = read_depth(root / "seq-01" / "frame-000000.depth.png")
    assert d.shape == (480, 640) and d.dtype == np.float32 and 0 < d[d > 0].min() and d.max() < 10


def test_megadepth_pair_reads_scene_info_without_pickle_code(datasets, tmp_path):
    """The shared scene_info holds object arrays: they load through the data unpickler, and an
    npz whose object array would call os.system when unpickled never runs it."""
    from deviloc_jax.npfiles import UnsafeFileError, load_npz
    from deviloc_jax.train.sources import megadepth_pair_samples

    samples = megadepth_pair_samples(datasets / "megadepth_sample", long_side=320)
    assert [s.name for s in samples] == ["megadepth/5122787062_7ef463a806_o.jpg", "megadepth/8583256543_96562c14f2_o.jpg"]
    assert max(samples[0].image.shape[:2]) == 320 and samples[0].depth.max() > 0
    marker = tmp_path / "pwned"

    class Evil:
        def __reduce__(self):
            import os
            return (os.system, (f"touch {marker}",))

    evil = tmp_path / "md"
    shutil.copytree(datasets / "megadepth_sample", evil)
    info = load_npz(evil / "sample.npz", objects=True)
    paths = list(info["image_paths"])
    paths[1474] = Evil()
    info["image_paths"] = np.array(paths, dtype=object)
    np.savez(evil / "sample.npz", **info)
    from deviloc_jax.images import ImageReadError

    with pytest.raises(ImageReadError, match="Record"):
        megadepth_pair_samples(evil, long_side=320)       # the payload is an inert Record, not a path
    assert not marker.exists()
    with pytest.raises(UnsafeFileError, match="pickled Python objects"):
        load_npz(evil / "sample.npz")                     # objects=False refuses outright
    assert not marker.exists()


@pytest.fixture(scope="module")
def small_model(datasets, tmp_path_factory):
    """The maupertuis model under new image names, as a COLMAP text model."""
    d = datasets / "maupertuis_colmap"
    return SceneMap.from_colmap(d / "reconstruction", d / "images")


def _renamed(smap, mapping, image_dir):
    r = {n: mapping[n] for n in smap.names}
    return SceneMap([r[n] for n in smap.names], {r[n]: smap.cameras[n] for n in smap.names},
                    {r[n]: smap.poses[n] for n in smap.names}, smap.points3d,
                    {r[n]: smap.obs_xy[n] for n in smap.names}, {r[n]: smap.obs_ids[n] for n in smap.names},
                    image_dir)


def test_cambridge_layout(small_model, tmp_path):
    from deviloc_jax.datasets.cambridge import load_eval, read_dataset_file

    scene = tmp_path / "ShopFacade"
    names = {"00.jpg": "seq1/frame00001.png", "01.jpg": "seq1/frame00002.png", "02.jpg": "seq2/frame00001.png",
             "03.jpg": "seq2/frame00002.png"}
    sm = _renamed(small_model, names, scene)
    # the model is at half resolution of the images (as hloc's 1024 px models)
    sm.cameras = {n: c.scaled(0.5) for n, c in sm.cameras.items()}
    sm.obs_xy = {n: (v + 0.5) * 0.5 - 0.5 for n, v in sm.obs_xy.items()}
    sm.to_colmap(tmp_path / "model_train")
    for n in names.values():
        (scene / n).parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(scene / n), np.zeros((1080, 1920, 3), np.uint8))

    def line(n):
        T = small_model.poses[[k for k, v in names.items() if v == n][0]]
        C = -T[:3, :3].T @ T[:3, 3]
        return " ".join([n] + [f"{v:.12g}" for v in (*C, *rotmat_to_qvec(T[:3, :3]))])

    hdr = "Visual Landmark Dataset V1\nImageFile, Camera Position [X Y Z W P Q R]\n\n"
    (scene / "dataset_train.txt").write_text(hdr + "\n".join(line(n) for n in list(names.values())[:3]) + "\n")
    (scene / "dataset_test.txt").write_text(hdr + line("seq2/frame00002.png") + "\n")
    gt = read_dataset_file(scene / "dataset_test.txt")
    np.testing.assert_allclose(gt["seq2/frame00002.png"], small_model.poses["03.jpg"], atol=1e-5)
    ev = load_eval(scene, tmp_path / "model_train", topk=2)
    assert ev.smap.names == ["seq1/frame00001.png", "seq1/frame00002.png", "seq2/frame00001.png"]
    cam = ev.smap.cameras["seq1/frame00001.png"]
    assert (cam.width, cam.height) == (1920, 1080)
    np.testing.assert_allclose(ev.smap.obs_xy["seq1/frame00002.png"], small_model.obs_xy["01.jpg"], atol=2e-3)
    q = ev.queries[0]
    assert q.name == "seq2/frame00002.png" and len(q.refs) == 2 and set(ev.gt) == {q.name}


def test_aachen_layout(small_model, tmp_path):
    from deviloc_jax.datasets.aachen import load_eval

    names = {f"0{i}.jpg": f"db/{1000 + i}.jpg" for i in range(4)}
    _renamed(small_model, names, tmp_path).to_colmap(tmp_path / "3D-models" / "aachen_v_1_0")
    (tmp_path / "queries").mkdir()
    (tmp_path / "queries" / "day_time_queries_with_intrinsics.txt").write_text(
        "query/day/milestone/2010-10-30_17-47-25_73.jpg SIMPLE_RADIAL 1600 1200 1469.2 800 600 -0.0353\n")
    (tmp_path / "queries" / "night_time_queries_with_intrinsics.txt").write_text(
        "query/night/nexus5x/IMG_20161227_173116.jpg SIMPLE_RADIAL 1600 1200 1400 800 600 0.01\n")
    write_pairs(tmp_path / "pairs" / "pairs-query-netvlad50.txt",
                {"query/day/milestone/2010-10-30_17-47-25_73.jpg": ["db/1002.jpg", "db/1000.jpg"],
                 "query/night/nexus5x/IMG_20161227_173116.jpg": ["db/1003.jpg"]})
    ev = load_eval(tmp_path, cache_dir=tmp_path / "cache")
    assert ev.smap.names == ["db/1000.jpg", "db/1002.jpg", "db/1003.jpg"]   # those the pairs name
    assert len(list((tmp_path / "cache" / "maps").glob("*.npz"))) == 1      # the conversion, for the next run
    assert load_eval(tmp_path, cache_dir=tmp_path / "cache").smap.names == ev.smap.names
    assert [q.name for q in ev.queries] == ["query/day/milestone/2010-10-30_17-47-25_73.jpg",
                                            "query/night/nexus5x/IMG_20161227_173116.jpg"]
    q = ev.queries[0]
    assert q.camera == Camera("SIMPLE_RADIAL", 1600, 1200, (1469.2, 800, 600, -0.0353))
    assert q.refs == ["db/1002.jpg", "db/1000.jpg"] and q.image_path == tmp_path / "images" / "images_upright" / q.name
    assert ev.gt == {} and ev.result_names[q.name] == "2010-10-30_17-47-25_73.jpg"
    assert len(ev.smap.points3d) == 1039


def test_robotcar_layout(small_model, tmp_path):
    from deviloc_jax.datasets.robotcar import load_eval

    rec = tmp_path / "3D-models" / "individual" / "colmap_reconstructions"
    qdir = tmp_path / "3D-models" / "individual" / "queries_per_location"
    for loc, ids in (("001", (0, 1)), ("002", (2, 3))):
        sub = small_model.subset([f"0{i}.jpg" for i in ids])
        _renamed(sub, {f"0{i}.jpg": f"overcast-reference/rear/{1417176 + i}.png" for i in ids}, tmp_path).to_colmap(
            rec / f"{loc}_aligned")
        qdir.mkdir(parents=True, exist_ok=True)
        (qdir / f"queries_location_{loc}.txt").write_text(f"night/left/{loc}5.jpg\n")
    (tmp_path / "intrinsics").mkdir()
    for cam in ("left", "rear", "right"):
        (tmp_path / "intrinsics" / f"{cam}_intrinsics.txt").write_text(
            "fx: 400.000000\nfy: 400.000000\ncx: 508.222931\ncy: 498.187378\n")
    write_pairs(tmp_path / "pairs-query-cosplace20.txt",
                {"night/left/0015.jpg": ["overcast-reference/rear/1417177.jpg"],
                 "night/left/0025.jpg": ["overcast-reference/rear/1417178.jpg"]})
    ev = load_eval(tmp_path)
    assert len(ev.smap.names) == 4 and ev.smap.names[0] == "overcast-reference/rear/1417176.jpg"
    assert len(ev.smap.points3d) == len(small_model.subset(["00.jpg", "01.jpg"]).points3d) + \
        len(small_model.subset(["02.jpg", "03.jpg"]).points3d)
    np.testing.assert_allclose(ev.smap.points3d[ev.smap.obs_ids["overcast-reference/rear/1417178.jpg"]],
                               small_model.points3d[small_model.obs_ids["02.jpg"]], atol=1e-9)
    q = ev.queries[1]
    assert q.name == "night/left/0025.jpg" and q.camera.params == (400.0, 508.222931, 498.187378, 0.0)
    assert ev.result_names[q.name] == "left/0025.jpg"


def test_cmu_layout(small_model, tmp_path):
    from deviloc_jax.datasets.cmu import load_eval

    sdir = tmp_path / "slice2"
    names = {f"0{i}.jpg": f"img_0000{i}_c0_1283347879534213us.jpg" for i in range(4)}
    _renamed(small_model, names, sdir / "database").to_colmap(sdir / "sparse")
    (tmp_path / "intrinsics.txt").write_text(
        "# camera intrinsics\nc0 OPENCV 1024 768 868.99 866.06 525.94 420.04 -0.399 0.188 0.000153 0.000505\n"
        "c1 OPENCV 1024 768 873.38 876.49 529.32 397.27 -0.397 0.181 0.000212 -0.000423\n")
    (sdir / "test-images-slice2.txt").write_text("img_01000_c1_1287503834101229us.jpg\n")
    write_pairs(sdir / "pairs-query-cosplace10.txt", {"query/img_01000_c1_1287503834101229us.jpg": [
        "database/img_00002_c0_1283347879534213us.jpg"]})
    ev = load_eval(tmp_path, 2)
    q = ev.queries[0]
    assert q.camera.model == "OPENCV" and q.camera.params[0] == 873.38
    assert q.refs == ["img_00002_c0_1283347879534213us.jpg"] and q.image_path == sdir / "query" / q.name
    assert ev.scene == "slice2" and ev.result_names[q.name] == q.name
    (sdir / "test-images-slice2.txt").write_text("img_01000_c7_1287503834101229us.jpg\n")
    with pytest.raises(MapError, match="camera c7 not in intrinsics"):
        load_eval(tmp_path, 2)


def test_io_errors(tmp_path):
    from deviloc_jax.images import ImageReadError, read_rgb

    with pytest.raises(ImageReadError, match="image not found"):
        read_rgb(tmp_path / "none.jpg")
    (tmp_path / "bad.jpg").write_bytes(b"not an image")
    with pytest.raises(ImageReadError, match="cannot decode"):
        read_rgb(tmp_path / "bad.jpg")
    cv2.imwrite(str(tmp_path / "g.png"), np.array([[10, 200]], np.uint8))
    assert read_rgb(tmp_path / "g.png").shape == (1, 2, 3)
    (tmp_path / "empty.jpg").write_bytes(b"")
    with pytest.raises(ImageReadError, match="empty file"):
        read_rgb(tmp_path / "empty.jpg")
    img = np.random.default_rng(0).integers(0, 255, (64, 96, 3), np.uint8)
    for ext in (".jpg", ".png"):
        ok, buf = cv2.imencode(ext, img)
        (tmp_path / f"whole{ext}").write_bytes(buf.tobytes())
        (tmp_path / f"cut{ext}").write_bytes(buf.tobytes()[: len(buf) * 2 // 3])
        assert read_rgb(tmp_path / f"whole{ext}").shape == (64, 96, 3)
        with pytest.raises(ImageReadError, match="truncated"):
            read_rgb(tmp_path / f"cut{ext}")
    shutil.rmtree(tmp_path)


def test_posed_dataset_splits_any_layout_like_strecha(datasets, monkeypatch):
    """`evaluate posed` on a Strecha folder gives Strecha's protocol: even images map, odd ones
    query, pose-nearest references (the SIFT map builder stubbed: only the wiring is tested)."""
    import deviloc_jax.sfm as sfm
    from deviloc_jax.datasets.evalset import EVAL_DATASETS, eval_dataset

    def stub(image_dir, names, cameras, poses, options, cache_dir=None):
        return SceneMap(list(names), {n: cameras[n] for n in names}, {n: poses[n] for n in names}, np.zeros((0, 3)),
                        {n: np.zeros((0, 2)) for n in names}, {n: np.zeros(0, np.int64) for n in names}, image_dir)

    monkeypatch.setattr(sfm, "build_sift_map", stub)
    assert "posed" in EVAL_DATASETS
    ds = eval_dataset("posed")
    ev = ds.load(datasets / "strecha" / "fountain-P11", ds.protocol, None)
    assert ev.dataset == "posed" and ev.smap.names == [f"{i:04d}.jpg" for i in range(0, 11, 2)]
    assert [q.name for q in ev.queries] == [f"{i:04d}.jpg" for i in range(1, 11, 2)]
    q3 = next(q for q in ev.queries if q.name == "0003.jpg")
    assert set(q3.refs[:2]) == {"0002.jpg", "0004.jpg"} and len(q3.refs) == ds.protocol.topk
