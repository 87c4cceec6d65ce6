"""Cambridge Landmarks: SCENE/dataset_train.txt, dataset_test.txt (3 header lines, then
`seqN/frameXXXXX.png X Y Z W P Q R`: camera centre and world-to-camera quaternion, as
VisualSFM writes them) and the scene's SfM model (hloc's
CambridgeLandmarks_Colmap_Retriangulated_1024px/SCENE/model_train, at 1024 px: rescaled here
to the images' resolution)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..cameras import qvec_to_rotmat
from ..errors import MapError
from ..images import image_dimensions
from ..maps import SceneMap
from ..pixels import to_original
from .evalset import EvalDataset, Protocol


def read_dataset_file(path) -> dict[str, np.ndarray]:
    """dataset_train.txt / dataset_test.txt -> name -> [4,4] world-to-camera."""
    path = Path(path)
    if not path.is_file():
        raise MapError(f"Cambridge list not found: {path}")
    poses = {}
    for k, line in enumerate(path.read_text().splitlines()[3:], 4):
        elems = line.split()
        if not elems:
            continue
        if len(elems) != 8:
            raise MapError(f"{path}:{k}: expected 'name X Y Z W P Q R', got {line!r}")
        C, q = np.array(elems[1:4], float), np.array(elems[4:8], float)
        R = qvec_to_rotmat(q)
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, -R @ C
        poses[elems[0]] = T
    return poses


def rescale_to_images(smap: SceneMap) -> SceneMap:
    """Cameras and observations rescaled so that they match each image's real resolution."""
    for n in smap.names:
        cam = smap.cameras[n]
        w, h = image_dimensions(smap.image_path(n))
        if (w, h) == (cam.width, cam.height):
            continue
        sx, sy = w / cam.width, h / cam.height
        if abs(sx - sy) > 1e-3:
            raise MapError(f"{n}: image {w}x{h} is not a uniform rescale of the model's {cam.width}x{cam.height}")
        smap.cameras[n] = cam.scaled(sx, sx)
        smap.obs_xy[n] = to_original(smap.obs_xy[n], sx)        # the model's image is this one resized by 1 / sx
    return smap


def load_eval(scene_dir, sfm_dir, pairs=None, topk: int = 20, query_model_dir=None):
    """EvalSet of one Cambridge scene.

    sfm_dir: model of the training images (hloc model_train). query_model_dir: a model that
      also holds the test images (hloc empty_all), for their intrinsics; default: the
      intrinsics of the training camera (one camera per scene at 1024 px, rescaled).
    pairs: hloc pairs file (NetVLAD top-20); None = pose-based from dataset_test.txt.
    Ground truth: the poses of dataset_test.txt.
    """
    from ..retrieval import pairs_from_poses, read_pairs
    from .evalset import EvalSet, queries_from_pairs

    scene = Path(scene_dir)
    train = read_dataset_file(scene / "dataset_train.txt")
    test = read_dataset_file(scene / "dataset_test.txt")
    smap = SceneMap.from_colmap(sfm_dir, scene)
    smap = rescale_to_images(smap.subset([n for n in smap.names if n in train] or smap.names))
    if query_model_dir is not None:
        qfull = SceneMap.from_colmap(query_model_dir, scene)
        cams = rescale_to_images(qfull.subset([n for n in test if n in qfull.cameras])).cameras
    else:
        cam0 = smap.cameras[smap.names[0]]
        cams = {n: cam0 for n in test}
    missing = [n for n in test if n not in cams]
    if missing:
        raise MapError(f"{len(missing)} test images have no camera in {query_model_dir}, e.g. {missing[:3]}")
    ranked = read_pairs(pairs) if pairs is not None else pairs_from_poses(test, smap.poses, topk)
    queries = queries_from_pairs(cams, ranked, scene, names=list(test))
    return EvalSet("cambridge", scene.name, smap, queries, test)


def _load(scene, protocol, cache_dir, sfm=None, pairs=None, query_model=None):
    return load_eval(scene, sfm, pairs=pairs, topk=protocol.topk, query_model_dir=query_model)


EVAL = EvalDataset(
    "cambridge", Protocol(image_size=864, qt_size=4, topk=20, ransac=20.0, max_obs=10000, match_thr=0.25), _load,
    options={"sfm": "the scene's model_train", "pairs": "hloc pairs file (default: pose-based)",
             "query_model": "a model holding the test images (empty_all), for their intrinsics"},
    required=("sfm",), about="one Cambridge Landmarks scene (hloc layout)")
