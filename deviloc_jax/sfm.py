"""Maps with pycolmap: SIFT features, matching with geometric verification, then either
triangulation with known poses and intrinsics held fixed (`build_sift_map`, cached on disk,
keyed by the images, cameras, poses and options) or incremental structure-from-motion from
unposed photos (`build_sfm_map`, SIFT or XFeat + LighterGlue features). The XFeat + LighterGlue
twin of `build_sift_map` is `sparse.build_sparse_map`.

    smap = build_sift_map(image_dir, names, cameras, poses, SiftMapOptions(), cache_dir)
    rec, summary = build_sfm_map(image_dir, names, SfmOptions(), out_dir)   # unposed photos
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .cameras import Camera
from .errors import MapError
from .paths import default_cache_dir
from .maps import SceneMap
from .pixels import to_colmap


@dataclass(frozen=True)
class SiftMapOptions:
    """Options of `build_sift_map` (all of them key the cache)."""

    max_image_size: int = 3200       # SIFT on images downscaled to this longest side (-1: full)
    max_num_features: int = 8192
    min_track_length: int = 2        # points seen by fewer images are dropped
    num_threads: int = -1
    pairs_per_image: int | None = None  # match each image with its k pose-nearest only (None: all pairs)


def _cache_key(image_dir: Path, names, cameras, poses, options: SiftMapOptions) -> str:
    h = hashlib.sha256()
    # unset options are left out, so adding one keeps the keys of existing caches
    h.update(json.dumps({k: v for k, v in options.__dict__.items() if v is not None}, sort_keys=True).encode())
    for n in names:
        st = (image_dir / n).stat()
        h.update(f"{n}|{st.st_size}|{cameras[n].to_line(n)}|".encode())
        h.update(np.round(np.asarray(poses[n], np.float64), 9).tobytes())
    return h.hexdigest()[:20]


@contextmanager
def pycolmap_log(verbose: bool):
    """pycolmap's log (glog, on stderr: ~130 lines a map) only when verbose; otherwise silent, even
    its error lines (the MapErrors raised here say what went wrong)."""
    import pycolmap

    level = pycolmap.logging.minloglevel
    if not verbose:
        pycolmap.logging.minloglevel = pycolmap.logging.FATAL
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = level


def _extract(db_path: Path, image_dir: Path, names: list[str], max_image_size: int, max_num_features: int,
             num_threads: int, camera_model: str, single_camera: bool) -> dict:
    """SIFT features of `names` into a new database; returns {name: database image}."""
    import pycolmap

    ext = pycolmap.FeatureExtractionOptions()
    ext.max_image_size = max_image_size
    ext.num_threads = num_threads
    ext.sift.max_num_features = max_num_features
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = camera_model
    mode = pycolmap.CameraMode.SINGLE if single_camera else pycolmap.CameraMode.PER_IMAGE
    pycolmap.extract_features(db_path, image_dir, image_names=list(names), camera_mode=mode, reader_options=reader,
                              extraction_options=ext, device=pycolmap.Device.cpu)
    with pycolmap.Database.open(db_path) as db:
        db_images = {img.name: img for img in db.read_all_images()}
    lost = [n for n in names if n not in db_images]
    if lost:
        raise MapError(f"pycolmap extracted no features from {lost[:3]} in {image_dir}")
    return db_images


def _match(db_path: Path, work: Path, num_threads: int, pairs: dict[str, list[str]] | None) -> None:
    """Matches with geometric verification: every pair, or the given pairs."""
    import pycolmap

    match_opts = pycolmap.FeatureMatchingOptions()
    match_opts.num_threads = num_threads
    if pairs is None:
        pycolmap.match_exhaustive(db_path, matching_options=match_opts, device=pycolmap.Device.cpu)
        return
    from .retrieval import write_pairs

    write_pairs(work / "pairs.txt", pairs)
    pairing = pycolmap.ImportedPairingOptions()
    pairing.match_list_path = str(work / "pairs.txt")
    pycolmap.match_image_pairs(db_path, matching_options=match_opts, pairing_options=pairing,
                               device=pycolmap.Device.cpu)


def set_known_cameras(db_path: Path, names: list[str], cameras: dict[str, Camera], db_images: dict) -> None:
    """The known intrinsics into the database, for the cameras of `names`."""
    import pycolmap

    with pycolmap.Database.open(db_path) as db:
        for n in names:
            cam = cameras[n].to_pycolmap()
            cam.camera_id = db_images[n].camera_id
            cam.has_prior_focal_length = True
            db.update_camera(cam)


def triangulate_known(db_path: Path, image_dir: Path, names: list[str], cameras: dict[str, Camera],
                       poses: dict[str, np.ndarray], db_images: dict, work: Path):
    """`pycolmap.triangulate_points` of the database's verified matches with the known cameras and
    world-to-camera poses held fixed (under the database's ids). Returns the pycolmap.Reconstruction."""
    import pycolmap

    rec = pycolmap.Reconstruction()
    for n in names:
        img = db_images[n]
        cam = cameras[n].to_pycolmap()
        cam.camera_id = img.camera_id
        rec.add_camera_with_trivial_rig(cam)
        T = poses[n]
        rec.add_image_with_trivial_frame(pycolmap.Image(name=n, camera_id=img.camera_id, image_id=img.image_id),
                                         pycolmap.Rigid3d(pycolmap.Rotation3d(T[:3, :3]), T[:3, 3]))
    out_dir = work / "triangulated"
    out_dir.mkdir()
    return pycolmap.triangulate_points(rec, db_path, image_dir, out_dir)


def cached_map(image_dir: Path, names: list[str], kind: str, cache_dir, folder: str, key):
    """The checks and the cache of a map built with known poses: raises MapError for missing
    images or fewer than 2; returns (cache path cache_dir/folder/<key()>.npz, the cached SceneMap
    or None). kind names the map in errors ("SIFT", "sparse")."""
    missing = [n for n in names if not (image_dir / n).is_file()]
    if missing:
        raise MapError(f"{len(missing)} map images not found in {image_dir}, e.g. {missing[:3]}")
    if len(names) < 2:
        raise MapError(f"a {kind} map needs at least 2 images, got {len(names)}")
    cache = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    path = cache / folder / f"{key()}.npz"
    if not path.exists():
        return path, None
    smap = SceneMap.load(path)
    smap.image_dir = image_dir
    return path, smap


def build_sift_map(image_dir: str | os.PathLike, names: list[str], cameras: dict[str, Camera],
                   poses: dict[str, np.ndarray], options: SiftMapOptions = SiftMapOptions(),
                   cache_dir: str | os.PathLike | None = None, verbose: bool = False) -> SceneMap:
    """A SIFT point cloud triangulated from known cameras and world-to-camera poses.

    image_dir: folder of the images (read only). names: image names relative to it.
    cameras: name -> Camera; poses: name -> [4,4] world-to-camera. Exhaustive matching
    with geometric verification (or of each image with its options.pairs_per_image
    pose-nearest), then `pycolmap.triangulate_points` with poses and
    intrinsics fixed. The result is cached in cache_dir/sift_maps/<key>.npz (key: image
    names and sizes, cameras, poses, options) and loaded from there on later calls.
    verbose: pycolmap's log on stderr (`pycolmap_log`).
    """
    image_dir = Path(image_dir)
    path, smap = cached_map(image_dir, names, "SIFT", cache_dir, "sift_maps",
                            lambda: _cache_key(image_dir, names, cameras, poses, options))
    if smap is not None:
        return smap

    from .images import read_rgb

    for n in names:        # a broken image fails here by name, not deep inside pycolmap
        read_rgb(image_dir / n)
    work = Path(tempfile.mkdtemp(prefix="sift_map_"))
    try:
        with pycolmap_log(verbose):
            db_path = work / "database.db"
            db_images = _extract(db_path, image_dir, names, options.max_image_size, options.max_num_features,
                                 options.num_threads, camera_model="PINHOLE", single_camera=False)
            set_known_cameras(db_path, names, cameras, db_images)
            pairs = None
            if options.pairs_per_image is not None and options.pairs_per_image < len(names) - 1:
                from .retrieval import pairs_from_poses

                sel = {n: poses[n] for n in names}
                pairs = pairs_from_poses(sel, sel, options.pairs_per_image, max_angle_deg=90.0)
            _match(db_path, work, options.num_threads, pairs)
            rec = triangulate_known(db_path, image_dir, names, cameras, poses, db_images, work)
            if options.min_track_length > 2:
                for pid in [p for p, pt in rec.points3D.items() if pt.track.length() < options.min_track_length]:
                    rec.delete_point3D(pid)
            smap = SceneMap.from_reconstruction(rec, image_dir, names)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    if len(smap.points3d) == 0:
        raise MapError(f"triangulation produced no 3D points from {len(names)} images in {image_dir}: "
                       "check the poses (world-to-camera) and intrinsics")
    smap.save(path)
    return smap


# pycolmap verifies a pair only with >= 15 inliers (TwoViewGeometryOptions.min_num_inliers)
MIN_KEYPOINTS = 15


def sparse_features(matcher, image_dir: Path, names: list[str], progress: bool = False, memo=None) -> dict:
    """XFeat sparse features of every image: name -> (keypoints [n, 2] float32 in original pixels
    (matcher convention), the matcher's features). memo: a `caches.LRU` keeping them between calls,
    keyed by the image's resolved path (as `localize.Localizer` keys its features). Raises MapError for
    an image with fewer than MIN_KEYPOINTS keypoints (no pair of it could be verified)."""
    from tqdm import tqdm

    from .caches import LRU
    from .images import read_rgb

    out, memo = {}, LRU(0) if memo is None else memo
    for n in tqdm(names, desc="features", disable=not progress, unit="image"):
        path = image_dir / n
        f = memo.get_or(str(path.resolve()), lambda path=path: matcher.extract(read_rgb(path)))
        kpts = np.asarray(f.original_keypoints())[np.asarray(f.valid)]
        if len(kpts) < MIN_KEYPOINTS:
            raise MapError(f"{path}: XFeat finds {len(kpts)} keypoints, fewer than the {MIN_KEYPOINTS} needed "
                           "to verify a pair (a blank, tiny or textureless image?)")
        out[n] = (kpts, f)
    return out


def import_sparse(db_path: Path, work: Path, image_dir: Path, feats: dict, pairs: list[tuple[str, str]], matcher,
                  camera_model: str, single_camera: bool, progress: bool = False, memo=None) -> dict:
    """A new database with the images, their keypoints (`sparse_features`) and the matcher's matches of
    `pairs`, geometrically verified by pycolmap (hloc's import). memo: a `caches.LRU` keeping each pair's
    matches between calls (keyed by the two images' paths). Returns {name: database image}."""
    import pycolmap
    from tqdm import tqdm

    from .caches import LRU
    from .retrieval import write_pairs

    names, memo = list(feats), LRU(0) if memo is None else memo
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = camera_model
    mode = pycolmap.CameraMode.SINGLE if single_camera else pycolmap.CameraMode.PER_IMAGE
    pycolmap.Database.open(db_path).close()          # creates it
    pycolmap.import_images(db_path, image_dir, camera_mode=mode, image_names=names, options=reader)
    with pycolmap.Database.open(db_path) as db:
        db_images = {img.name: img for img in db.read_all_images()}
        for n in names:
            db.write_keypoints(db_images[n].image_id, to_colmap(feats[n][0]).astype(np.float32))
        for a, b in tqdm(pairs, desc="matches", disable=not progress, unit="pair"):
            idx = memo.get_or((str(image_dir / a), str(image_dir / b)),
                              lambda a=a, b=b: np.asarray(matcher.match_indices(feats[a][1], feats[b][1])[0]))
            idx = idx[: len(feats[a][0])]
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


@dataclass(frozen=True)
class SfmOptions:
    """Options of `build_sfm_map`.

    features: "sift" (pycolmap's SIFT and matcher, at max_image_size / max_num_features) or
      "xfeat-lg" (XFeat sparse keypoints matched by LighterGlue, imported into the database;
      the matcher preset "xfeat-lg": 1024 px, 4096 keypoints).
    matching: "exhaustive", "retrieval" (each image with its `neighbours` most similar by the
      XFeat* global descriptor) or "auto" (exhaustive up to `exhaustive_max` images).
    camera_model: COLMAP model estimated per camera; single_camera: one camera for all images
      (photos from one device at one zoom).
    """

    features: str = "sift"
    matching: str = "auto"
    neighbours: int = 20
    exhaustive_max: int = 60
    camera_model: str = "SIMPLE_RADIAL"
    single_camera: bool = False
    max_image_size: int = 3200
    max_num_features: int = 8192
    num_threads: int = -1
    seed: int = 0


def _retrieval_pairs(image_dir: Path, names: list[str], k: int) -> dict[str, list[str]]:
    from .matchers import make_matcher
    from .retrieval import pairs_from_matcher

    paths = {n: image_dir / n for n in names}
    return pairs_from_matcher(make_matcher("xfeat", 768), paths, paths, k)


def _verified_pairs(db_path: Path) -> tuple[int, int]:
    """(the database's pairs verified with at least MIN_KEYPOINTS inlier matches, how many of them a
    homography relates: pycolmap's PLANAR, PANORAMIC or PLANAR_OR_PANORAMIC configurations, what a
    camera that only rotates gives every pair)."""
    import pycolmap

    kind = pycolmap.TwoViewGeometryConfiguration
    homography = {int(kind.PLANAR), int(kind.PANORAMIC), int(kind.PLANAR_OR_PANORAMIC)}
    with pycolmap.Database.open(db_path) as db:
        _, geometries = db.read_two_view_geometries()
    verified = [g for g in geometries if len(g.inlier_matches) >= MIN_KEYPOINTS]
    return len(verified), sum(int(g.config) in homography for g in verified)


def no_baseline(verified: int, homography: int) -> bool:
    """Whether every one of `verified` pairs (> 0) fits a homography (`_verified_pairs`): photos
    without baseline between them."""
    return verified > 0 and homography == verified


def build_sfm_map(image_dir: str | os.PathLike, names: list[str], out_dir: str | os.PathLike,
                  options: SfmOptions = SfmOptions(), progress: bool = True, verbose: bool = False):
    """Structure-from-motion of unposed photos with pycolmap (SIFT or XFeat + LighterGlue features and
    matches, geometric verification, incremental mapping); the largest model is written to out_dir
    (COLMAP binary) and returned. verbose: pycolmap's log on stderr (`pycolmap_log`).

    Returns (pycolmap.Reconstruction, summary dict: images, registered, points,
    mean_track_length, mean_reprojection_error_px, matching, features, models, verified_pairs,
    homography_pairs (`_verified_pairs`)). Raises MapError for too few images, images that share
    no verified matches, photos without baseline (every verified pair a homography, as when the
    camera only rotates) that give no model, or a mapping that registers nothing.
    """
    import pycolmap

    image_dir, out_dir = Path(image_dir), Path(out_dir)
    if len(names) < 3:
        raise MapError(f"structure-from-motion needs at least 3 images, got {len(names)} in {image_dir}")
    from .images import read_rgb

    for n in names:
        read_rgb(image_dir / n)
    matching = options.matching if options.matching != "auto" else \
        ("exhaustive" if len(names) <= options.exhaustive_max else "retrieval")
    if matching not in ("exhaustive", "retrieval"):
        raise MapError(f"matching must be auto, exhaustive or retrieval, got {options.matching!r}")
    if options.features not in ("sift", "xfeat-lg"):
        raise MapError(f"features must be sift or xfeat-lg, got {options.features!r}")
    steps = ["features", "matches", "mapping"]
    from tqdm import tqdm

    bar = tqdm(total=len(steps), desc="map", disable=not progress)
    work = Path(tempfile.mkdtemp(prefix="sfm_"))
    try:
        with pycolmap_log(verbose):
            db_path = work / "database.db"
            pairs = _retrieval_pairs(image_dir, names, options.neighbours) if matching == "retrieval" else None
            if options.features == "sift":
                _extract(db_path, image_dir, names, options.max_image_size, options.max_num_features,
                         options.num_threads, options.camera_model, options.single_camera)
                bar.update(1)
                _match(db_path, work, options.num_threads, pairs)
            else:
                from .matchers import make_matcher
                matcher = make_matcher("xfeat-lg")
                feats = sparse_features(matcher, image_dir, names)
                bar.update(1)
                pair_list = ([(a, b) for i, a in enumerate(names) for b in names[i + 1:]] if pairs is None else
                             sorted({tuple(sorted((a, b))) for a, refs in pairs.items() for b in refs}))
                import_sparse(db_path, work, image_dir, feats, pair_list, matcher, options.camera_model,
                              options.single_camera)
            verified, homography = _verified_pairs(db_path)
            if verified == 0:
                raise MapError(f"no two of the {len(names)} images in {image_dir} share enough verified matches: "
                               "the photos must overlap (the same surfaces seen from nearby viewpoints)")
            bar.update(1)
            opts = pycolmap.IncrementalPipelineOptions()
            opts.num_threads = options.num_threads
            opts.random_seed = options.seed
            models = pycolmap.incremental_mapping(db_path, image_dir, work / "sparse", opts)
            bar.update(1)
    finally:
        bar.close()
    try:
        if not models and no_baseline(verified, homography):
            raise MapError(f"structure-from-motion found no baseline in {image_dir}: every one of the {verified} "
                           "matched pairs of photos is related by a homography, as when the camera only rotates "
                           "between shots (or sees one plane): take the photos from different positions, a step "
                           "sideways between shots")
        if not models:
            raise MapError(f"structure-from-motion registered no images of {image_dir} ({len(names)} photos, "
                           f"{verified} pairs with verified matches, none a starting pair with enough matches and "
                           "triangulation angle): too little overlap, texture or baseline between the photos")
        rec = max(models.values(), key=lambda r: r.num_reg_images())
        out_dir.mkdir(parents=True, exist_ok=True)
        rec.write(str(out_dir))
    finally:
        shutil.rmtree(work, ignore_errors=True)
    summary = {"images": len(names), "registered": rec.num_reg_images(), "points": rec.num_points3D(),
               "mean_track_length": float(rec.compute_mean_track_length()),
               "mean_reprojection_error_px": float(rec.compute_mean_reprojection_error()), "matching": matching,
               "features": options.features, "models": len(models), "verified_pairs": verified,
               "homography_pairs": homography}
    return rec, summary
