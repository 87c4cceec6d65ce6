"""From a folder of photos to poses: `deviloc-jax map` (pycolmap SfM), then `localize` of a
photo that is not in the map, checked against the ground truth after a similarity alignment."""
import json

import cv2
import numpy as np
import pytest

from deviloc_jax.cli import main


@pytest.fixture(scope="module")
def photos(datasets, tmp_path_factory):
    """fountain-P11 images 0-6 at 768 px: 0, 2, 4, 6 unposed map photos, 3 the query."""
    root = tmp_path_factory.mktemp("photos")
    src = datasets / "strecha" / "fountain-P11" / "images"
    for i in range(7):
        img = cv2.imread(str(src / f"{i:04d}.jpg"))
        small = cv2.resize(img, (768, 512), interpolation=cv2.INTER_AREA)
        cv2.imwrite(str(_mkdir(root / ("map" if i % 2 == 0 else "query")) / f"{i:04d}.jpg"), small)
    return root


def _mkdir(p):
    p.mkdir(parents=True, exist_ok=True)
    return p


def test_map_then_localize_a_held_back_photo(photos, datasets, tmp_path, capfd):
    from deviloc_jax.cameras import camera_center
    from deviloc_jax.datasets.strecha import load_scene
    from deviloc_jax.maps import SceneMap
    from deviloc_jax.pose_errors import pose_error, similarity_from_centres, transform_pose
    from deviloc_jax.results import read_results

    model = tmp_path / "model"
    assert main(["map", "--images", str(photos / "map"), "--out", str(model), "--no-progress"]) == 0
    out, err = capfd.readouterr()
    assert "4/4 images registered" in out and (model / "summary.json").is_file()
    assert err == ""                        # pycolmap's log only with --verbose, no warning
    assert json.loads((model / "summary.json").read_text())["warnings"] == []
    smap = SceneMap.from_colmap(model, photos / "map")
    assert smap.names == ["0000.jpg", "0002.jpg", "0004.jpg", "0006.jpg"] and len(smap.points3d) > 300
    # the query's intrinsics: Strecha's K at half size (COLMAP convention)
    (tmp_path / "q.txt").write_text("0003.jpg PINHOLE 768 512 689.87 691.04 380.1725 251.7025\n")
    # a pairs line naming an image the map lacks drops that reference, not the query
    (tmp_path / "pairs.txt").write_text("".join(f"0003.jpg {r}\n" for r in
                                                ("0002.jpg", "nope.jpg", "0004.jpg", "0000.jpg", "0006.jpg")))
    assert main(["localize", "--map", str(model), "--images", str(photos / "map"), "--query-images",
                 str(photos / "query"), "--queries", str(tmp_path / "q.txt"), "--out", str(tmp_path / "res.txt"),
                 "--pairs", str(tmp_path / "pairs.txt"), "--method", "triangulation", "--topk", "4",
                 "--image-size", "768", "--no-progress", "--pictures", "1"]) == 0
    out, _ = capfd.readouterr()
    assert "0003.jpg: warning: reference nope.jpg is not in the map: dropped" in out
    assert "1/1 queries localized" in out
    est = read_results(tmp_path / "res.txt")["0003.jpg"]
    assert (tmp_path / "res_pictures" / "camera_positions.png").stat().st_size > 1000
    # an SfM map has its own frame and scale: align its cameras to the ground truth first
    gt = load_scene(datasets / "strecha" / "fountain-P11")
    s, R, t = similarity_from_centres([camera_center(smap.poses[n]) for n in smap.names],
                                      [camera_center(gt.poses[n]) for n in smap.names])
    t_err, r_err = pose_error(transform_pose(est, s, R, t), gt.poses["0003.jpg"])
    assert t_err < 0.05 and r_err < 0.5, (t_err, r_err)


def test_map_refuses_bad_input(photos, tmp_path, capsys):
    few = _mkdir(tmp_path / "few")
    for i in (0, 2):
        (few / f"{i:04d}.jpg").write_bytes((photos / "map" / f"{i:04d}.jpg").read_bytes())
    assert main(["map", "--images", str(few), "--out", str(tmp_path / "m1"), "--no-progress"]) == 1
    assert "needs at least 3 images" in capsys.readouterr().err
    apart = _mkdir(tmp_path / "apart")                   # three unrelated textures: nothing overlaps
    rng = np.random.default_rng(0)
    for i in range(3):
        cv2.imwrite(str(apart / f"{i}.png"), cv2.GaussianBlur(rng.integers(0, 255, (256, 256), np.uint8), (3, 3), 0))
    assert main(["map", "--images", str(apart), "--out", str(tmp_path / "m2"), "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert "deviloc-jax: error:" in err and ("overlap" in err or "registered no images" in err)


def _rotated_views(src, out, yaws=(-5, 0, 5)):
    """Views of one photo from its own camera centre, turned by each yaw (deg): a camera that only
    rotates. 320x240, f = 330 px; the photo's K is Strecha's."""
    from scipy.spatial.transform import Rotation

    Ks = np.array([[1379.74, 0, 760.345], [0, 1382.08, 503.405], [0, 0, 1]])
    Kv = np.array([[330.0, 0, 160], [0, 330, 120], [0, 0, 1]])
    img = cv2.imread(str(src))
    for i, yaw in enumerate(yaws):
        R = Rotation.from_euler("yx", [yaw, 0.5 * i], degrees=True).as_matrix()
        view = cv2.warpPerspective(img, Ks @ R.T @ np.linalg.inv(Kv), (320, 240),
                                   flags=cv2.INTER_AREA | cv2.WARP_INVERSE_MAP)
        cv2.imwrite(str(_mkdir(out) / f"{i}.jpg"), view)
    return out


def test_map_of_a_camera_that_only_rotates_says_so(datasets, tmp_path, capfd):
    views = _rotated_views(datasets / "strecha" / "fountain-P11" / "images" / "0005.jpg", tmp_path / "rot")
    assert main(["map", "--images", str(views), "--out", str(tmp_path / "m"), "--no-progress"]) == 1
    err = capfd.readouterr().err
    assert err.startswith("deviloc-jax: error: structure-from-motion found no baseline") and len(err.splitlines()) == 1
    assert "every one of the 3 matched pairs" in err and "only rotates" in err
    # --verbose: pycolmap's own log too
    assert main(["map", "--images", str(views), "--out", str(tmp_path / "m"), "--no-progress", "--verbose"]) == 1
    err = capfd.readouterr().err
    assert len(err.splitlines()) > 20 and "initial image pair" in err and "found no baseline" in err


def _posed_photos(datasets, out, scale, ids):
    """fountain-P11 photos `ids` at `scale` with their ground-truth poses and cameras (map --poses files)."""
    from deviloc_jax.cameras import Camera
    from deviloc_jax.datasets.strecha import load_scene
    from deviloc_jax.results import write_results

    scene = load_scene(datasets / "strecha" / "fountain-P11")
    lines = []
    for n in (f"{i:04d}.jpg" for i in ids):
        img = cv2.imread(str(scene.image_dir / n))
        small = cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
        cv2.imwrite(str(_mkdir(out / "images") / n), small)
        fx, fy, cx, cy = scene.cameras[n].params
        lines.append(Camera("PINHOLE", small.shape[1], small.shape[0], (fx * scale, fy * scale, cx * scale,
                                                                          cy * scale)).to_line(n))
    (out / "cameras.txt").write_text("\n".join(lines) + "\n")
    write_results(out / "poses.txt", {n: scene.poses[n] for n in sorted(scene.poses) if int(n[:4]) in ids})
    return out


def _model_reprojection_errors(model):
    """Every observation's pixel error in a COLMAP model, from pycolmap's own projection."""
    import pycolmap

    rec = pycolmap.Reconstruction(str(model))
    errs = []
    for img in rec.images.values():
        cam = rec.cameras[img.camera_id]
        for p in img.points2D:
            if p.has_point3D():
                uv = cam.img_from_cam(img.cam_from_world() * rec.points3D[p.point3D_id].xyz)
                errs.append(np.linalg.norm(uv - p.xy))
    return np.array(errs)


def test_map_with_known_poses_reports_its_errors_and_warns_of_few_points(datasets, tmp_path, capfd):
    """Thumbnails (96x64) triangulate to a handful of points: the map is written, with one warning
    line, and the summary's reprojection error is the points' real one under the known poses."""
    posed = _posed_photos(datasets, tmp_path, 1 / 16, (0, 1, 2))
    model = tmp_path / "m"
    assert main(["map", "--images", str(posed / "images"), "--out", str(model), "--poses", str(posed / "poses.txt"),
                 "--cameras", str(posed / "cameras.txt"), "--no-progress"]) == 0
    out, err = capfd.readouterr()
    summary = json.loads((model / "summary.json").read_text())
    n = summary["points"]
    assert 0 < n < 100 and err == f"deviloc-jax map: warning: {summary['warnings'][0]}\n"
    assert summary["warnings"][0].startswith(f"the map has only {n} 3D points (fewer than 100)")
    errors = _model_reprojection_errors(model)
    assert 0.05 < summary["mean_reprojection_error_px"] < 4
    assert summary["mean_reprojection_error_px"] == pytest.approx(errors.mean(), rel=1e-6)
    assert summary["mean_track_length"] == pytest.approx(len(errors) / n)
    assert f"mean reprojection error {errors.mean():.2f} px" in out


def test_map_refuses_poses_that_are_not_unit_quaternions(tmp_path, capsys):
    (tmp_path / "images").mkdir()
    (tmp_path / "cameras.txt").write_text("a.jpg PINHOLE 64 48 50 50 32 24\n")
    for line, needle in (("a.jpg 0.5 0.5 0.5 0.6 0 0 1", "has norm 1.05357, not 1 (within 0.001)"),
                         ("a.jpg 0 0 0 0 0 0 1", "has norm 0, not 1 (within 0.001)")):
        (tmp_path / "poses.txt").write_text("# name qw qx qy qz tx ty tz\nb.jpg 1 0 0 0 0 0 0\n" + line + "\n")
        assert main(["map", "--images", str(tmp_path / "images"), "--out", str(tmp_path / "m"), "--poses",
                     str(tmp_path / "poses.txt"), "--cameras", str(tmp_path / "cameras.txt")]) == 1
        err = capsys.readouterr().err
        assert err == (f"deviloc-jax: error: {tmp_path / 'poses.txt'}:3: the quaternion qw qx qy qz of a.jpg {needle}: "
                       "expected 'name qw qx qy qz tx ty tz', a unit quaternion first\n")
    # within the tolerance (4 decimals), accepted and normalised
    (tmp_path / "poses.txt").write_text("a.jpg 0.7071 0.7071 0 0 0 0 1\n")
    from deviloc_jax.results import read_results

    R = read_results(tmp_path / "poses.txt", unit_tol=1e-3)["a.jpg"][:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
