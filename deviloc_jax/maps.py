"""Scene maps: reference images, their cameras and poses, and a sparse 3D point cloud
with per-image 2D observations.

Read from a COLMAP model (bin or txt, `SceneMap.from_colmap`: numpy on the files' layout, the
conversion cached by the files' content in cache_dir/maps), saved and loaded as one .npz
(`save`, `load`, `deviloc-jax convert-map`), or built from images with known poses by
`sfm.build_sift_map`.

Pixel conventions (`pixels`): the map stores observations in the MATCHER convention
(`from_colmap` of a COLMAP model's), so they compare directly with matcher keypoints;
`Camera.K_center()` is the intrinsic matrix in that convention.
"""
from __future__ import annotations

import functools
import hashlib
import json
import os
import struct
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, NamedTuple

import numpy as np

from .cameras import Camera, camera_center
from .errors import MapError
from .atomic import atomic_savez
from .pixels import from_colmap, to_colmap

class ObservedPoints(NamedTuple):
    """The 3D points one reference view sees, padded to a static count (a pytree).

    xy: [P, 2] float32 observation in the reference image (matcher convention).
    xyz: [P, 3] float32 world point.
    point_id: [P] int32 index into SceneMap.points3d (-1 on padding).
    valid: [P] bool, False on padding (padding rows are zero).
    """

    xy: np.ndarray
    xyz: np.ndarray
    point_id: np.ndarray
    valid: np.ndarray


class Tracks(NamedTuple):
    """The observations of every 3D point of a SceneMap, grouped by point: those of point p are
    rows start[p]:start[p + 1] of image ([K] int, index into SceneMap.names) and xy ([K, 2]
    float64, matcher convention)."""

    start: np.ndarray
    image: np.ndarray
    xy: np.ndarray


@dataclass
class SceneMap:
    """Reference images with cameras, world-to-camera poses and observed 3D points.

    names: reference image names (paths relative to image_dir).
    cameras: name -> Camera (COLMAP convention).
    poses: name -> [4,4] float64 world-to-camera.
    points3d: [P,3] float64 world points.
    obs_xy: name -> [n,2] float64 observations, matcher convention (`pixels`).
    obs_ids: name -> [n] int64 indices into points3d, aligned with obs_xy.
    image_dir: where the reference images are.
    """

    names: list[str]
    cameras: dict[str, Camera]
    poses: dict[str, np.ndarray]
    points3d: np.ndarray
    obs_xy: dict[str, np.ndarray]
    obs_ids: dict[str, np.ndarray]
    image_dir: Path
    _tracks: "Tracks | None" = field(default=None, repr=False)

    def __post_init__(self):
        missing = [n for n in self.names if n not in self.cameras or n not in self.poses]
        if missing:
            raise MapError(f"{len(missing)} map images lack a camera or pose, e.g. {missing[:3]}")

    # ---------------------------------------------------------------- readers
    @classmethod
    def from_colmap(cls, model_dir: str | os.PathLike, image_dir: str | os.PathLike,
                    names: Iterable[str] | None = None, cache_dir: str | os.PathLike | None = None) -> "SceneMap":
        """Reads the COLMAP model in model_dir (cameras, images, points3D: all .bin, else all .txt, as
        pycolmap chooses) with numpy on the files' layout: the map `from_reconstruction` makes of
        pycolmap's reading, to the bit, in a fraction of its time and memory.

        image_dir: where the images are (image names are COLMAP's, relative to it).
        names: keep only these registered images (sorted), e.g. the references of a run's pairs;
          points3d stays the whole model's, so obs_ids index the same array whichever images are
          kept (`subset` drops the points no kept image observes).
        cache_dir: keep the converted model in `map_cache_path` (cache_dir/maps/<key>.npz, keyed by
          the model files' bytes) and read it from there while they are unchanged; None: convert.
        Returns the SceneMap; MapError for a missing, truncated or inconsistent model.
        """
        files = colmap_model_files(model_dir)
        if cache_dir is None:
            smap = _read_colmap(Path(model_dir), files)
        else:
            path = map_cache_path(files, cache_dir)
            if path.is_file():
                smap = cls.load(path)
            else:
                smap = _read_colmap(Path(model_dir), files)
                smap.save(path)
        smap.image_dir = Path(image_dir)
        return smap if names is None else smap.with_images(names)

    @classmethod
    def from_reconstruction(cls, rec, image_dir, names: Iterable[str] | None = None) -> "SceneMap":
        """SceneMap of a pycolmap.Reconstruction: its registered images and the points they observe
        (by point id); names: keep only these images, as `from_colmap` does. One observation at a
        time: for reconstructions built in memory (a model on disk reads faster with `from_colmap`)."""
        by_name = {img.name: img for img in rec.images.values() if img.has_pose}
        every = sorted(by_name)
        pid_list = sorted(rec.points3D.keys())
        pid_to_idx = {pid: i for i, pid in enumerate(pid_list)}
        points3d = np.array([rec.points3D[p].xyz for p in pid_list], np.float64).reshape(-1, 3)
        cameras, poses, obs_xy, obs_ids = {}, {}, {}, {}
        for n in every:
            img = by_name[n]
            cameras[n] = Camera.from_pycolmap(rec.cameras[img.camera_id])
            T = np.eye(4)
            T[:3] = img.cam_from_world().matrix()
            poses[n] = T
            pts = [(p.xy, pid_to_idx[p.point3D_id]) for p in img.points2D if p.has_point3D()]
            obs_xy[n] = from_colmap(np.array([p[0] for p in pts], np.float64).reshape(-1, 2))
            obs_ids[n] = np.array([p[1] for p in pts], np.int64)
        smap = cls(every, cameras, poses, points3d, obs_xy, obs_ids, Path(image_dir)).subset(every)
        return smap if names is None else smap.with_images(names)

    def with_images(self, names: Iterable[str]) -> "SceneMap":
        """The map of these images (sorted) with every point kept, or MapError naming the images
        the model has not registered."""
        keep = sorted(set(names))
        unknown = [n for n in keep if n not in self.cameras]
        if unknown:
            raise MapError(f"{len(unknown)} images are not registered in the model, e.g. {unknown[:3]}")
        return self.subset(keep, keep_points=True)

    # -------------------------------------------------------------- accessors
    def subset(self, names: Iterable[str], keep_points: bool = False) -> "SceneMap":
        """The map restricted to `names`; points no kept image observes are dropped (keep_points:
        points3d and obs_ids stay as they are)."""
        names = list(names)
        unknown = [n for n in names if n not in self.cameras]
        if unknown:
            raise MapError(f"{len(unknown)} names are not in the map, e.g. {unknown[:3]}")
        if keep_points:
            return SceneMap(names, {n: self.cameras[n] for n in names}, {n: self.poses[n] for n in names},
                            self.points3d, {n: self.obs_xy[n] for n in names}, {n: self.obs_ids[n] for n in names},
                            self.image_dir)
        used = np.unique(np.concatenate([self.obs_ids[n] for n in names] + [np.zeros(0, np.int64)]))
        remap = -np.ones(len(self.points3d), np.int64)
        remap[used] = np.arange(len(used))
        return SceneMap(names, {n: self.cameras[n] for n in names}, {n: self.poses[n] for n in names},
                        self.points3d[used], {n: self.obs_xy[n] for n in names},
                        {n: remap[self.obs_ids[n]] for n in names}, self.image_dir)

    def thinned(self, fraction: float, seed: int = 0) -> "SceneMap":
        """The map with a random `fraction` of its 3D points kept (seeded): a dropped point loses
        every observation, as if SfM had never reconstructed it. Images and poses stay."""
        if not 0 < fraction <= 1:
            raise MapError(f"map fraction must be in (0, 1], got {fraction}")
        n = len(self.points3d)
        keep = np.zeros(n, bool)
        keep[np.random.default_rng(seed).choice(n, int(round(fraction * n)), replace=False)] = True
        remap = np.cumsum(keep) - 1
        obs = {m: keep[self.obs_ids[m]] for m in self.names}
        return SceneMap(list(self.names), dict(self.cameras), dict(self.poses), self.points3d[keep],
                        {m: self.obs_xy[m][obs[m]] for m in self.names},
                        {m: remap[self.obs_ids[m][obs[m]]] for m in self.names}, self.image_dir)

    def center(self, name: str) -> np.ndarray:
        """Camera centre [3] in world coordinates."""
        return camera_center(self.poses[name])

    def image_path(self, name: str) -> Path:
        return self.image_dir / name

    def observed(self, name: str, max_obs: int, min_obs: int = 0,
                 rng: np.random.Generator | None = None) -> ObservedPoints:
        """The points `name` observes, padded (or randomly subsampled) to max_obs.

        Subsampling uses `rng` (default seed 0, so runs are reproducible). Raises MapError if
        the view sees fewer than min_obs.
        """
        if name not in self.obs_ids:
            raise MapError(f"{name!r} is not a map image")
        ids, xy = self.obs_ids[name], self.obs_xy[name]
        if len(ids) < min_obs:
            raise MapError(f"reference {name!r} observes {len(ids)} points, fewer than {min_obs}")
        if len(ids) > max_obs:
            rng = np.random.default_rng(0) if rng is None else rng
            sel = np.sort(rng.choice(len(ids), max_obs, replace=False))
            ids, xy = ids[sel], xy[sel]
        n = len(ids)
        out_xy = np.zeros((max_obs, 2), np.float32)
        out_xyz = np.zeros((max_obs, 3), np.float32)
        out_id = -np.ones(max_obs, np.int32)
        out_xy[:n], out_xyz[:n], out_id[:n] = xy, self.points3d[ids], ids
        valid = np.zeros(max_obs, bool)
        valid[:n] = True
        return ObservedPoints(out_xy, out_xyz, out_id, valid)

    def tracks(self) -> "Tracks":
        """Every 3D point's observations (built once): see `Tracks`."""
        if self._tracks is None:
            ids = np.concatenate([self.obs_ids[n] for n in self.names] + [np.zeros(0, np.int64)])
            image = np.concatenate([np.full(len(self.obs_ids[n]), i, np.int64) for i, n in enumerate(self.names)]
                                   + [np.zeros(0, np.int64)])
            xy = np.concatenate([np.reshape(self.obs_xy[n], (-1, 2)) for n in self.names] + [np.zeros((0, 2))])
            order = np.argsort(ids, kind="stable")
            start = np.searchsorted(ids[order], np.arange(len(self.points3d) + 1))
            self._tracks = Tracks(start, image[order], np.asarray(xy[order], np.float64))
        return self._tracks

    def covisibility_clusters(self, names: list[str]) -> list[list[str]]:
        """Groups `names` into connected components of the covisibility graph (images sharing
        a 3D point), largest first; order within a cluster follows `names`."""
        tr = self.tracks()
        index = {n: i for i, n in enumerate(self.names)}
        wanted = {index[n] for n in names}
        seen: set[int] = set()
        clusters = []
        for n in names:
            start = index[n]
            if start in seen:
                continue
            comp, stack = set(), [start]
            while stack:
                i = stack.pop()
                if i in seen:
                    continue
                seen.add(i)
                comp.add(i)
                nbrs = set(np.concatenate([tr.image[tr.start[p]:tr.start[p + 1]] for p in self.obs_ids[self.names[i]]]
                                          + [np.zeros(0, np.int64)]).tolist())
                stack.extend((nbrs & wanted) - seen)
            clusters.append([m for m in names if index[m] in comp])
        return sorted(clusters, key=len, reverse=True)

    # ------------------------------------------------------------ persistence
    def save(self, path: str | os.PathLike) -> None:
        """Writes the map as one npz (atomically): every image's observations in one array
        (obs_xy [K, 2], obs_ids [K], image i's rows obs_start[i]:obs_start[i + 1]), poses [N, 4, 4],
        so that a map of millions of observations loads in a few reads."""
        meta = {"names": self.names, "image_dir": str(self.image_dir),
                "cameras": {n: [c.model, c.width, c.height, list(c.params)] for n, c in self.cameras.items()}}
        counts = [len(self.obs_ids[n]) for n in self.names]
        atomic_savez(Path(path), meta=np.array(json.dumps(meta)), points3d=self.points3d,
                     poses=np.stack([self.poses[n] for n in self.names] + [np.eye(4)])[:-1],
                     obs_start=np.concatenate([[0], np.cumsum(counts, dtype=np.int64)]),
                     obs_xy=np.concatenate([np.reshape(self.obs_xy[n], (-1, 2)) for n in self.names] + [np.zeros((0, 2))]),
                     obs_ids=np.concatenate([self.obs_ids[n] for n in self.names] + [np.zeros(0, np.int64)]))

    @classmethod
    def load(cls, path: str | os.PathLike) -> "SceneMap":
        """The map `save` wrote (or an older one, with per-image arrays pose_i, xy_i, ids_i)."""
        with np.load(path) as f:
            meta = json.loads(str(f["meta"]))
            names = meta["names"]
            cams = {n: Camera(m, w, h, tuple(p)) for n, (m, w, h, p) in meta["cameras"].items()}
            if "obs_start" not in f:
                return cls(names, cams, {n: f[f"pose_{i}"] for i, n in enumerate(names)}, f["points3d"],
                           {n: f[f"xy_{i}"] for i, n in enumerate(names)},
                           {n: f[f"ids_{i}"] for i, n in enumerate(names)}, Path(meta["image_dir"]))
            poses, start, xy, ids = f["poses"], f["obs_start"], f["obs_xy"], f["obs_ids"]
            return cls(names, cams, {n: poses[i] for i, n in enumerate(names)}, f["points3d"],
                       {n: xy[start[i]:start[i + 1]] for i, n in enumerate(names)},
                       {n: ids[start[i]:start[i + 1]] for i, n in enumerate(names)}, Path(meta["image_dir"]))

    def to_reconstruction(self):
        """The map as a pycolmap.Reconstruction (cameras, registered images with their
        observations, points with tracks), image ids 1..n in name order."""
        import pycolmap

        rec = pycolmap.Reconstruction()
        tracks: list[list[tuple[int, int]]] = [[] for _ in range(len(self.points3d))]
        for i, n in enumerate(self.names, start=1):
            cam = self.cameras[n].to_pycolmap()
            cam.camera_id = i
            rec.add_camera_with_trivial_rig(cam)
            xy = to_colmap(np.asarray(self.obs_xy[n], np.float64))
            img = pycolmap.Image(name=n, camera_id=i, image_id=i,
                                 points2D=pycolmap.Point2DList([pycolmap.Point2D(p) for p in xy]))
            T = self.poses[n]
            rec.add_image_with_trivial_frame(img, pycolmap.Rigid3d(pycolmap.Rotation3d(T[:3, :3]), T[:3, 3]))
            for k, p in enumerate(self.obs_ids[n]):
                tracks[p].append((i, k))
        for xyz, tr in zip(self.points3d, tracks):
            track = pycolmap.Track()
            for i, k in tr:
                track.add_element(i, k)
            rec.add_point3D(np.asarray(xyz, np.float64), track, np.full(3, 128, np.uint8))
        return rec

    def to_colmap(self, out_dir: str | os.PathLike) -> None:
        """Writes the map as a COLMAP text model (cameras, images with observations, points)."""
        Path(out_dir).mkdir(parents=True, exist_ok=True)
        self.to_reconstruction().write_text(str(out_dir))


# ------------------------------------------------------------------ COLMAP models, read with numpy
MAP_CACHE_VERSION = 1
"""Part of every converted-map cache key (`map_cache_path`): bump it when `from_colmap`'s output or
`SceneMap.save`'s layout changes, so that no older conversion is read back."""

_MODEL_FILES = ("cameras", "images", "points3D")
# images.bin's per-observation record: x, y (COLMAP pixels), point3D_id (uint64 max, i.e. -1: none)
_POINT2D = np.dtype([("xy", "<f8", (2,)), ("id", "<i8")])
_IMAGE_HEAD = struct.Struct("<I7dI")      # image_id, qw qx qy qz, tx ty tz, camera_id; then the name, NUL
_CAMERA_HEAD = struct.Struct("<IiQQ")     # camera_id, model_id, width, height; then the parameters
_POINT_HEAD = 51                          # point3D_id, xyz, rgb, error, track length; then the track
_U64 = struct.Struct("<Q")


class _ColmapImage(NamedTuple):
    """One image of images.bin/.txt: camera_id, qvec [4] (w, x, y, z), tvec [3], and its 2D points:
    xy [n, 2] float64 (COLMAP pixels) and point_ids [n] int64 (-1: no 3D point)."""

    camera_id: int
    qvec: tuple
    tvec: tuple
    xy: np.ndarray
    point_ids: np.ndarray


def colmap_model_files(model_dir: str | os.PathLike) -> dict[str, Path]:
    """The files of the COLMAP model in model_dir, {"cameras", "images", "points3D"} -> path: all
    .bin if all three are there, else all .txt (pycolmap's choice); MapError naming what is missing."""
    model_dir = Path(model_dir)
    for ext in (".bin", ".txt"):
        files = {k: model_dir / f"{k}{ext}" for k in _MODEL_FILES}
        if all(f.is_file() for f in files.values()):
            return files
    if not any((model_dir / f"images{ext}").exists() for ext in (".bin", ".txt")):
        raise MapError(f"no COLMAP model (images.bin or images.txt) in {model_dir}")
    ext = ".bin" if (model_dir / "images.bin").exists() else ".txt"
    missing = [f"{k}{ext}" for k in _MODEL_FILES if not (model_dir / f"{k}{ext}").is_file()]
    raise MapError(f"the COLMAP model in {model_dir} lacks {', '.join(missing)} (a model is cameras, images "
                   "and points3D, all .bin or all .txt)")


def map_cache_path(files: dict[str, Path], cache_dir: str | os.PathLike) -> Path:
    """cache_dir/maps/<key>.npz, key: SHA-256 of MAP_CACHE_VERSION and each model file's name and
    bytes (`colmap_model_files`), so that any change to the model, or to the conversion, misses."""
    h = hashlib.sha256(f"deviloc-jax map v{MAP_CACHE_VERSION}\n".encode())
    for k in _MODEL_FILES:
        h.update(f"{files[k].name} {files[k].stat().st_size}\n".encode())
        with open(files[k], "rb") as f:
            h.update(hashlib.file_digest(f, "sha256").digest())
    return Path(cache_dir) / "maps" / f"{h.hexdigest()[:32]}.npz"


def _read_colmap(model_dir: Path, files: dict[str, Path]) -> SceneMap:
    """Every registered image of the model (images.* lists only those) and the points they observe."""
    binary = files["images"].suffix == ".bin"
    try:
        if binary:
            point_ids, xyz, n_track = _points_bin(files["points3D"].read_bytes())
            cams = _cameras_bin(files["cameras"].read_bytes())
            images = _images_bin(files["images"].read_bytes())
        else:
            point_ids, xyz, n_track = _points_txt(files["points3D"].read_text())
            cams = _cameras_txt(files["cameras"].read_text())
            images = _images_txt(files["images"].read_text())
    except (ValueError, IndexError, struct.error, UnicodeDecodeError, DeprecationWarning) as e:
        raise MapError(f"cannot read the COLMAP model in {model_dir} (a truncated or malformed file?): "
                       f"{str(e).strip()}") from None
    return _assemble(model_dir, cams, images, point_ids, xyz, n_track)


def _assemble(model_dir: Path, cams: dict, images: dict[str, _ColmapImage], point_ids: np.ndarray,
              xyz: np.ndarray, n_track: int) -> SceneMap:
    """The SceneMap of parsed model files: images sorted by name, observations in file order
    (matcher convention), points sorted by id, those no image observes dropped.

    cams: camera_id -> (model, width, height, params). images: name -> _ColmapImage.
    point_ids [P] int64, xyz [P, 3] float64: points3D's records; n_track: their track elements in all.
    """
    import pycolmap

    names = sorted(images)
    valid = [images[n].point_ids != -1 for n in names]
    counts = np.array([m.sum() for m in valid], np.int64)
    if counts.sum() != n_track:
        raise MapError(f"the COLMAP model in {model_dir} is inconsistent (a truncated or mismatched file?): its "
                       f"images observe {counts.sum()} 3D points, its points3D tracks hold {n_track}")
    start = np.concatenate([[0], np.cumsum(counts)])
    obs_xy = np.empty((start[-1], 2))
    file_ids = np.empty(start[-1], np.int64)
    for i, n in enumerate(names):
        obs_xy[start[i]:start[i + 1]] = from_colmap(images[n].xy[valid[i]])
        file_ids[start[i]:start[i + 1]] = images[n].point_ids[valid[i]]
    order = np.argsort(point_ids, kind="stable")
    sorted_ids = point_ids[order]
    if np.any(sorted_ids[1:] == sorted_ids[:-1]):
        raise MapError(f"the COLMAP model in {model_dir} lists a 3D point twice in points3D")
    pos = _positions(sorted_ids, file_ids)
    bad = np.flatnonzero(pos < 0)
    if len(bad):
        image = names[int(np.searchsorted(start, bad[0], side="right")) - 1]
        raise MapError(f"the COLMAP model in {model_dir} is inconsistent: {image} observes 3D point "
                       f"{file_ids[bad[0]]}, which points3D lacks")
    del file_ids
    used = np.zeros(len(sorted_ids), bool)
    used[pos] = True
    obs_ids = (np.cumsum(used) - 1)[pos]
    cameras, poses = {}, {}
    by_id = {}
    for n in names:
        im = images[n]
        if im.camera_id not in cams:
            raise MapError(f"the COLMAP model in {model_dir} is inconsistent: {n}'s camera {im.camera_id} is not "
                           "in its cameras file")
        if im.camera_id not in by_id:
            by_id[im.camera_id] = Camera(*cams[im.camera_id])
        cameras[n] = by_id[im.camera_id]
        T = np.eye(4)     # pycolmap's own matrix of the quaternion as read (not normalised), to the bit
        qw, qx, qy, qz = im.qvec
        T[:3] = pycolmap.Rigid3d(pycolmap.Rotation3d(np.array([qx, qy, qz, qw])), np.array(im.tvec)).matrix()
        poses[n] = T
    return SceneMap(names, cameras, poses, xyz[order][used],
                    {n: obs_xy[start[i]:start[i + 1]] for i, n in enumerate(names)},
                    {n: obs_ids[start[i]:start[i + 1]] for i, n in enumerate(names)}, model_dir)


def _positions(sorted_ids: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """The index of each of ids [K] in sorted_ids [P] (ascending, unique), -1 where it is absent.
    Ids up to a few times P (COLMAP's usual numbering) go through a lookup table, 10x faster than
    searchsorted's binary search over millions of unsorted ids."""
    if len(sorted_ids) == 0 or len(ids) == 0:
        return np.full(len(ids), -1, np.int64)
    lo, hi = int(sorted_ids[0]), int(sorted_ids[-1])
    if lo >= 0 and hi < 8 * len(sorted_ids) + (1 << 20):
        table = np.full(hi + 1, -1, np.int32)             # P < 2^31 points
        table[sorted_ids] = np.arange(len(sorted_ids))
        inside = (ids >= 0) & (ids <= hi)
        return np.where(inside, table[np.where(inside, ids, 0)], -1).astype(np.int64)
    pos = np.minimum(np.searchsorted(sorted_ids, ids), len(sorted_ids) - 1)
    return np.where(sorted_ids[pos] == ids, pos, -1)


@functools.cache
def _colmap_camera_model(model_id: int) -> tuple[str, int]:
    """COLMAP's camera model `model_id` (cameras.bin) -> (name, number of parameters)."""
    import pycolmap

    known = {int(m.value): m.name for m in pycolmap.CameraModelId.__members__.values() if int(m.value) >= 0}
    if model_id not in known:
        raise ValueError(f"cameras.bin: unknown camera model id {model_id}")
    return known[model_id], len(pycolmap.Camera.create_from_model_id(0, model_id, 1.0, 1, 1).params)


def _cameras_bin(buf: bytes) -> dict:
    """cameras.bin -> camera_id -> (model, width, height, params)."""
    (n,), off, cams = _U64.unpack_from(buf, 0), 8, {}
    for _ in range(n):
        cid, model_id, w, h = _CAMERA_HEAD.unpack_from(buf, off)
        model, n_params = _colmap_camera_model(model_id)
        params = struct.unpack_from(f"<{n_params}d", buf, off + _CAMERA_HEAD.size)
        cams[cid] = (model, int(w), int(h), params)
        off += _CAMERA_HEAD.size + 8 * n_params
    _check_end(buf, off, "cameras.bin")
    return cams


def _images_bin(buf: bytes) -> dict[str, _ColmapImage]:
    """images.bin -> name -> _ColmapImage (its 2D points are views of buf)."""
    (n,), off, images = _U64.unpack_from(buf, 0), 8, {}
    for _ in range(n):
        head = _IMAGE_HEAD.unpack_from(buf, off)
        end = buf.index(b"\0", off + _IMAGE_HEAD.size)
        name = buf[off + _IMAGE_HEAD.size:end].decode()
        (k,) = _U64.unpack_from(buf, end + 1)
        pts = np.frombuffer(buf, _POINT2D, count=k, offset=end + 9)
        _add_image(images, name, _ColmapImage(head[8], head[1:5], head[5:8], pts["xy"], pts["id"]), "images.bin")
        off = end + 9 + k * _POINT2D.itemsize
    _check_end(buf, off, "images.bin")
    return images


def _points_bin(buf: bytes) -> tuple[np.ndarray, np.ndarray, int]:
    """points3D.bin -> (point_ids [P] int64, xyz [P, 3] float64, track elements in all). The records
    have variable lengths (their tracks): one pass finds where each starts, numpy gathers the rest."""
    (n,) = _U64.unpack_from(buf, 0)
    starts, off, unpack = [0] * n, 8, _U64.unpack_from
    for k in range(n):
        starts[k] = off
        off += _POINT_HEAD + 8 * unpack(buf, off + 43)[0]
    _check_end(buf, off, "points3D.bin")
    starts = np.array(starts, np.int64)
    raw, head = np.frombuffer(buf, np.uint8), np.empty((n, 32), np.uint8)
    for a in range(0, n, 1 << 18):        # id and xyz of each record, in slices of bounded memory
        head[a:a + (1 << 18)] = raw[starts[a:a + (1 << 18), None] + np.arange(32)]
    rec = head.view(np.dtype([("id", "<i8"), ("xyz", "<f8", (3,))])).reshape(n)
    return rec["id"].copy(), rec["xyz"].copy(), (off - 8 - _POINT_HEAD * n) // 8


def _check_end(buf: bytes, off: int, what: str) -> None:
    if off != len(buf):
        raise ValueError(f"{what}: {len(buf) - off} bytes {'missing' if off > len(buf) else 'left over'} after "
                         "the records its count announces")


def _add_image(images: dict, name: str, image: _ColmapImage, what: str) -> None:
    if name in images:
        raise ValueError(f"{what}: image {name!r} is listed twice")
    images[name] = image


def _data_lines(text: str) -> Iterable[tuple[int, str]]:
    """(index, stripped line) of the lines that hold data: neither empty nor a # comment."""
    for i, line in enumerate(text.splitlines()):
        line = line.strip()
        if line and line[0] != "#":
            yield i, line


def _cameras_txt(text: str) -> dict:
    """cameras.txt (`CAMERA_ID MODEL WIDTH HEIGHT PARAMS...`) -> camera_id -> (model, width, height, params)."""
    cams = {}
    for i, line in _data_lines(text):
        t = line.split()
        if len(t) < 5:
            raise ValueError(f"cameras.txt:{i + 1}: expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS..., got {line!r}")
        cams[int(t[0])] = (t[1], int(t[2]), int(t[3]), tuple(float(p) for p in t[4:]))
    return cams


def _images_txt(text: str) -> dict[str, _ColmapImage]:
    """images.txt -> name -> _ColmapImage. Each image is a line `IMAGE_ID QW QX QY QZ TX TY TZ
    CAMERA_ID NAME` and the next line, its `X Y POINT3D_ID` triples (empty when it has none); the
    name ends at the first space, as COLMAP reads it."""
    lines, images, taken = text.splitlines(), {}, set()
    for i, line in _data_lines(text):
        if i in taken:
            continue
        t = line.split()
        if len(t) < 10 or i + 1 >= len(lines):
            raise ValueError(f"images.txt:{i + 1}: expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME and a "
                             f"line of points, got {line!r}")
        taken.add(i + 1)
        with warnings.catch_warnings():
            warnings.simplefilter("error")         # numpy < 2.3 only warns (and stops) at a token that is no number
            v = np.fromstring(lines[i + 1], sep=" ")
        if len(v) % 3:
            raise ValueError(f"images.txt:{i + 2}: {len(v)} numbers, not X Y POINT3D_ID triples")
        q = tuple(float(x) for x in t[1:8])
        _add_image(images, t[9], _ColmapImage(int(t[8]), q[:4], q[4:], v.reshape(-1, 3)[:, :2],
                                              v[2::3].astype(np.int64)), "images.txt")
    return images


def _points_txt(text: str) -> tuple[np.ndarray, np.ndarray, int]:
    """points3D.txt (`POINT3D_ID X Y Z R G B ERROR (IMAGE_ID POINT2D_IDX)...`) -> as `_points_bin`."""
    ids, xyz, n_track = [], [], 0
    for i, line in _data_lines(text):
        t = line.split()
        if len(t) < 8 or len(t) % 2:
            raise ValueError(f"points3D.txt:{i + 1}: expected POINT3D_ID X Y Z R G B ERROR and (IMAGE_ID "
                             f"POINT2D_IDX) pairs, got {len(t)} fields")
        ids.append(int(t[0]))
        xyz.append((float(t[1]), float(t[2]), float(t[3])))
        n_track += (len(t) - 8) // 2
    return np.array(ids, np.int64), np.array(xyz, np.float64).reshape(-1, 3), n_track
