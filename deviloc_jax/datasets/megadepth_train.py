"""MegaDepth in the upstream DeViLoc preprocessed layout, as `QuerySample`s.

Layout (paths in the index are relative to `root`, or absolute):

    root/preprocessed/megadepth_2d3d_<...>.npy      index: {scene_id: {"ims": {image_id: info},
                                                               "qids": [query image ids]}}
    root/preprocessed/scene_points3d/<scene_id>.npy  {point_id: [x, y, z, ...]} (world frame)
    root/Undistorted_SfM/<scene>/images/<name>.jpg   images (info.img_path)
    root/phoenix/S6/zl548/MegaDepth_v1/<scene>/dense0/depths/<name>.h5   depth, dataset "depth"

Each image `info` carries img_path, depth_path, K [3,3], R [3,3], t [3] (world-to-camera),
h, w, pt3d_ids [n] (ids into the scene's points), pts2d [n, 2] (their observations in
original pixels) and topk (image ids of the most co-visible images, best first). `info`
may be a dict or any pickled object with those attributes: the index is read with a
restricted unpickler that never runs code from the file; unknown classes load as records
of their attributes.

Sampling follows upstream `MegaDepth.__getitem__`: references are the query's top-k
images that observe more than n_pts[0] points (repeated when fewer than topk remain,
a random topk of them when random_topk), and each reference keeps at most n_pts[1]
observed points (a random subset when it has more). `observed_arrays` pads them to
n_pts[1] with a mask. Images are returned at original size with original K; resize
for the matcher with `pixels.resize_long_side` (upstream img_size 864) and scale keypoints back.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from deviloc_jax.datasets import QuerySample, RefView, pad_points
from deviloc_jax.images import read_rgb
from deviloc_jax.npfiles import UnsafeFileError, load_pickled_npy

from ..errors import DevilocError

_REQUIRED = ("img_path", "depth_path", "K", "R", "t", "pt3d_ids", "pts2d", "topk")

class MegaDepthError(DevilocError, ValueError):
    """The preprocessed MegaDepth data is missing, malformed or unusable."""


def _load_npy(path: Path) -> Any:
    """An index / scene-points .npy through the data unpickler; problems as MegaDepthError."""
    try:
        return load_pickled_npy(path)
    except (FileNotFoundError, UnsafeFileError) as e:
        raise MegaDepthError(str(e)) from None


def _field(info: Any, key: str, where: str):
    if isinstance(info, dict):
        if key in info:
            return info[key]
    elif hasattr(info, key):
        return getattr(info, key)
    raise MegaDepthError(f"{where} has no field {key!r} (needs {list(_REQUIRED)})")


def read_depth_h5(path: str | os.PathLike) -> np.ndarray:
    """MegaDepth depth map (h5 dataset "depth", metres, 0 = unknown) -> [H, W] float32."""
    import h5py

    path = Path(path)
    if not path.is_file():
        raise MegaDepthError(f"missing depth file {path}")
    with h5py.File(path, "r") as f:
        if "depth" not in f:
            raise MegaDepthError(f"{path} has no dataset 'depth' (has {list(f.keys())})")
        return np.asarray(f["depth"], np.float32)


class MegaDepth2D3D:
    """Queries of the preprocessed MegaDepth index with their top-k references.

    root: dataset root (index paths are relative to it).
    metadata: the megadepth_2d3d_*.npy index (relative to root or absolute).
    scenes3d: the scene_points3d folder (relative to root or absolute).
    scene_list: scene ids to use (None = all in the index; missing ones are skipped).
    topk: references per query (upstream topk_retrieval); random_topk: sample them.
    n_pts: (min, max) observed points of a reference (upstream n_pts).
    n_queries_per_scene: random subset of each scene's queries (None = all).
    seed: the subset's seed (upstream fixes numpy's global seed).
    """

    def __init__(self, root: str | os.PathLike, metadata: str | os.PathLike, scenes3d: str | os.PathLike,
                 scene_list: list[str] | None = None, topk: int = 2, random_topk: bool = False,
                 n_pts: tuple[int, int] = (50, 8000), n_queries_per_scene: int | None = None,
                 seed: int = 19951209):
        self.root = Path(root)
        self.scenes3d = self._path(scenes3d)
        self.topk, self.random_topk, self.n_pts = int(topk), bool(random_topk), tuple(n_pts)
        index = _load_npy(self._path(metadata))
        if not isinstance(index, dict):
            raise MegaDepthError(f"index {metadata} holds {type(index).__name__}, expected a dict of scenes")
        rng = np.random.default_rng(seed)
        self.images: dict[str, dict] = {}
        self.items: list[tuple[str, Any]] = []
        for sid in (list(index) if scene_list is None else scene_list):
            if sid not in index:
                continue
            scene = index[sid]
            ims, qids = _field(scene, "ims", f"scene {sid}"), list(_field(scene, "qids", f"scene {sid}"))
            if n_queries_per_scene is not None and n_queries_per_scene < len(qids):
                qids = [qids[i] for i in rng.choice(len(qids), n_queries_per_scene, replace=False)]
            self.images[sid] = ims
            self.items += [(sid, q) for q in qids]
        if not self.items:
            raise MegaDepthError(f"no queries in {metadata} for scenes {scene_list}")
        self._points: dict[str, dict] = {}

    def _path(self, p) -> Path:
        p = Path(p)
        return p if p.is_absolute() else self.root / p

    def __len__(self) -> int:
        return len(self.items)

    def scene_points(self, sid: str) -> dict:
        """{point_id: [x, y, z, ...]} of a scene (cached)."""
        if sid not in self._points:
            pts = _load_npy(self.scenes3d / f"{sid}.npy")
            if not isinstance(pts, dict):
                raise MegaDepthError(f"{self.scenes3d / f'{sid}.npy'} holds {type(pts).__name__}, expected a dict")
            self._points[sid] = pts
        return self._points[sid]

    def _camera(self, info, where) -> tuple[np.ndarray, np.ndarray]:
        K = np.eye(3, dtype=np.float32)
        K[:2] = np.asarray(_field(info, "K", where), np.float32)[:2]
        T = np.eye(4, dtype=np.float32)
        T[:3, :3] = np.asarray(_field(info, "R", where), np.float32).reshape(3, 3)
        T[:3, 3] = np.asarray(_field(info, "t", where), np.float32).reshape(3)
        return K, T

    def reference_ids(self, sid: str, qid, rng: np.random.Generator | None) -> list:
        """The query's references (upstream rule); rng is used when random_topk."""
        ims = self.images[sid]
        where = f"scene {sid} image {qid}"
        topk = list(_field(ims[qid], "topk", where))
        valid = [i for i in topk if i in ims and len(_field(ims[i], "pt3d_ids", f"scene {sid} image {i}")) > self.n_pts[0]]
        if not valid:
            raise MegaDepthError(f"{where}: none of its top-k images observes more than {self.n_pts[0]} points")
        if len(valid) < self.topk:
            return (valid * self.topk)[:self.topk]
        if self.random_topk:
            if rng is None:
                raise ValueError("random_topk needs an rng")
            return [valid[i] for i in rng.choice(len(valid), self.topk, replace=False)]
        return valid[:self.topk]

    def load(self, index: int, rng: np.random.Generator | None = None) -> QuerySample:
        """Query `index` with its references; observed points subsampled to n_pts[1] with rng."""
        sid, qid = self.items[index]
        ims = self.images[sid]
        info = ims[qid]
        where = f"scene {sid} image {qid}"
        K, T = self._camera(info, where)
        image = read_rgb(self._path(_field(info, "img_path", where)))
        depth = read_depth_h5(self._path(_field(info, "depth_path", where)))
        if depth.shape != image.shape[:2]:
            raise MegaDepthError(f"{where}: depth {depth.shape} does not match image {image.shape[:2]}")
        points = self.scene_points(sid)
        refs = []
        for rid in self.reference_ids(sid, qid, rng):
            rinfo = ims[rid]
            rwhere = f"scene {sid} image {rid}"
            ids = np.asarray(_field(rinfo, "pt3d_ids", rwhere))
            pts2d = np.asarray(_field(rinfo, "pts2d", rwhere), np.float32).reshape(-1, 2)
            if len(ids) != len(pts2d):
                raise MegaDepthError(f"{rwhere}: {len(ids)} pt3d_ids but {len(pts2d)} pts2d")
            missing = [int(p) for p in ids if p not in points]
            if missing:
                raise MegaDepthError(f"{rwhere}: point ids {missing[:5]} not in scene_points3d/{sid}.npy")
            pts3d = np.stack([np.asarray(points[p], np.float32)[:3] for p in ids])
            if len(ids) > self.n_pts[1]:
                sel = rng.choice(len(ids), self.n_pts[1], replace=False) if rng is not None else np.arange(self.n_pts[1])
                pts2d, pts3d = pts2d[sel], pts3d[sel]
            rK, rT = self._camera(rinfo, rwhere)
            refs.append(RefView(read_rgb(self._path(_field(rinfo, "img_path", rwhere))), rK, rT, pts2d, pts3d,
                                f"{sid}/{rid}"))
        return QuerySample(image, K, T, depth, refs, f"{sid}/{qid}")

    def observed_arrays(self, sample: QuerySample) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The references' observed points padded to n_pts[1]:
        (pts2d [V, n, 2], pts3d [V, n, 3], mask [V, n] bool)."""
        out = [pad_points(r.obs_pts2d, r.obs_pts3d, self.n_pts[1], None) for r in sample.refs]
        return tuple(np.stack(x) for x in zip(*out))
