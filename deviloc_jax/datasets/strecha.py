"""Strecha multi-view benchmark in the openMVG SfM_quality_evaluation layout.

    SCENE/images/NNNN.jpg, SCENE/images/K.txt
    SCENE/gt_dense_cameras/NNNN.jpg.camera   K (3 rows), distortion (1 row), R (3 rows,
                                            camera-to-world), C (camera centre), "W H"

Evaluation protocol (`split_even_odd`): even-numbered images build the map, odd-numbered
ones are the queries.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..cameras import Camera, check_pose
from ..errors import MapError
from . import PosedImages
from .evalset import EvalDataset, Protocol


def read_camera_file(path: Path) -> tuple[Camera, np.ndarray]:
    """One `.camera` file -> (PINHOLE Camera, [4,4] world-to-camera)."""
    try:
        vals = [list(map(float, line.split())) for line in Path(path).read_text().splitlines() if line.strip()]
    except (OSError, ValueError) as e:
        raise MapError(f"cannot read Strecha camera file {path}: {e}") from e
    if len(vals) < 9 or any(len(v) != 3 for v in vals[:8]) or len(vals[8]) != 2:
        raise MapError(f"{path}: expected 9 lines (K x3, distortion, R x3, C, 'W H')")
    K, dist, R_c2w, C = np.array(vals[:3]), np.array(vals[3]), np.array(vals[4:7]), np.array(vals[7])
    if np.any(dist != 0):
        raise MapError(f"{path}: non-zero distortion {dist} is not supported")
    T = np.eye(4)
    T[:3, :3] = R_c2w.T
    T[:3, 3] = -R_c2w.T @ C
    try:
        cam = Camera.pinhole(K, int(vals[8][0]), int(vals[8][1]))
    except (MapError, ValueError, OverflowError) as e:
        raise MapError(f"{path}: {e}") from None
    return cam, check_pose(T, str(path))


def load_scene(scene_dir: str | Path) -> PosedImages:
    """All images of a Strecha scene with their ground-truth cameras."""
    scene = Path(scene_dir)
    cam_dir, img_dir = scene / "gt_dense_cameras", scene / "images"
    if not cam_dir.is_dir() or not img_dir.is_dir():
        raise MapError(f"{scene} is not a Strecha scene: expected images/ and gt_dense_cameras/")
    names, cameras, poses = [], {}, {}
    for f in sorted(cam_dir.glob("*.camera")):
        name = f.name[: -len(".camera")]
        if not (img_dir / name).is_file():
            raise MapError(f"camera file {f} has no image {img_dir / name}")
        cameras[name], poses[name] = read_camera_file(f)
        names.append(name)
    if not names:
        raise MapError(f"no *.camera files in {cam_dir}")
    return PosedImages(img_dir, names, cameras, poses)


def image_number(name: str) -> int:
    """The number in an image's name (the digits of its stem: 0007.jpg -> 7); MapError if none."""
    digits = "".join(ch for ch in Path(name).stem if ch.isdigit())
    if not digits:
        raise MapError(f"image name {name!r} has no number")
    return int(digits)


def split_even_odd(scene: PosedImages) -> tuple[list[str], list[str]]:
    """(map names: even image numbers, query names: odd image numbers)."""
    return ([n for n in scene.names if image_number(n) % 2 == 0],
            [n for n in scene.names if image_number(n) % 2 == 1])


def posed_eval(scene: PosedImages, dataset: str, name: str, topk: int = 5, cache_dir=None,
               sift_options=None) -> "EvalSet":
    """The Strecha localization protocol on any posed image set: a SIFT map triangulated with
    the known poses of the even-numbered images; odd-numbered images are queries, referenced
    to the `topk` mapping cameras closest to their known centre (optical axes within 60 deg)."""
    from ..retrieval import pairs_from_poses
    from ..sfm import SiftMapOptions, build_sift_map
    from .evalset import EvalSet, queries_from_pairs

    map_names, query_names = split_even_odd(scene)
    smap = build_sift_map(scene.image_dir, map_names, scene.cameras, scene.poses,
                          sift_options or SiftMapOptions(), cache_dir=cache_dir)
    gt = {n: scene.poses[n] for n in query_names}
    pairs = pairs_from_poses(gt, smap.poses, topk)
    queries = queries_from_pairs(scene.cameras, pairs, scene.image_dir, names=query_names)
    return EvalSet(dataset, name, smap, queries, gt)


def load_eval(scene_dir, topk: int = 5, cache_dir=None, sift_options=None) -> "EvalSet":
    """The Strecha localization protocol (`posed_eval`) on a Strecha scene."""
    return posed_eval(load_scene(scene_dir), "strecha", Path(scene_dir).name, topk, cache_dir, sift_options)


def _load(scene, protocol, cache_dir):
    return load_eval(scene, topk=protocol.topk, cache_dir=cache_dir)


# This project's protocol: full 1536x1024 images, 5 pose-closest references, a 4 px snap onto
# the SIFT map, RANSAC 12 px; 8000 XFeat* features (4000 at this size doubles the baseline's
# error, docs/results.md).
EVAL = EvalDataset(
    "strecha", Protocol(image_size=1536, qt_size=4, topk=5, ransac=12.0, min_obs=10, n_matches=8192,
                      n_features=8000), _load,
    about="SIFT map from the even images (ground-truth poses), odd images are queries, 5 pose-closest references")
