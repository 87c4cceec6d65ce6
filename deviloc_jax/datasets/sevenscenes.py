"""Microsoft 7-Scenes: SCENE/seq-XX/frame-XXXXXX.{color.png|color.jpg, depth.png, pose.txt},
SCENE/TrainSplit.txt and TestSplit.txt (lines `sequenceN`).

Poses are camera-to-world 4x4 (inverted here). The colour camera is modelled as hloc does:
SIMPLE_PINHOLE 640x480, f=525, principal point (320, 240). Depth PNGs are uint16 mm, 0 and
65535 invalid, from a depth camera that is not registered to the colour one (f=585).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..cameras import Camera
from ..errors import MapError
from . import PosedImages
from .evalset import EvalDataset, Protocol

COLOR_CAMERA = Camera("SIMPLE_PINHOLE", 640, 480, (525.0, 320.0, 240.0))
DEPTH_FOCAL = 585.0


def read_split(path) -> list[str]:
    """TrainSplit.txt / TestSplit.txt -> sequence folder names (`sequence2` -> `seq-02`)."""
    path = Path(path)
    if not path.is_file():
        raise MapError(f"7-Scenes split file not found: {path}")
    seqs = []
    for line in path.read_text().split():
        digits = "".join(ch for ch in line if ch.isdigit())
        if not line.lower().startswith("sequence") or not digits:
            raise MapError(f"{path}: expected lines like 'sequence1', got {line!r}")
        seqs.append(f"seq-{int(digits):02d}")
    return seqs


def read_pose(path) -> np.ndarray:
    """frame-XXXXXX.pose.txt (camera-to-world) -> [4,4] world-to-camera."""
    try:
        c2w = np.loadtxt(path, dtype=np.float64)
    except (OSError, ValueError) as e:
        raise MapError(f"cannot read 7-Scenes pose {path}: {e}") from e
    if c2w.shape != (4, 4) or not np.all(np.isfinite(c2w)):
        raise MapError(f"{path}: expected a finite 4x4 matrix, got shape {c2w.shape}")
    return np.linalg.inv(c2w)


def read_depth(path) -> np.ndarray:
    """depth PNG -> [H, W] float32 metres, 0 where invalid (0 or 65535)."""
    import cv2

    d = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if d is None:
        raise MapError(f"cannot read 7-Scenes depth {path}")
    d = d.astype(np.float32)
    d[(d == 0) | (d == 65535)] = 0
    return d / 1000.0


def load_split(scene_dir, split: str) -> PosedImages:
    """Frames of the sequences in `split` ("train" | "test") with colour camera and GT pose."""
    scene = Path(scene_dir)
    seqs = read_split(scene / {"train": "TrainSplit.txt", "test": "TestSplit.txt"}[split])
    names, poses = [], {}
    for s in seqs:
        if not (scene / s).is_dir():
            raise MapError(f"{scene}: split lists {s} but the folder is missing")
        for img in sorted((scene / s).glob("frame-*.color.*")):
            name = f"{s}/{img.name}"
            poses[name] = read_pose(scene / s / (img.name.split(".color.")[0] + ".pose.txt"))
            names.append(name)
    if not names:
        raise MapError(f"no frame-*.color.* images in {scene} for the {split} split {seqs}")
    return PosedImages(scene, names, {n: COLOR_CAMERA for n in names}, poses)


def load_eval(scene_dir, sfm_dir=None, pairs=None, topk: int = 10, cache_dir=None, sift_options=None):
    """EvalSet: map from the training sequences, queries = test sequences with GT poses.

    sfm_dir: an hloc `7scenes_sfm_triangulated/SCENE/triangulated` COLMAP model (names
      `seq-XX/frame-XXXXXX.color.png`); None builds a SIFT map from the training frames with
      their GT poses. pairs: hloc pairs file (e.g. DenseVLAD top-10); None = pose-based.
    """
    from ..maps import SceneMap
    from ..sfm import SiftMapOptions, build_sift_map
    from ..retrieval import pairs_from_poses, read_pairs
    from .evalset import EvalSet, queries_from_pairs

    train, test = load_split(scene_dir, "train"), load_split(scene_dir, "test")
    if sfm_dir is not None:
        smap = SceneMap.from_colmap(sfm_dir, train.image_dir)
        smap = smap.subset([n for n in train.names if n in smap.cameras])
    else:
        smap = build_sift_map(train.image_dir, train.names, train.cameras, train.poses,
                              sift_options or SiftMapOptions(), cache_dir=cache_dir)
    ranked = read_pairs(pairs) if pairs is not None else pairs_from_poses(test.poses, smap.poses, topk)
    queries = queries_from_pairs(test.cameras, ranked, test.image_dir, names=test.names)
    return EvalSet("7scenes", Path(scene_dir).name, smap, queries, dict(test.poses))


def _load(scene, protocol, cache_dir, sfm=None, pairs=None):
    return load_eval(scene, sfm_dir=sfm, pairs=pairs, topk=protocol.topk, cache_dir=cache_dir)


EVAL = EvalDataset(
    "7scenes", Protocol(image_size=640, qt_size=2, topk=10, ransac=20.0, max_obs=5000, match_thr=0.3), _load,
    options={"sfm": "hloc 7scenes_sfm_triangulated/SCENE/triangulated model (default: a SIFT map of the "
                    "training frames)", "pairs": "hloc pairs file (default: pose-based)"},
    about="one 7-Scenes scene: map from the training sequences, the test sequences are queries")
