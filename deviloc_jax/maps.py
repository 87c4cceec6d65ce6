"""Scene maps: reference images, their cameras and poses, and a sparse 3D point cloud
with per-image 2D observations.

Two sources:
  * a COLMAP model (bin or txt) read with `pycolmap.Reconstruction` (`SceneMap.from_colmap`);
  * images with known cameras and poses and no point cloud (`build_sift_map`): SIFT
    features, exhaustive matching and triangulation with the poses held fixed, all by
    pycolmap; the model is cached on disk (keyed by inputs and options) and reused.

Pixel conventions. `Camera` holds COLMAP parameters (pixel centre at +0.5). The map
stores observations in the MATCHER convention (integer = pixel centre), i.e. COLMAP
xy - 0.5, so they compare directly with matcher keypoints; `Camera.K_center()` is the
intrinsic matrix in that convention (principal point - 0.5). `pnp.py` converts back.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, NamedTuple

import numpy as np

from .errors import DevilocError
from .io import atomic_savez, default_cache_dir

# Parameter layouts of the COLMAP camera models this package reads (fx, fy, cx, cy indices).
_FOCAL_PP = {
    "SIMPLE_PINHOLE": ((0, 0), (1, 2)),
    "PINHOLE": ((0, 1), (2, 3)),
    "SIMPLE_RADIAL": ((0, 0), (1, 2)),
    "RADIAL": ((0, 0), (1, 2)),
    "OPENCV": ((0, 1), (2, 3)),
    "FULL_OPENCV": ((0, 1), (2, 3)),
    "SIMPLE_RADIAL_FISHEYE": ((0, 0), (1, 2)),
    "RADIAL_FISHEYE": ((0, 0), (1, 2)),
    "OPENCV_FISHEYE": ((0, 1), (2, 3)),
}
_N_PARAMS = {"SIMPLE_PINHOLE": 3, "PINHOLE": 4, "SIMPLE_RADIAL": 4, "RADIAL": 5, "OPENCV": 8,
             "FULL_OPENCV": 12, "SIMPLE_RADIAL_FISHEYE": 4, "RADIAL_FISHEYE": 5, "OPENCV_FISHEYE": 8}


class MapError(DevilocError, ValueError):
    """A map (or its inputs) is unusable: missing files, unknown names, bad cameras."""


@dataclass(frozen=True)
class Camera:
    """A COLMAP camera: model name, image size and parameters (COLMAP pixel convention)."""

    model: str
    width: int
    height: int
    params: tuple[float, ...]

    def __post_init__(self):
        if self.model not in _N_PARAMS:
            raise MapError(f"unsupported camera model {self.model!r}; known: {sorted(_N_PARAMS)}")
        if len(self.params) != _N_PARAMS[self.model]:
            raise MapError(f"camera model {self.model} takes {_N_PARAMS[self.model]} parameters, "
                           f"got {len(self.params)}: {self.params}")
        object.__setattr__(self, "params", tuple(float(p) for p in self.params))
        if not all(np.isfinite(self.params)):
            raise MapError(f"{self.model} camera has non-finite parameters {self.params}")
        (i_fx, i_fy), _ = _FOCAL_PP[self.model]
        if self.params[i_fx] <= 0 or self.params[i_fy] <= 0:
            raise MapError(f"{self.model} camera has a non-positive focal length: {self.params}")
        if int(self.width) < 1 or int(self.height) < 1:
            raise MapError(f"camera size must be positive, got {self.width}x{self.height}")

    @classmethod
    def from_line(cls, line: str) -> tuple[str, "Camera"]:
        """Parses `NAME MODEL W H p1 p2 ...` (hloc query lists, cameras.txt) -> (name, Camera)."""
        elems = line.split()
        if len(elems) < 5:
            raise MapError(f"camera line needs NAME MODEL WIDTH HEIGHT PARAMS..., got {line!r}")
        return elems[0], cls(elems[1], int(elems[2]), int(elems[3]), tuple(map(float, elems[4:])))

    @classmethod
    def pinhole(cls, K: np.ndarray, width: int, height: int) -> "Camera":
        """A PINHOLE camera from a 3x3 intrinsic matrix K (COLMAP convention)."""
        K = np.asarray(K, np.float64)
        return cls("PINHOLE", int(width), int(height), (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))

    @classmethod
    def from_pycolmap(cls, cam) -> "Camera":
        return cls(cam.model.name, int(cam.width), int(cam.height), tuple(np.asarray(cam.params).tolist()))

    def to_pycolmap(self):
        import pycolmap

        return pycolmap.Camera(model=self.model, width=self.width, height=self.height,
                               params=np.asarray(self.params, np.float64))

    def to_line(self, name: str) -> str:
        return " ".join([name, self.model, str(self.width), str(self.height)] + [repr(p) for p in self.params])

    def K(self) -> np.ndarray:
        """[3,3] intrinsic matrix in COLMAP's convention (distortion ignored)."""
        (i_fx, i_fy), (i_cx, i_cy) = _FOCAL_PP[self.model]
        p = self.params
        return np.array([[p[i_fx], 0, p[i_cx]], [0, p[i_fy], p[i_cy]], [0, 0, 1]], np.float64)

    def cam_from_img(self, xy) -> np.ndarray:
        """Pixels [n, 2] in the matcher convention (integer = pixel centre) -> normalised,
        undistorted camera coordinates [n, 2] (x / z, y / z), distortion removed by pycolmap."""
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        return np.asarray(self.to_pycolmap().cam_from_img(xy + 0.5), np.float64).reshape(-1, 2)

    def K_center(self) -> np.ndarray:
        """[3,3] intrinsics for pixel coordinates with integer = pixel centre (matcher convention)."""
        K = self.K()
        K[:2, 2] -= 0.5
        return K

    def scaled(self, sx: float, sy: float | None = None) -> "Camera":
        """The camera of the image resized by (sx, sy) (COLMAP rescaling: focal and principal point)."""
        sy = sx if sy is None else sy
        (i_fx, i_fy), (i_cx, i_cy) = _FOCAL_PP[self.model]
        p = list(self.params)
        if i_fx == i_fy:
            if abs(sx - sy) > 1e-6:
                raise MapError(f"{self.model} has one focal length: cannot scale by ({sx}, {sy})")
            p[i_fx] *= sx
        else:
            p[i_fx] *= sx
            p[i_fy] *= sy
        p[i_cx] *= sx
        p[i_cy] *= sy
        return Camera(self.model, round(self.width * sx), round(self.height * sy), tuple(p))


def check_pose(T, where: str) -> np.ndarray:
    """T as a [4,4] float64 world-to-camera pose, or MapError naming `where`: every entry finite,
    a rotation block orthonormal to 1e-3 with determinant +1, and a last row (0, 0, 0, 1)."""
    T = np.asarray(T, np.float64)
    if T.shape != (4, 4):
        raise MapError(f"{where}: a pose is 4x4, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise MapError(f"{where}: the pose has non-finite entries")
    R = T[:3, :3]
    if np.abs(R @ R.T - np.eye(3)).max() > 1e-3 or np.linalg.det(R) < 0:
        raise MapError(f"{where}: the rotation is not a rotation (R R^T - I up to "
                       f"{np.abs(R @ R.T - np.eye(3)).max():.2g}, det {np.linalg.det(R):.3g})")
    if np.abs(T[3] - [0, 0, 0, 1]).max() > 1e-9:
        raise MapError(f"{where}: the last row of a pose must be 0 0 0 1, got {T[3]}")
    return T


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


@dataclass
class SceneMap:
    """Reference images with cameras, world-to-camera poses and observed 3D points.

    names: reference image names (paths relative to image_dir).
    cameras: name -> Camera (COLMAP convention).
    poses: name -> [4,4] float64 world-to-camera.
    points3d: [P,3] float64 world points.
    obs_xy: name -> [n,2] float64 observations, matcher convention (COLMAP xy - 0.5).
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
    _point_images: list[np.ndarray] | None = field(default=None, repr=False)

    def __post_init__(self):
        missing = [n for n in self.names if n not in self.cameras or n not in self.poses]
        if missing:
            raise MapError(f"{len(missing)} map images lack a camera or pose, e.g. {missing[:3]}")

    # ---------------------------------------------------------------- readers
    @classmethod
    def from_colmap(cls, model_dir: str | os.PathLike, image_dir: str | os.PathLike,
                    names: Iterable[str] | None = None) -> "SceneMap":
        """Reads a COLMAP model (cameras/images/points3D .bin or .txt) in model_dir.

        names: keep only these registered images (e.g. the training split); points seen by
        none of them are dropped. Image names are COLMAP's (relative to image_dir).
        """
        import pycolmap

        model_dir = Path(model_dir)
        if not any((model_dir / f"images{ext}").exists() for ext in (".bin", ".txt")):
            raise MapError(f"no COLMAP model (images.bin or images.txt) in {model_dir}")
        try:
            rec = pycolmap.Reconstruction(str(model_dir))
        except (ValueError, RuntimeError, IndexError) as e:     # pycolmap's checks on a broken file
            raise MapError(f"cannot read the COLMAP model in {model_dir} (a truncated or malformed file?): "
                           f"{str(e).strip().splitlines()[-1]}") from None
        return cls.from_reconstruction(rec, image_dir, names)

    @classmethod
    def from_reconstruction(cls, rec, image_dir, names: Iterable[str] | None = None) -> "SceneMap":
        """SceneMap of a pycolmap.Reconstruction (registered images only)."""
        by_name = {img.name: img for img in rec.images.values() if img.has_pose}
        keep = list(by_name) if names is None else list(names)
        unknown = [n for n in keep if n not in by_name]
        if unknown:
            raise MapError(f"{len(unknown)} images are not registered in the model, e.g. {unknown[:3]}")
        keep = sorted(keep)
        pid_list = sorted(rec.points3D.keys())
        pid_to_idx = {pid: i for i, pid in enumerate(pid_list)}
        points3d = np.array([rec.points3D[p].xyz for p in pid_list], np.float64).reshape(-1, 3)
        cameras, poses, obs_xy, obs_ids = {}, {}, {}, {}
        for n in keep:
            img = by_name[n]
            cameras[n] = Camera.from_pycolmap(rec.cameras[img.camera_id])
            T = np.eye(4)
            T[:3] = img.cam_from_world().matrix()
            poses[n] = T
            pts = [(p.xy, pid_to_idx[p.point3D_id]) for p in img.points2D if p.has_point3D()]
            obs_xy[n] = np.array([p[0] for p in pts], np.float64).reshape(-1, 2) - 0.5
            obs_ids[n] = np.array([p[1] for p in pts], np.int64)
        smap = cls(keep, cameras, poses, points3d, obs_xy, obs_ids, Path(image_dir))
        return smap.subset(keep)

    # -------------------------------------------------------------- accessors
    def subset(self, names: Iterable[str]) -> "SceneMap":
        """The map restricted to `names`; points no kept image observes are dropped."""
        names = list(names)
        unknown = [n for n in names if n not in self.cameras]
        if unknown:
            raise MapError(f"{len(unknown)} names are not in the map, e.g. {unknown[:3]}")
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
        T = self.poses[name]
        return -T[:3, :3].T @ T[:3, 3]

    def image_path(self, name: str) -> Path:
        return self.image_dir / name

    def observed(self, name: str, max_points: int, min_points: int = 0,
                 rng: np.random.Generator | None = None) -> ObservedPoints:
        """The points `name` observes, padded (or randomly subsampled) to max_points.

        Subsampling uses `rng` (default seed 0, so runs are reproducible). Raises MapError if
        the view sees fewer than min_points.
        """
        if name not in self.obs_ids:
            raise MapError(f"{name!r} is not a map image")
        ids, xy = self.obs_ids[name], self.obs_xy[name]
        if len(ids) < min_points:
            raise MapError(f"reference {name!r} observes {len(ids)} points, fewer than {min_points}")
        if len(ids) > max_points:
            rng = np.random.default_rng(0) if rng is None else rng
            sel = np.sort(rng.choice(len(ids), max_points, replace=False))
            ids, xy = ids[sel], xy[sel]
        n = len(ids)
        out_xy = np.zeros((max_points, 2), np.float32)
        out_xyz = np.zeros((max_points, 3), np.float32)
        out_id = -np.ones(max_points, np.int32)
        out_xy[:n], out_xyz[:n], out_id[:n] = xy, self.points3d[ids], ids
        valid = np.zeros(max_points, bool)
        valid[:n] = True
        return ObservedPoints(out_xy, out_xyz, out_id, valid)

    def covisibility_clusters(self, names: list[str]) -> list[list[str]]:
        """Groups `names` into connected components of the covisibility graph (images sharing
        a 3D point), largest first; order within a cluster follows `names`."""
        if self._point_images is None:
            per_point: list[list[int]] = [[] for _ in range(len(self.points3d))]
            for i, n in enumerate(self.names):
                for p in self.obs_ids[n]:
                    per_point[p].append(i)
            self._point_images = [np.array(v, np.int64) for v in per_point]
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
                nbrs = set(np.concatenate([self._point_images[p] for p in self.obs_ids[self.names[i]]]
                                          + [np.zeros(0, np.int64)]).tolist())
                stack.extend((nbrs & wanted) - seen)
            clusters.append([m for m in names if index[m] in comp])
        return sorted(clusters, key=len, reverse=True)

    # ------------------------------------------------------------ persistence
    def save(self, path: str | os.PathLike) -> None:
        """Writes the map as one npz (atomically)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        meta = {"names": self.names, "image_dir": str(self.image_dir),
                "cameras": {n: [c.model, c.width, c.height, list(c.params)] for n, c in self.cameras.items()}}
        arrays = {"points3d": self.points3d, "meta": np.array(json.dumps(meta))}
        for i, n in enumerate(self.names):
            arrays[f"pose_{i}"] = self.poses[n]
            arrays[f"xy_{i}"] = self.obs_xy[n]
            arrays[f"ids_{i}"] = self.obs_ids[n]
        atomic_savez(path, **arrays)

    @classmethod
    def load(cls, path: str | os.PathLike) -> "SceneMap":
        with np.load(path) as f:
            meta = json.loads(str(f["meta"]))
            names = meta["names"]
            cams = {n: Camera(m, w, h, tuple(p)) for n, (m, w, h, p) in meta["cameras"].items()}
            return cls(names, cams, {n: f[f"pose_{i}"] for i, n in enumerate(names)}, f["points3d"],
                       {n: f[f"xy_{i}"] for i, n in enumerate(names)},
                       {n: f[f"ids_{i}"] for i, n in enumerate(names)}, Path(meta["image_dir"]))

    def to_colmap(self, out_dir: str | os.PathLike) -> None:
        """Writes the map as a COLMAP text model (cameras, images with observations, points)."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        tracks: list[list[tuple[int, int]]] = [[] for _ in range(len(self.points3d))]
        with open(out / "cameras.txt", "w") as fc, open(out / "images.txt", "w") as fi:
            for i, n in enumerate(self.names, start=1):
                c = self.cameras[n]
                fc.write(c.to_line(str(i)) + "\n")
                q, t = rotmat_to_qvec(self.poses[n][:3, :3]), self.poses[n][:3, 3]
                fi.write(" ".join([str(i)] + [repr(float(v)) for v in (*q, *t)] + [str(i), n]) + "\n")
                xy = self.obs_xy[n] + 0.5
                fi.write(" ".join(f"{float(x)!r} {float(y)!r} {int(p) + 1}"
                                  for (x, y), p in zip(xy, self.obs_ids[n])) + "\n")
                for k, p in enumerate(self.obs_ids[n]):
                    tracks[p].append((i, k))
        with open(out / "points3D.txt", "w") as fp:
            for p, (xyz, tr) in enumerate(zip(self.points3d, tracks)):
                fp.write(" ".join([str(p + 1)] + [repr(float(v)) for v in xyz] + ["128", "128", "128", "0"]
                                  + [f"{i} {k}" for i, k in tr]) + "\n")


# ------------------------------------------------------------------ rotations
def qvec_to_rotmat(q) -> np.ndarray:
    """COLMAP quaternion (w, x, y, z) -> [3,3] rotation."""
    w, x, y, z = np.asarray(q, np.float64) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def rotmat_to_qvec(R) -> np.ndarray:
    """[3,3] rotation -> COLMAP quaternion (w, x, y, z), w >= 0."""
    import pycolmap

    xyzw = pycolmap.Rotation3d(np.asarray(R, np.float64)).quat
    q = np.array([xyzw[3], xyzw[0], xyzw[1], xyzw[2]])
    return q if q[0] >= 0 else -q


# ------------------------------------------------------------ SIFT map builder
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
    """
    import pycolmap

    image_dir = Path(image_dir)
    missing = [n for n in names if not (image_dir / n).is_file()]
    if missing:
        raise MapError(f"{len(missing)} map images not found in {image_dir}, e.g. {missing[:3]}")
    if len(names) < 2:
        raise MapError(f"a SIFT map needs at least 2 images, got {len(names)}")
    cache = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    path = cache / "sift_maps" / f"{_cache_key(image_dir, names, cameras, poses, options)}.npz"
    if path.exists():
        smap = SceneMap.load(path)
        smap.image_dir = image_dir
        return smap

    from .io import read_rgb

    for n in names:        # a broken image fails here by name, not deep inside pycolmap
        read_rgb(image_dir / n)
    verbose_level = pycolmap.logging.minloglevel if hasattr(pycolmap, "logging") else None
    if not verbose and verbose_level is not None:
        pycolmap.logging.minloglevel = 2
    work = Path(tempfile.mkdtemp(prefix="sift_map_"))
    try:
        db_path = work / "database.db"
        ext = pycolmap.FeatureExtractionOptions()
        ext.max_image_size = options.max_image_size
        ext.num_threads = options.num_threads
        ext.sift.max_num_features = options.max_num_features
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = "PINHOLE"
        pycolmap.extract_features(db_path, image_dir, image_names=list(names),
                                  camera_mode=pycolmap.CameraMode.PER_IMAGE, reader_options=reader,
                                  extraction_options=ext, device=pycolmap.Device.cpu)
        with pycolmap.Database.open(db_path) as db:
            db_images = {img.name: img for img in db.read_all_images()}
            lost = [n for n in names if n not in db_images]
            if lost:
                raise MapError(f"pycolmap extracted no features from {lost[:3]} in {image_dir}")
            for n in names:
                cam = cameras[n].to_pycolmap()
                cam.camera_id = db_images[n].camera_id
                cam.has_prior_focal_length = True
                db.update_camera(cam)
        match_opts = pycolmap.FeatureMatchingOptions()
        match_opts.num_threads = options.num_threads
        if options.pairs_per_image is None or options.pairs_per_image >= len(names) - 1:
            pycolmap.match_exhaustive(db_path, matching_options=match_opts, device=pycolmap.Device.cpu)
        else:
            from .retrieval import pairs_from_poses, write_pairs

            sel = {n: poses[n] for n in names}
            write_pairs(work / "pairs.txt", pairs_from_poses(sel, sel, options.pairs_per_image, max_angle_deg=90.0))
            pairing = pycolmap.ImportedPairingOptions()
            pairing.match_list_path = str(work / "pairs.txt")
            pycolmap.match_image_pairs(db_path, matching_options=match_opts, pairing_options=pairing,
                                       device=pycolmap.Device.cpu)
        model_dir = work / "known_poses"
        model_dir.mkdir()
        with open(model_dir / "cameras.txt", "w") as fc, open(model_dir / "images.txt", "w") as fi:
            for n in names:
                img = db_images[n]
                fc.write(cameras[n].to_line(str(img.camera_id)) + "\n")
                q, t = rotmat_to_qvec(poses[n][:3, :3]), poses[n][:3, 3]
                fi.write(" ".join([str(img.image_id)] + [repr(float(v)) for v in q] + [repr(float(v)) for v in t]
                                  + [str(img.camera_id), n]) + "\n\n")
        (model_dir / "points3D.txt").write_text("")
        rec = pycolmap.Reconstruction(str(model_dir))
        out_dir = work / "triangulated"
        out_dir.mkdir()
        rec = pycolmap.triangulate_points(rec, db_path, image_dir, out_dir)
        if options.min_track_length > 2:
            for pid in [p for p, pt in rec.points3D.items() if pt.track.length() < options.min_track_length]:
                rec.delete_point3D(pid)
        smap = SceneMap.from_reconstruction(rec, image_dir, names)
    finally:
        shutil.rmtree(work, ignore_errors=True)
        if not verbose and verbose_level is not None:
            pycolmap.logging.minloglevel = verbose_level
    if len(smap.points3d) == 0:
        raise MapError(f"triangulation produced no 3D points from {len(names)} images in {image_dir}: "
                       "check the poses (world-to-camera) and intrinsics")
    smap.save(path)
    return smap
