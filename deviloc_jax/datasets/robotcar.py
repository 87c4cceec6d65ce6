"""RobotCar Seasons in the upstream / hloc layout:

    ROOT/images/<condition>/<left|rear|right>/<timestamp>.jpg
    ROOT/intrinsics/<cam>_intrinsics.txt           lines `fx: v`, `fy: v`, `cx: v`, `cy: v`
    ROOT/3D-models/individual/colmap_reconstructions/<LLL>_aligned/   per-location models (txt;
                                                   image names end in .png, files are .jpg)
    ROOT/3D-models/individual/queries_per_location/queries_location_<LLL>.txt
    ROOT/pairs-query-cosplace20.txt                (any hloc pairs file)

The per-location models are merged into one SceneMap (a query's references come from the
pairs file, which stays inside the query's location). Queries are SIMPLE_RADIAL 1024x1024
with k=0. No ground truth; results are named `<cam>/<timestamp>.jpg` (last two parts).
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ..cameras import Camera
from ..errors import MapError
from ..maps import SceneMap
from .evalset import EvalDataset, Protocol

SIZE = (1024, 1024)


def read_intrinsics(path) -> Camera:
    """<cam>_intrinsics.txt -> SIMPLE_RADIAL camera (fx, cx, cy, k=0) as the upstream builds it."""
    vals = {}
    for line in Path(path).read_text().splitlines():
        m = re.match(r"\s*(fx|fy|cx|cy)\s*[:=]?\s*([-+0-9.eE]+)", line)
        if m:
            vals[m.group(1)] = float(m.group(2))
    if set(vals) != {"fx", "fy", "cx", "cy"}:
        raise MapError(f"{path}: expected fx, fy, cx, cy lines, found {sorted(vals)}")
    return Camera("SIMPLE_RADIAL", SIZE[0], SIZE[1], (vals["fx"], vals["cx"], vals["cy"], 0.0))


def merge_maps(maps: list[SceneMap], image_dir) -> SceneMap:
    """One SceneMap of several (point indices offset; image names must be unique)."""
    names, cams, poses, xy, ids, pts, off = [], {}, {}, {}, {}, [], 0
    for m in maps:
        dup = set(m.names) & set(cams)
        if dup:
            raise MapError(f"image names repeat across models: {sorted(dup)[:3]}")
        names += m.names
        cams.update(m.cameras)
        poses.update(m.poses)
        xy.update(m.obs_xy)
        ids.update({n: m.obs_ids[n] + off for n in m.names})
        pts.append(m.points3d)
        off += len(m.points3d)
    return SceneMap(names, cams, poses, np.concatenate(pts + [np.zeros((0, 3))]), xy, ids, Path(image_dir))


def load_eval(root, pairs=None, locations=None):
    """EvalSet of RobotCar Seasons (no ground truth). locations: location numbers to load
    (default: every *_aligned model found)."""
    from ..retrieval import read_pairs
    from .evalset import EvalSet, queries_from_pairs

    root = Path(root)
    image_dir = root / "images"
    rec_dir = root / "3D-models" / "individual" / "colmap_reconstructions"
    q_dir = root / "3D-models" / "individual" / "queries_per_location"
    model_dirs = sorted(rec_dir.glob("*_aligned")) if locations is None else \
        [rec_dir / f"{int(k):03d}_aligned" for k in locations]
    if not model_dirs:
        raise MapError(f"no per-location models (*_aligned) in {rec_dir}")
    maps = []
    for d in model_dirs:
        m = SceneMap.from_colmap(d, image_dir)
        ren = {n: n.replace(".png", ".jpg") for n in m.names}
        maps.append(SceneMap([ren[n] for n in m.names], {ren[n]: c for n, c in m.cameras.items()},
                             {ren[n]: p for n, p in m.poses.items()}, m.points3d,
                             {ren[n]: v for n, v in m.obs_xy.items()}, {ren[n]: v for n, v in m.obs_ids.items()},
                             image_dir))
    smap = merge_maps(maps, image_dir)
    cams = {c: read_intrinsics(root / "intrinsics" / f"{c}_intrinsics.txt") for c in ("left", "rear", "right")}
    ranked = read_pairs(Path(pairs) if pairs else root / "pairs-query-cosplace20.txt")
    qcams = {}
    for d in model_dirs:
        qfile = q_dir / f"queries_location_{d.name.split('_')[0]}.txt"
        if not qfile.is_file():
            raise MapError(f"query list missing: {qfile}")
        for name in (ln.strip() for ln in qfile.read_text().splitlines()):
            if not name:
                continue
            cam = name.split("/")[1]
            if cam not in cams:
                raise MapError(f"{qfile}: query {name} names unknown camera {cam!r}")
            qcams[name] = cams[cam]
    queries = queries_from_pairs(qcams, ranked, image_dir)
    return EvalSet("robotcar", root.name, smap, queries, {},
                   {q.name: "/".join(q.name.split("/")[-2:]) for q in queries})


def _load(scene, protocol, cache_dir, pairs=None):
    return load_eval(scene, pairs=pairs)


EVAL = EvalDataset(
    "robotcar", Protocol(image_size=864, qt_size=4, topk=20, ransac=15.0, conf_thr=0.5, max_obs=10000,
                       match_thr=0.25), _load,
    options={"pairs": "hloc pairs file"}, about="RobotCar Seasons (no ground truth: submit the results file)")
