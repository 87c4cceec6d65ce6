"""Localization benchmark on a scene written by `SyntheticScene.write`.

    SCENE/images/<name>.png        mapping and query views
    SCENE/sfm/{cameras,images,points3D}.txt   COLMAP text model of the mapping views
    SCENE/queries.json             per query: name, K (pixel centre at integer), T, width, height

References per query: the `topk` mapping cameras closest to its ground-truth centre
(retrieval is not under test here).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..cameras import Camera
from ..errors import MapError
from ..maps import SceneMap


def load_eval(scene_dir, topk: int = 3) -> "EvalSet":
    """EvalSet of a written synthetic scene (ground truth for every query)."""
    from ..retrieval import pairs_from_poses
    from .evalset import EvalSet, queries_from_pairs

    scene = Path(scene_dir)
    qfile = scene / "queries.json"
    if not qfile.is_file() or not (scene / "sfm").is_dir():
        raise MapError(f"{scene} is not a synthetic scene (expected queries.json and sfm/; "
                       "write one with SyntheticScene.write)")
    smap = SceneMap.from_colmap(scene / "sfm", scene / "images")
    doc = json.loads(qfile.read_text())
    gt, cams = {}, {}
    for q in doc["queries"]:
        cams[q["name"]] = Camera.from_K_center(q["K"], q["width"], q["height"])
        gt[q["name"]] = np.asarray(q["T"], np.float64)
    pairs = pairs_from_poses(gt, smap.poses, topk)
    queries = queries_from_pairs(cams, pairs, scene / "images", names=list(gt))
    return EvalSet("synthetic", f"seed{doc.get('seed', 0)}", smap, queries, gt)
