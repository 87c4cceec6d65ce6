"""hloc's sparse pipeline in the harness (lifting method "sparse"): XFeat sparse keypoints matched
by LighterGlue (`models.lighterglue.XFeatLGMatcher`), a map triangulated from those keypoints with
the known poses held fixed (`build_sparse_map`, through pycolmap, as hloc's triangulation), and
lifting by keypoint identity (`lift_by_identity`).

    smap = sparse_map_like(smap, make_matcher("xfeat-lg"), cache_dir)   # same images and poses
    lifted = lift_by_identity(kq, obs3d, is_obs)          # from `lifting.observed_points`

The map's observations are the extracted keypoints themselves (matcher convention), so a
query-to-reference match lands on an observation exactly, up to the float32 rounding of the
COLMAP round trip (`KEYPOINT_IDENTITY_PX`).
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .cameras import Camera
from .errors import MapError
from .io import default_cache_dir
from .maps import SceneMap

# A matched reference keypoint coincides with its map observation up to float32 rounding (the
# COLMAP model stores xy + 0.5); distinct keypoints lie >= 1 px apart.
KEYPOINT_IDENTITY_PX = 1e-3

# pycolmap verifies a pair only with >= 15 inliers (TwoViewGeometryOptions.min_num_inliers)
MIN_KEYPOINTS = 15


def lift_by_identity(kq, obs3d, is_obs):
    """The 2D-3D matches of method "sparse": each matched reference keypoint that is a map
    observation takes its point, and each (query keypoint, 3D point) pair counts once (a query
    keypoint matched into several views of one point is one correspondence, as in hloc).

    kq: [V, N, 2] query keypoints; obs3d: [V, N, 3], is_obs: [V, N] bool (`lifting.observed_points`
    at radius KEYPOINT_IDENTITY_PX). Returns lifting.Lifted (confidence 1, kind OBSERVED), in
    first-seen order.
    """
    from .lifting import OBSERVED, Lifted, LiftedMatches

    keep = np.flatnonzero(np.asarray(is_obs).reshape(-1))
    kq = np.asarray(kq, np.float32).reshape(-1, 2)
    obs3d = np.asarray(obs3d, np.float32).reshape(-1, 3)
    rows = np.concatenate([kq[keep], obs3d[keep]], axis=1)
    keep = keep[np.sort(np.unique(rows, axis=0, return_index=True)[1])]
    ones = np.ones(len(keep), np.float32)
    raw = LiftedMatches(kq[keep], obs3d[keep], ones, np.full(len(keep), OBSERVED, np.int8))
    return Lifted(raw.kq, raw.pts3d, raw.conf, raw)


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


def sparse_features(matcher, image_dir: Path, names: list[str], progress: bool = False) -> dict:
    """XFeat sparse features of every image: name -> (keypoints [n, 2] float32 in original pixels
    (matcher convention), the matcher's features). Raises MapError for an image with fewer than
    MIN_KEYPOINTS keypoints (no pair of it could be verified)."""
    from tqdm import tqdm

    from .io import read_rgb

    out = {}
    for n in tqdm(names, desc="features", disable=not progress, unit="image"):
        f = matcher.extract(read_rgb(image_dir / n))
        kpts = np.asarray(f.original_keypoints())[np.asarray(f.valid)]
        if len(kpts) < MIN_KEYPOINTS:
            raise MapError(f"{image_dir / n}: XFeat finds {len(kpts)} keypoints, fewer than the {MIN_KEYPOINTS} needed "
                           "to verify a pair (a blank, tiny or textureless image?)")
        out[n] = (kpts, f)
    return out


def import_sparse(db_path: Path, work: Path, image_dir: Path, feats: dict, pairs: list[tuple[str, str]], matcher,
                  camera_model: str, single_camera: bool, progress: bool = False) -> dict:
    """A new database with the images, their keypoints (`sparse_features`) and the matcher's matches of
    `pairs`, geometrically verified by pycolmap (hloc's import). Returns {name: database image}."""
    import pycolmap
    from tqdm import tqdm

    from .retrieval import write_pairs

    names = list(feats)
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = camera_model
    mode = pycolmap.CameraMode.SINGLE if single_camera else pycolmap.CameraMode.PER_IMAGE
    pycolmap.Database.open(db_path).close()          # creates it
    pycolmap.import_images(db_path, image_dir, camera_mode=mode, image_names=names, options=reader)
    with pycolmap.Database.open(db_path) as db:
        db_images = {img.name: img for img in db.read_all_images()}
        for n in names:
            db.write_keypoints(db_images[n].image_id, (feats[n][0] + 0.5).astype(np.float32))   # COLMAP pixels
        for a, b in tqdm(pairs, desc="matches", disable=not progress, unit="pair"):
            idx, _ = matcher.match_indices(feats[a][1], feats[b][1])
            idx = np.asarray(idx)[: len(feats[a][0])]
            rows = np.flatnonzero(idx >= 0)
            db.write_matches(db_images[a].image_id, db_images[b].image_id,
                             np.stack([rows, idx[rows]], axis=1).astype(np.uint32))
    pairs_file = work / "pairs.txt"
    by_first: dict[str, list[str]] = {}
    for a, b in pairs:
        by_first.setdefault(a, []).append(b)
    write_pairs(pairs_file, by_first)
    pycolmap.verify_matches(db_path, pairs_file)
    return db_images


def _pose_pairs(names: list[str], poses: dict, options: SparseMapOptions) -> list[tuple[str, str]]:
    """Every pair up to options.exhaustive_max images, else each image with its pose-nearest; each once."""
    if len(names) <= options.exhaustive_max:
        return [(a, b) for i, a in enumerate(names) for b in names[i + 1:]]
    from .retrieval import pairs_from_poses

    sel = {n: poses[n] for n in names}
    near = pairs_from_poses(sel, sel, options.pairs_per_image, max_angle_deg=90.0)
    return sorted({tuple(sorted((a, b))) for a, refs in near.items() for b in refs})


def _sparse_cache_key(image_dir: Path, names, cameras, poses, options: SparseMapOptions, matcher) -> str:
    h = hashlib.sha256(json.dumps([options.__dict__, matcher.name, repr(matcher.config), matcher.weights_digest],
                                  sort_keys=True, default=str).encode())
    for n in names:
        h.update(f"{n}|{hashlib.sha256((image_dir / n).read_bytes()).hexdigest()}|{cameras[n].to_line(n)}|".encode())
        h.update(np.round(np.asarray(poses[n], np.float64), 9).tobytes())
    return h.hexdigest()[:20]


def build_sparse_map(image_dir: str | os.PathLike, names: list[str], cameras: dict[str, Camera],
                     poses: dict[str, np.ndarray], matcher, options: SparseMapOptions = SparseMapOptions(),
                     cache_dir: str | os.PathLike | None = None, progress: bool = False) -> SceneMap:
    """The hloc-style twin of `sfm.build_sift_map`: a point cloud triangulated from the matcher's own sparse
    keypoints (XFeat + LighterGlue, `models.lighterglue.XFeatLGMatcher`) with the known cameras and
    world-to-camera poses held fixed.

    Every image's keypoints and the pairs' matches (`_pose_pairs`) go into a pycolmap database, pairs
    are verified geometrically, then `pycolmap.triangulate_points`. The map's observations are the
    keypoints themselves, bit for bit (`matcher.extract`'s, in the matcher convention), so a
    localization match to a reference keypoint finds its 3D point by identity (lifting method
    "sparse"). Cached in cache_dir/sparse_maps/<key>.npz; the key covers the image contents,
    cameras, poses, options and the matcher's settings and weights.
    Raises MapError for missing images, fewer than 2 images, an image with too few keypoints, or a
    triangulation that finds no point.
    """
    import pycolmap

    from .sfm import set_known_cameras, triangulate_known

    image_dir = Path(image_dir)
    missing = [n for n in names if not (image_dir / n).is_file()]
    if missing:
        raise MapError(f"{len(missing)} map images not found in {image_dir}, e.g. {missing[:3]}")
    if len(names) < 2:
        raise MapError(f"a sparse map needs at least 2 images, got {len(names)}")
    cache = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    path = cache / "sparse_maps" / f"{_sparse_cache_key(image_dir, names, cameras, poses, options, matcher)}.npz"
    if path.exists():
        smap = SceneMap.load(path)
        smap.image_dir = image_dir
        return smap
    feats = sparse_features(matcher, image_dir, names, progress)
    verbose_level = pycolmap.logging.minloglevel if hasattr(pycolmap, "logging") else None
    if verbose_level is not None:
        pycolmap.logging.minloglevel = 2
    work = Path(tempfile.mkdtemp(prefix="sparse_map_"))
    try:
        db_path = work / "database.db"
        db_images = import_sparse(db_path, work, image_dir, feats, _pose_pairs(names, poses, options), matcher,
                                  "PINHOLE", single_camera=False, progress=progress)
        set_known_cameras(db_path, names, cameras, db_images)
        rec = triangulate_known(db_path, image_dir, names, cameras, poses, db_images, work)
    finally:
        shutil.rmtree(work, ignore_errors=True)
        if verbose_level is not None:
            pycolmap.logging.minloglevel = verbose_level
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
