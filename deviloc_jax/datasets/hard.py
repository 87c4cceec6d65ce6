"""The project's hard-query set: cases where one input of the pipeline is weak (the matches, the
viewpoint, the map), each a folder `eval/hard_set.py` (`deviloc-jax hard-set`) writes from a
posed image set (docs/results.md, "Hard queries").

    CASE/case.json   {"source": scene folder, "layout": `posed` layout, "kind": light |
                      extrapolated | wide | poor-map, "about": one line,
                      "map": [names], "queries": [names],
                      "skip_nearest": k (the k pose-nearest references withheld),
                      "map_keep": {name: fraction of that image's map observations kept},
                      "relit": true (query images are CASE/images/NAME, relit), "seed": int}
    CASE/images/     the relit query images ("relit" cases only)

`evaluate hard --scene CASE` localizes its queries under the Strecha protocol: a SIFT map
triangulated with the known poses of the case's map images, the pose-nearest references
(optical axes within 60 deg) after the withheld ones, ground truth from the source.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..errors import MapError
from .evalset import EvalDataset, EvalSet, Protocol

KINDS = ("light", "extrapolated", "wide", "poor-map")


def read_case(case_dir) -> dict:
    """case.json of a hard-set case, checked (MapError naming what is wrong)."""
    path = Path(case_dir) / "case.json"
    try:
        case = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise MapError(f"{case_dir}: not a hard-set case (run `deviloc-jax hard-set`): {e}") from None
    missing = [k for k in ("source", "kind", "map", "queries") if k not in case]
    if missing:
        raise MapError(f"{path}: missing {missing}")
    if case["kind"] not in KINDS:
        raise MapError(f"{path}: kind {case['kind']!r} is not one of {KINDS}")
    return case


def keep_observations(smap, keep: dict[str, float], seed: int = 0):
    """The map with only a seeded random fraction keep[name] of each named image's observations (the
    points stay, seen by the other images): a reference that saw little of the map.

    keep: name -> fraction in [0, 1]; images not named keep all. Returns a new SceneMap.
    """
    from ..maps import SceneMap

    rng = np.random.default_rng(seed)
    xy, ids = dict(smap.obs_xy), dict(smap.obs_ids)
    for n, f in sorted(keep.items()):
        if n not in smap.obs_ids:
            raise MapError(f"map_keep names {n}, which is not a map image")
        if not 0 <= f <= 1:
            raise MapError(f"map_keep[{n}] = {f} is not a fraction in [0, 1]")
        m = len(ids[n])
        sel = np.sort(rng.choice(m, int(round(f * m)), replace=False))
        xy[n], ids[n] = xy[n][sel], ids[n][sel]
    return SceneMap(list(smap.names), dict(smap.cameras), dict(smap.poses), smap.points3d, xy, ids, smap.image_dir)


def load_case(case_dir, topk: int = 5, cache_dir=None) -> EvalSet:
    """The EvalSet of one hard-set case (module docstring)."""
    from ..sfm import SiftMapOptions, build_sift_map
    from ..query import Query
    from .posed import read_posed

    case_dir = Path(case_dir)
    case = read_case(case_dir)
    scene = read_posed(case["source"], case.get("layout"))
    unknown = [n for n in case["map"] + case["queries"] if n not in scene.poses]
    if unknown:
        raise MapError(f"{case_dir / 'case.json'}: {unknown[:3]} are not images of {case['source']}")
    smap = build_sift_map(scene.image_dir, case["map"], scene.cameras, scene.poses, SiftMapOptions(),
                          cache_dir=cache_dir)
    if case.get("map_keep"):
        smap = keep_observations(smap, case["map_keep"], int(case.get("seed", 0)))
    gt = {n: scene.poses[n] for n in case["queries"]}
    refs = case_refs(case, gt, smap.poses, topk)
    image_dir = case_dir / "images" if case.get("relit") else scene.image_dir
    queries = [Query(n, image_dir / n, scene.cameras[n], refs[n]) for n in case["queries"]]
    return EvalSet("hard", case_dir.name, smap, queries, gt)


def case_refs(case: dict, query_poses: dict, map_poses: dict, topk: int) -> dict[str, list[str]]:
    """Each query's references in a case (`read_case`): the topk pose-nearest map images (optical axes
    within 60 deg) after the case's skip_nearest withheld. query_poses: the queries' world-to-camera
    [4, 4]; map_poses: the map images' (name -> pose, the map's order)."""
    from ..retrieval import pairs_from_poses

    skip = int(case.get("skip_nearest", 0))
    pairs = pairs_from_poses(query_poses, map_poses, topk + skip)
    return {q: r[skip:] for q, r in pairs.items()}


def _load(scene, protocol, cache_dir):
    return load_case(scene, topk=protocol.topk, cache_dir=cache_dir)


EVAL = EvalDataset(
    "hard", Protocol(image_size=1536, qt_size=4, topk=5, ransac=12.0, min_obs=10, n_matches=8192, n_features=8000),
    _load, about="a case of the project's hard-query set (`deviloc-jax hard-set`) under the Strecha protocol and "
                 "protocol")
