"""hloc's sparse pipeline in the harness (lifting method "sparse"): XFeat sparse keypoints matched
by LighterGlue (`models.lighterglue.XFeatLGMatcher`), a map triangulated from those keypoints with
the known poses held fixed (`build_sparse_map`, through pycolmap, as hloc's triangulation; the
database import is `sfm.import_sparse`), and lifting by keypoint identity
(`lifting.lift_by_identity`).

    smap = sparse_map_like(smap, make_matcher("xfeat-lg"), cache_dir)   # same images and poses
    lifted = lifting.lift_by_identity(kq, obs3d, is_obs)  # from `lifting.observed_points`

The map's observations are the extracted keypoints themselves (matcher convention), so a
query-to-reference match lands on an observation exactly, up to the float32 rounding of the
COLMAP round trip (`lifting.KEYPOINT_IDENTITY_PX`). "deviloc"'s second pass builds the same kind of
map on each weak query's `neighbourhood` only, sharing features and pair matches (`SparseMemo`).
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .caches import LRU
from .cameras import Camera
from .errors import MapError
from .maps import SceneMap

@dataclass(frozen=True)
class SparseMapOptions:
    """Options of `build_sparse_map` (all key its cache, with the matcher's settings and weights).

    exhaustive_max: every pair of images is matched up to this many images, else each image
      with its pairs_per_image pose-nearest (optical axes within 90 deg).
    min_track_length: points seen by fewer images are dropped.
    """

    exhaustive_max: int = 60
    pairs_per_image: int = 20
    min_track_length: int = 2
    num_threads: int = -1


@dataclass
class SparseMemo:
    """What the sparse maps of one run share (the second pass's neighbourhoods overlap): each image's
    features and each pair's matches, made once while they are among the 64 images and 1024 pairs
    (about 32 MiB of matches) most recently used."""

    features: LRU = field(default_factory=lambda: LRU(64))
    matches: LRU = field(default_factory=lambda: LRU(1024))


def _pose_pairs(names: list[str], poses: dict, options: SparseMapOptions) -> list[tuple[str, str]]:
    """Every pair up to options.exhaustive_max images, else each image with its pose-nearest; each once."""
    if len(names) <= options.exhaustive_max:
        return [(a, b) for i, a in enumerate(names) for b in names[i + 1:]]
    return _nearest_pairs(names, poses, options.pairs_per_image)


def _nearest_pairs(names: list[str], poses: dict, n: int) -> list[tuple[str, str]]:
    """Each image of `names` with its n pose-nearest among them (optical axes within 90 deg); sorted, each once."""
    from .retrieval import pairs_from_poses

    sel = {x: poses[x] for x in names}
    near = pairs_from_poses(sel, sel, n, max_angle_deg=90.0)
    return sorted({tuple(sorted((a, b))) for a, refs in near.items() for b in refs})


def neighbourhood(names: list[str], poses: dict, refs: list[str], size: int,
                  n: int) -> tuple[list[str], list[tuple[str, str]]]:
    """The images and pairs of a query's own sparse map (the second pass's, `assembly.second_pass`): its
    references, then the images of `names` nearest to them taken in turn (each reference's nearest, then
    each one's second nearest, ...; optical axes within 90 deg), `size` images in all; each of those matched
    with its n pose-nearest among them. Its cost follows `size`, not the map's; a map of up to `size`
    images is whole. Returns (images in `names`' order, pairs sorted, each once)."""
    from itertools import zip_longest

    from .retrieval import pairs_from_poses

    near = pairs_from_poses({r: poses[r] for r in refs}, {x: poses[x] for x in names}, len(names),
                            max_angle_deg=90.0)
    keep = dict.fromkeys(refs)
    for x in (x for layer in zip_longest(*near.values()) for x in layer if x is not None):
        if len(keep) >= size:
            break
        keep.setdefault(x)
    local = [x for x in names if x in keep]
    return local, _nearest_pairs(local, poses, n)


def _sparse_cache_key(image_dir: Path, names, cameras, poses, options: SparseMapOptions, matcher, pairs=None) -> str:
    # pairs: only where given (maps of `_pose_pairs` keep the keys they had)
    h = hashlib.sha256(json.dumps([options.__dict__, matcher.name, repr(matcher.config), matcher.weights_digest]
                                  + ([] if pairs is None else [[list(p) for p in pairs]]),
                                  sort_keys=True, default=str).encode())
    for n in names:
        h.update(f"{n}|{hashlib.sha256((image_dir / n).read_bytes()).hexdigest()}|{cameras[n].to_line(n)}|".encode())
        h.update(np.round(np.asarray(poses[n], np.float64), 9).tobytes())
    return h.hexdigest()[:20]


def build_sparse_map(image_dir: str | os.PathLike, names: list[str], cameras: dict[str, Camera],
                     poses: dict[str, np.ndarray], matcher, options: SparseMapOptions = SparseMapOptions(),
                     cache_dir: str | os.PathLike | None = None, progress: bool = False,
                     verbose: bool = False, pairs: list[tuple[str, str]] | None = None,
                     memo: "SparseMemo | None" = None) -> SceneMap:
    """The hloc-style twin of `sfm.build_sift_map`: a point cloud triangulated from the matcher's own sparse
    keypoints (XFeat + LighterGlue, `models.lighterglue.XFeatLGMatcher`) with the known cameras and
    world-to-camera poses held fixed.

    Every image's keypoints and the pairs' matches (`pairs`, default `_pose_pairs`) go into a pycolmap
    database, pairs are verified geometrically, then `pycolmap.triangulate_points`. memo: features and pair
    matches kept between the maps of one run (`SparseMemo`). The map's observations are the
    keypoints themselves, bit for bit (`matcher.extract`'s, in the matcher convention), so a
    localization match to a reference keypoint finds its 3D point by identity (lifting method
    "sparse"). Cached in cache_dir/sparse_maps/<key>.npz; the key covers the image contents,
    cameras, poses, options and the matcher's settings and weights. verbose: pycolmap's log on
    stderr (`sfm.pycolmap_log`).
    Raises MapError for missing images, fewer than 2 images, an image with too few keypoints, or a
    triangulation that finds no point.
    """
    from .sfm import cached_map, import_sparse, pycolmap_log, set_known_cameras, sparse_features, triangulate_known

    image_dir = Path(image_dir)
    path, smap = cached_map(image_dir, names, "sparse", cache_dir, "sparse_maps",
                            lambda: _sparse_cache_key(image_dir, names, cameras, poses, options, matcher, pairs))
    if smap is not None:
        return smap
    memo = SparseMemo() if memo is None else memo
    feats = sparse_features(matcher, image_dir, names, progress, memo.features)
    pairs = _pose_pairs(names, poses, options) if pairs is None else pairs
    work = Path(tempfile.mkdtemp(prefix="sparse_map_"))
    try:
        with pycolmap_log(verbose):
            db_path = work / "database.db"
            db_images = import_sparse(db_path, work, image_dir, feats, pairs, matcher, "PINHOLE", single_camera=False,
                                      progress=progress, memo=memo.matches)
            set_known_cameras(db_path, names, cameras, db_images)
            rec = triangulate_known(db_path, image_dir, names, cameras, poses, db_images, work)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    pids = sorted(p for p, pt in rec.points3D.items() if pt.track.length() >= options.min_track_length)
    if not pids:
        raise MapError(f"triangulation of the XFeat + LighterGlue matches of {len(names)} images in {image_dir} "
                       "found no 3D points: do the images overlap, and are the poses world-to-camera?")
    index = {p: i for i, p in enumerate(pids)}
    obs_xy, obs_ids = {}, {}
    for n in names:
        img = rec.images[db_images[n].image_id]
        seen = [(k, index[p.point3D_id]) for k, p in enumerate(img.points2D) if p.has_point3D() and p.point3D_id in index]
        obs_xy[n] = feats[n][0][[k for k, _ in seen]].astype(np.float64).reshape(-1, 2)
        obs_ids[n] = np.array([i for _, i in seen], np.int64)
    smap = SceneMap(list(names), {n: cameras[n] for n in names}, {n: np.asarray(poses[n], np.float64) for n in names},
                    np.array([rec.points3D[p].xyz for p in pids], np.float64).reshape(-1, 3), obs_xy, obs_ids,
                    image_dir)
    smap.save(path)
    return smap


def sparse_map_like(smap: SceneMap, matcher, cache_dir=None, progress: bool = False,
                    options: SparseMapOptions = SparseMapOptions()) -> SceneMap:
    """`build_sparse_map` of the images, cameras and poses of another map (its points are not used)."""
    return build_sparse_map(smap.image_dir, smap.names, smap.cameras, smap.poses, matcher, options,
                            cache_dir=cache_dir, progress=progress)
