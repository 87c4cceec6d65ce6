"""Aachen Day-Night (v1.0 / v1.1) in the hloc layout:

    ROOT/images/images_upright/{db,query}/...     images
    ROOT/3D-models/aachen_v_1_0/                  COLMAP model of the db images (bin or txt)
    ROOT/queries/{day,night}_time_queries_with_intrinsics.txt   `name MODEL W H params`
    ROOT/pairs/pairs-query-netvlad50.txt          (or any hloc pairs file)

Ground truth is withheld: results go to visuallocalization.net with the query's base
name (`IMG_xxx.jpg`), as the upstream writes them.
"""
from __future__ import annotations

from pathlib import Path

from ..errors import MapError
from ..maps import SceneMap
from .evalset import EvalDataset, Protocol

QUERY_LISTS = ("queries/day_time_queries_with_intrinsics.txt", "queries/night_time_queries_with_intrinsics.txt")


def load_eval(root, sfm_dir=None, pairs=None, query_lists=None, cache_dir=None):
    """EvalSet of Aachen (no ground truth). sfm_dir default ROOT/3D-models/aachen_v_1_0;
    pairs default ROOT/pairs/pairs-query-netvlad50.txt; query_lists default QUERY_LISTS
    (the ones that exist, at least one). The map holds the images the pairs name, its
    conversion cached in cache_dir/maps (None: converted every time)."""
    from ..retrieval import read_pairs
    from .evalset import EvalSet, pair_references, queries_from_pairs, read_query_list

    root = Path(root)
    image_dir = root / "images" / "images_upright"
    lists = [Path(p) for p in query_lists] if query_lists else [root / p for p in QUERY_LISTS if (root / p).exists()]
    if not lists:
        raise MapError(f"no query lists with intrinsics in {root / 'queries'}")
    cams = {}
    for p in lists:
        cams.update(read_query_list(p))
    ranked = read_pairs(Path(pairs) if pairs else root / "pairs" / "pairs-query-netvlad50.txt")
    smap = pair_references(SceneMap.from_colmap(Path(sfm_dir) if sfm_dir else root / "3D-models" / "aachen_v_1_0",
                                                image_dir, cache_dir=cache_dir), ranked, cams)
    queries = queries_from_pairs(cams, ranked, image_dir)
    return EvalSet("aachen", root.name, smap, queries, {}, {n: Path(n).name for n in cams})


def _load(scene, protocol, cache_dir, sfm=None, pairs=None):
    return load_eval(scene, sfm_dir=sfm, pairs=pairs, cache_dir=cache_dir)


EVAL = EvalDataset(
    "aachen", Protocol(image_size=864, qt_size=3, topk=50, ransac=15.0, conf_thr=0.5, max_obs=8000,
                     match_thr=0.25), _load,
    options={"sfm": "the 3D model (default ROOT/3D-models/aachen_v_1_0)",
             "pairs": "hloc pairs file (default ROOT/pairs/pairs-query-netvlad50.txt)"},
    about="Aachen Day-Night (no ground truth: submit the results file)")
