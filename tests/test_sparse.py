"""`--method sparse` (hloc's pipeline): XFeat + LighterGlue keypoints, a map triangulated from them with
the known poses (`sparse.build_sparse_map`), lifting by keypoint identity; end to end on the demo scene,
`map --features xfeat-lg`, and the one-line errors."""
import dataclasses

import cv2
import numpy as np
import pytest

from deviloc_jax.cli import main
from deviloc_jax.errors import MapError
from deviloc_jax.lifting import lift_query
from deviloc_jax.lifting import KEYPOINT_IDENTITY_PX


@pytest.fixture(scope="module")
def matcher():
    from deviloc_jax.models.lighterglue import CONFIGS, XFeatLGMatcher

    return XFeatLGMatcher(dataclasses.replace(CONFIGS["xfeat-lg"], top_k=1024, image_size=480))


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    """The demo's street-corner scene, small: 5 mapping views, 2 queries at 240x320."""
    from deviloc_jax.datasets.synthetic_eval import load_eval
    from deviloc_jax.eval.demo import make_demo_scene

    return load_eval(make_demo_scene(tmp_path_factory.mktemp("demo"), 1, 5, 2, (360, 480)), topk=3)


@pytest.fixture(scope="module")
def sparse_map(demo, matcher, tmp_path_factory):
    from deviloc_jax.sparse import sparse_map_like

    cache = tmp_path_factory.mktemp("cache")
    return sparse_map_like(demo.smap, matcher, cache), cache


def test_sparse_lifting_takes_points_by_keypoint_identity_once():
    """Two views see point A at the keypoints matched from query keypoint (10, 10): one correspondence.
    A match 0.01 px off an observation (not that keypoint) takes nothing; (30, 30) -> C in one view counts."""
    kq = np.array([[[10, 10], [20, 20], [30, 30]], [[10, 10], [40, 40], [0, 0]]], np.float32)
    kr = np.array([[[100, 100], [200.01, 200], [300, 300]], [[110, 100], [400, 400], [0, 0]]], np.float32)
    valid = np.array([[True, True, True], [True, True, False]])
    o2d = np.array([[[100, 100], [200, 200], [300, 300]], [[110, 100], [0, 0], [0, 0]]], np.float32)
    o3d = np.array([[[1, 2, 3], [4, 5, 6], [7, 8, 9]], [[1, 2, 3], [0, 0, 0], [0, 0, 0]]], np.float32)
    ovalid = np.array([[True, True, True], [True, False, False]])
    out = lift_query("sparse", kq, kr, valid, o2d, o3d, ovalid, [], np.zeros((0, 4, 4)), pin=None, qt_size=4.0,
                     conf_thr=0.1)
    assert sorted(map(tuple, np.c_[out.pts2d, out.pts3d].tolist())) == [(10, 10, 1, 2, 3), (30, 30, 7, 8, 9)]
    assert out.matches.counts() == {"observed": 2, "triangulated": 0, "inferred": 0}
    base = lift_query("baseline", kq, kr, valid, o2d, o3d, ovalid, [], np.zeros((0, 4, 4)), pin=None, qt_size=4.0,
                      conf_thr=0.1)
    assert len(base.pts2d) == 4                # the snap takes the 0.01 px neighbour and both views of A
    assert KEYPOINT_IDENTITY_PX < 0.01


def test_sparse_map_observations_are_the_keypoints(sparse_map, demo, matcher):
    from deviloc_jax.images import read_rgb

    smap, cache = sparse_map
    assert smap.names == demo.smap.names and len(smap.points3d) >= 200
    n = smap.names[2]
    f = matcher.extract(read_rgb(smap.image_path(n)))
    kpts = np.asarray(f.original_keypoints())[np.asarray(f.valid)].astype(np.float64)
    # bit for bit: each observation is one of the image's keypoints
    assert len(smap.obs_xy[n]) >= 50 and all((kpts == xy).all(1).any() for xy in smap.obs_xy[n])
    # the known poses are kept, and the points reproject onto their keypoints within pycolmap's
    # triangulation bound (4 px); XFeat keypoints on these 320 px renders: median 1.2 px (measured)
    np.testing.assert_array_equal(smap.poses[n], demo.smap.poses[n])
    from deviloc_jax.pose_errors import reprojection_errors

    err = reprojection_errors(smap.obs_xy[n], smap.points3d[smap.obs_ids[n]], smap.cameras[n], smap.poses[n])
    assert np.median(err) < 2.0 and err.max() < 4.5
    assert len(list((cache / "sparse_maps").glob("*.npz"))) == 1


def test_sparse_method_end_to_end_on_the_demo_scene(demo, sparse_map, matcher, tmp_path):
    """The same runner, protocols, metrics and stage breakdown as every other method."""
    from deviloc_jax.assembly import assemble
    from deviloc_jax.datasets.evalset import Protocol
    from deviloc_jax.eval.runner import run_evaluation

    smap, cache = sparse_map
    protocol = Protocol(image_size=480, qt_size=2, topk=3, ransac=8.0, min_obs=10, n_matches=1024)
    rep = run_evaluation(demo, pipeline=assemble(protocol, "sparse", matcher, demo.smap, cache, progress=False),
                         out_dir=tmp_path / "run", progress=False)
    assert rep["method"] == "sparse" and rep["n_failed"] == 0
    assert rep["median_t_cm"] < 20 and rep["median_R_deg"] < 1, rep        # the scene spans ~20 m
    assert rep["mean_2d3d_matches"] >= 50 and rep["mean_inliers"] >= 30
    assert {"extract", "match", "observed", "pnp"} <= set(rep["stage_seconds"])
    assert "subpixel" not in rep["stage_seconds"]     # hloc's pipeline: its keypoints as they are
    q = rep["per_query"][0]
    assert q["counts"]["observed"] == q["n_2d3d"] and q["counts"]["inferred"] == 0


def test_bad_input_gives_one_line(demo, matcher, tmp_path, capsys):
    from deviloc_jax.results import write_results
    from deviloc_jax.sparse import build_sparse_map

    blank = tmp_path / "blank"
    blank.mkdir()
    names = demo.smap.names[:2]
    for n in names:
        cv2.imwrite(str(blank / n), np.full((240, 320, 3), 128, np.uint8))
    with pytest.raises(MapError, match=r"finds 0 keypoints, fewer than the 15 needed to verify a pair"):
        build_sparse_map(blank, names, demo.smap.cameras, demo.smap.poses, matcher, cache_dir=tmp_path)
    # the same through `map --poses --features xfeat-lg`: one line
    write_results(tmp_path / "poses.txt", {n: demo.smap.poses[n] for n in names})
    (tmp_path / "cams.txt").write_text("".join(demo.smap.cameras[n].to_line(n) + "\n" for n in names))
    assert main(["map", "--images", str(blank), "--out", str(tmp_path / "m"), "--poses", str(tmp_path / "poses.txt"),
                 "--cameras", str(tmp_path / "cams.txt"), "--features", "xfeat-lg", "--no-progress"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("deviloc-jax: error:") and "fewer than the 15" in err[0], err
    apart = tmp_path / "apart"                  # two unrelated textures: nothing to triangulate
    apart.mkdir()
    rng = np.random.default_rng(0)
    for n in demo.smap.names[:2]:
        cv2.imwrite(str(apart / n), cv2.GaussianBlur(rng.integers(0, 255, (240, 320, 3), np.uint8), (3, 3), 0))
    with pytest.raises(MapError, match="found no 3D points"):
        build_sparse_map(apart, demo.smap.names[:2], demo.smap.cameras, demo.smap.poses, matcher, cache_dir=tmp_path)
    # and through the command (the CLI's main path): one line naming the problem, no traceback
    capsys.readouterr()
    assert main(["map", "--images", str(apart), "--out", str(tmp_path / "m2"), "--poses", str(tmp_path / "poses.txt"),
                 "--cameras", str(tmp_path / "cams.txt"), "--features", "xfeat-lg", "--no-progress"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("deviloc-jax: error: triangulation of the XFeat + LighterGlue "
                                               "matches of 2 images") and "found no 3D points" in err[0], err
    assert not (tmp_path / "m2").exists()
    # the SIFT default with known poses says the same of its own triangulation
    assert main(["map", "--images", str(apart), "--out", str(tmp_path / "m3"), "--poses", str(tmp_path / "poses.txt"),
                 "--cameras", str(tmp_path / "cams.txt"), "--no-progress"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("deviloc-jax: error: triangulation produced no 3D points from 2 "
                                               "images") and not (tmp_path / "m3").exists(), err


def test_sparse_needs_its_matcher_and_xfeat_lg_no_pin(tmp_path, capsys, datasets):
    scene = str(datasets / "strecha" / "fountain-P11")
    assert main(["evaluate", "strecha", "--scene", scene, "--method", "sparse", "--matcher", "xfeat"]) == 2
    assert "--matcher xfeat-lg" in capsys.readouterr().err
    assert main(["evaluate", "strecha", "--scene", scene, "--method", "deviloc", "--matcher", "xfeat-lg"]) == 2
    assert "no features for it" in capsys.readouterr().err
    assert main(["evaluate", "strecha", "--scene", scene, "--method", "deviloc", "--sparse-pairs", "3"]) == 2
    assert "--sparse-pairs sets the map of --method sparse only" in capsys.readouterr().err


def test_sparse_map_of_pose_nearest_pairs(demo, matcher, tmp_path, monkeypatch):
    """`evaluate --sparse-pairs N`'s options: each map image with its N pose-nearest, not every pair;
    cached apart from the exhaustive map."""
    from deviloc_jax import sparse

    seen = []
    pose_pairs = sparse._pose_pairs
    monkeypatch.setattr(sparse, "_pose_pairs", lambda *a: seen.append(pose_pairs(*a)) or seen[-1])
    smap = sparse.sparse_map_like(demo.smap, matcher, tmp_path,
                                  options=sparse.SparseMapOptions(exhaustive_max=0, pairs_per_image=2))
    sparse.sparse_map_like(demo.smap, matcher, tmp_path)
    n = len(demo.smap.names)
    assert len(seen[1]) == n * (n - 1) // 2 and len(seen[0]) < len(seen[1])
    assert {a for p in seen[0] for a in p} == set(demo.smap.names)
    assert len(smap.points3d) >= 50 and len(list((tmp_path / "sparse_maps").glob("*.npz"))) == 2


def test_map_with_xfeat_lg_features_then_localize(datasets, tmp_path, capsys):
    """`map --features xfeat-lg` (structure from motion on imported XFeat + LighterGlue matches), then
    `localize --method sparse` of a held-back photo, checked after aligning the map to the ground truth."""
    from deviloc_jax.cameras import camera_center
    from deviloc_jax.datasets.strecha import load_scene
    from deviloc_jax.maps import SceneMap
    from deviloc_jax.pose_errors import pose_error, similarity_from_centres, transform_pose
    from deviloc_jax.results import read_results

    src = datasets / "strecha" / "fountain-P11" / "images"
    for i in range(7):                          # the layout of test_sfm_map: 0, 2, 4, 6 map, 3 query
        sub = tmp_path / ("map" if i % 2 == 0 else "query")
        sub.mkdir(exist_ok=True)
        cv2.imwrite(str(sub / f"{i:04d}.jpg"), cv2.resize(cv2.imread(str(src / f"{i:04d}.jpg")), (768, 512),
                                                        interpolation=cv2.INTER_AREA))
    model = tmp_path / "model"
    assert main(["map", "--images", str(tmp_path / "map"), "--out", str(model), "--features", "xfeat-lg",
                 "--no-progress"]) == 0
    assert "4/4 images registered" in capsys.readouterr().out
    smap = SceneMap.from_colmap(model, tmp_path / "map")
    assert len(smap.points3d) > 300
    (tmp_path / "q.txt").write_text("0003.jpg PINHOLE 768 512 689.87 691.04 380.1725 251.7025\n")
    assert main(["localize", "--map", str(model), "--images", str(tmp_path / "map"), "--query-images",
                 str(tmp_path / "query"), "--queries", str(tmp_path / "q.txt"), "--out", str(tmp_path / "res.txt"),
                 "--method", "sparse", "--topk", "4", "--image-size", "768", "--n-features", "1024",
                 "--no-progress", "--pictures", "0", "--cache-dir", str(tmp_path / "cache")]) == 0
    est = read_results(tmp_path / "res.txt")["0003.jpg"]
    gt = load_scene(datasets / "strecha" / "fountain-P11")
    s, R, t = similarity_from_centres([camera_center(smap.poses[n]) for n in smap.names],
                                      [camera_center(gt.poses[n]) for n in smap.names])
    t_err, r_err = pose_error(transform_pose(est, s, R, t), gt.poses["0003.jpg"])
    assert t_err < 0.05 and r_err < 0.5, (t_err, r_err)


def _line_of_cameras(n: int, away: tuple[int, ...] = ()):
    """World-to-camera poses of n cameras at x = 0..n-1 looking along +z (those in `away` along -z)."""
    poses = {}
    for i in range(n):
        T = np.eye(4)
        if i in away:
            T[:3, :3] = np.diag([-1.0, 1.0, -1.0])
        T[:3, 3] = -T[:3, :3] @ np.array([float(i), 0.0, 0.0])
        poses[f"c{i:02d}"] = T
    return list(poses), poses


def test_neighbourhood_follows_the_references_not_the_map():
    """The second pass's map (`sparse.neighbourhood`): the references, then the images nearest them in turn,
    `size` in all, each with its n pose-nearest among them; a camera looking away never joins; a map of up
    to `size` images is whole."""
    from deviloc_jax.sparse import neighbourhood

    names, poses = _line_of_cameras(40, away=(11,))
    local, pairs = neighbourhood(names, poses, ["c10"], 4, 3)
    assert local == ["c08", "c09", "c10", "c12"]           # c11 looks the other way
    assert pairs == [("c08", "c09"), ("c08", "c10"), ("c08", "c12"), ("c09", "c10"), ("c09", "c12"),
                     ("c10", "c12")]
    local, pairs = neighbourhood(names, poses, ["c00", "c39"], 6, 2)
    assert local == ["c00", "c01", "c02", "c37", "c38", "c39"]   # each end in turn
    assert all(int(a[1:]) < 20 and int(b[1:]) < 20 or int(a[1:]) > 20 and int(b[1:]) > 20 for a, b in pairs)
    assert len(pairs) == 6                                   # each end's three images, each pair once
    local, pairs = neighbourhood(names, poses, ["c20"], 20, 3)
    assert len(local) == 20 and len(pairs) <= 60 and {"c20", "c10", "c30"} <= set(local)
    few_names, few = _line_of_cameras(4)
    local, pairs = neighbourhood(few_names, few, ["c01"], 20, 3)
    assert local == few_names and len(pairs) == 6


def test_neighbourhood_maps_share_features_and_pair_matches(demo, matcher, tmp_path):
    """Two weak queries' maps that overlap (`SparseMemo`): each image is extracted and each pair matched
    once; each map has its own images only, cached apart."""
    from deviloc_jax.sparse import SparseMemo, build_sparse_map, neighbourhood

    class Counting:
        def __init__(self, inner):
            self.inner, self.extracted, self.matched = inner, [], []

        def __getattr__(self, name):
            return getattr(self.inner, name)

        def extract(self, image):
            self.extracted.append(image.shape)
            return self.inner.extract(image)

        def match_indices(self, a, b):
            self.matched.append(1)
            return self.inner.match_indices(a, b)

    smap, counting, memo = demo.smap, Counting(matcher), SparseMemo()
    names = smap.names
    maps, each = [], []
    for refs in ([names[1]], [names[2]]):       # map000-002 and map001-003 along the street
        local, pairs = neighbourhood(names, smap.poses, refs, 3, 2)
        maps.append(build_sparse_map(smap.image_dir, local, smap.cameras, smap.poses, counting, cache_dir=tmp_path,
                                     pairs=pairs, memo=memo))
        assert maps[-1].names == local and len(local) == 3 and len(maps[-1].obs_ids[refs[0]]) >= 20
        each.append(set(pairs))
    assert len(counting.matched) == len(each[0] | each[1]) == 5       # the shared pair matched once
    assert len(counting.extracted) == 4
    assert len(list((tmp_path / "sparse_maps").glob("*.npz"))) == 2


def test_the_second_pass_maps_each_weak_querys_neighbourhood_only(demo, tmp_path, monkeypatch):
    """`assembly.second_pass`: the Localizer for a query's references stands on their neighbourhood's map
    (here 3 of the 5 map images, each matched with its 2 pose-nearest), the same one again for the same
    references, with the features extracted for the map."""
    from deviloc_jax import assembly
    from deviloc_jax.datasets.evalset import Protocol
    from deviloc_jax.sparse import neighbourhood

    from deviloc_jax.models.lighterglue import XFeatLGMatcher

    monkeypatch.setattr(assembly, "SECOND_MAP_IMAGES", 3)
    monkeypatch.setattr(assembly, "SECOND_MAP_NEIGHBOURS", 2)
    extracted = []
    extract = XFeatLGMatcher.extract
    monkeypatch.setattr(XFeatLGMatcher, "extract", lambda self, image: extracted.append(1) or extract(self, image))
    sp = assembly.second_pass(demo.smap, Protocol(image_size=480, n_features=1024, topk=3), tmp_path,
                              assembly.Parts(), progress=False)
    names = demo.smap.names
    loc = sp([names[1]])
    assert loc.smap.names == neighbourhood(names, demo.smap.poses, [names[1]], 3, 2)[0] == names[:3]
    assert loc.cfg.method == assembly.SECOND_PASS_METHOD and sp([names[1]]) is loc
    assert "map 3 images x 2 pairs" in sp.key
    assert len(extracted) == 3
    loc.features(loc.smap.image_path(names[1]), {})     # the reference's, kept from the map: not again
    assert len(extracted) == 3
