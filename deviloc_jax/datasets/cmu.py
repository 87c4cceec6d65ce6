"""Extended CMU-Seasons in the upstream / hloc layout, one slice at a time:

    ROOT/intrinsics.txt                      `c0 OPENCV W H fx fy cx cy k1 k2 p1 p2` (c0, c1)
    ROOT/sliceN/database/*.jpg, query/*.jpg
    ROOT/sliceN/sparse/                      COLMAP model of the database images
    ROOT/sliceN/test-images-sliceN.txt       query names (`img_XXXXX_cK_...jpg`)
    ROOT/sliceN/pairs-query-<type>.txt       `query/<name> database/<name>`

No ground truth; results are named by the query's base name.
"""
from __future__ import annotations

from pathlib import Path

from ..errors import MapError
from ..maps import SceneMap
from .evalset import EvalDataset, Protocol


def load_eval(root, slice_id: int, pair_type: str = "cosplace10"):
    from ..retrieval import read_pairs
    from .evalset import EvalSet, queries_from_pairs, read_name_list, read_query_list

    root = Path(root)
    sdir = root / f"slice{slice_id}"
    cams = read_query_list(root / "intrinsics.txt")
    smap = SceneMap.from_colmap(sdir / "sparse", sdir / "database")
    raw = read_pairs(sdir / f"pairs-query-{pair_type}.txt")
    ranked = {q.replace("query/", "", 1): [r.replace("database/", "", 1) for r in rs] for q, rs in raw.items()}
    qcams = {}
    for name in read_name_list(sdir / f"test-images-slice{slice_id}.txt"):
        parts = name.split("_")
        if len(parts) < 3 or parts[2] not in cams:
            raise MapError(f"query {name}: camera {parts[2] if len(parts) > 2 else '?'} not in intrinsics.txt "
                           f"({sorted(cams)})")
        qcams[name] = cams[parts[2]]
    queries = queries_from_pairs(qcams, ranked, sdir / "query")
    return EvalSet("cmu", sdir.name, smap, queries, {}, {q.name: Path(q.name).name for q in queries})


def _load(scene, protocol, cache_dir, slice=None):
    return load_eval(scene, slice)


EVAL = EvalDataset("cmu", Protocol(image_size=864, qt_size=4, topk=10, ransac=15.0, max_obs=10000, match_thr=0.25), _load,
                   options={"slice": "the slice number"}, required=("slice",),
                   about="Extended CMU-Seasons, one slice (no ground truth: submit the results file)")
