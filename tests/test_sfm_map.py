"""From a folder of photos to poses: `deviloc-jax map` (pycolmap SfM), then `localize` of a
photo that is not in the map, checked against the ground truth after a similarity alignment."""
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


def test_map_then_localize_a_held_back_photo(photos, datasets, tmp_path, capsys):
    from deviloc_jax.cameras import camera_center
    from deviloc_jax.datasets.strecha import load_scene
    from deviloc_jax.maps import SceneMap
    from deviloc_jax.metrics import pose_error, read_results, similarity_from_centres, transform_pose

    model = tmp_path / "model"
    assert main(["map", "--images", str(photos / "map"), "--out", str(model), "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "4/4 images registered" in out and (model / "summary.json").is_file()
    smap = SceneMap.from_colmap(model, photos / "map")
    assert smap.names == ["0000.jpg", "0002.jpg", "0004.jpg", "0006.jpg"] and len(smap.points3d) > 300
    # the query's intrinsics: Strecha's K at half size (COLMAP convention)
    (tmp_path / "q.txt").write_text("0003.jpg PINHOLE 768 512 689.87 691.04 380.1725 251.7025\n")
    assert main(["localize", "--map", str(model), "--images", str(photos / "map"), "--query-images",
                 str(photos / "query"), "--queries", str(tmp_path / "q.txt"), "--out", str(tmp_path / "res.txt"),
                 "--method", "triangulation", "--topk", "4", "--image-size", "768", "--no-progress",
                 "--pictures", "1"]) == 0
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
