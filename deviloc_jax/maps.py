"""Scene maps: reference images, their cameras and poses, and a sparse 3D point cloud
with per-image 2D observations.

Read from a COLMAP model (bin or txt, `SceneMap.from_colmap`), or built from images with
known poses by `sfm.build_sift_map`.

Pixel conventions (`cameras`): the map stores observations in the MATCHER convention
(integer = pixel centre), i.e. COLMAP xy - 0.5, so they compare directly with matcher
keypoints; `Camera.K_center()` is the intrinsic matrix in that convention. `pnp.py`
converts back.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, NamedTuple

import numpy as np

from .cameras import Camera, camera_center
from .errors import MapError
from .io import atomic_savez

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
    _tracks: "Tracks | None" = field(default=None, repr=False)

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
            xy = np.asarray(self.obs_xy[n], np.float64) + 0.5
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
