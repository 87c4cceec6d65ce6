"""Training samples from posed image sets: any `datasets.posed` layout (or a COLMAP model),
the public scenes of train/public_data.py, or your own.

    posed = prepare_scene(read_posed(path), cache / "prepared" / name, image_size=640)
    smap = scene_map(posed, cache)               # observed points: a SIFT model from the known poses
    samples = scene_samples(posed, smap, n_cand=4)

`prepare_scene` writes undistorted copies resized to image_size into the cache (PINHOLE
cameras, depth resized with it), so the rest of training sees plain pinhole images.
Every image becomes a query with its n_cand most co-visible images (shared map points) as
candidate references; their observed points come from the map, as at test time. Query
depth is the measured one where the set has it; elsewhere it is None and the labels are
triangulated from the matches with the query's known pose (train/features.py).
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import cv2
import numpy as np

from deviloc_jax.datasets import QuerySample, RefView
from deviloc_jax.datasets.posed import PosedImages
from deviloc_jax.atomic import atomic_save_npy, atomic_write_text
from deviloc_jax.images import read_rgb
from deviloc_jax.cameras import Camera
from deviloc_jax.maps import SceneMap
from deviloc_jax.pixels import resize_long_side
from deviloc_jax.sfm import SiftMapOptions, build_sift_map

PREPARE_FORMAT = 1


def _spec_hash(posed: PosedImages, names: list[str], image_size: int) -> str:
    h = hashlib.sha256(json.dumps({"format": PREPARE_FORMAT, "image_size": image_size}).encode())
    for n in names:
        st = (posed.image_dir / n).stat()
        h.update(f"{n}|{st.st_size}|{st.st_mtime_ns}|{posed.cameras[n].to_line(n)}|".encode())
        h.update(np.round(posed.poses[n], 9).tobytes())
    return h.hexdigest()[:16]


def prepare_scene(posed: PosedImages, out_dir: Path, image_size: int, every: int = 1) -> PosedImages:
    """Undistorted copies of every `every`-th image, resized so the long side is at most
    image_size (INTER_AREA), written under out_dir (reused while the inputs are unchanged).

    Returns the prepared PosedImages: PINHOLE cameras in the resized images, the same poses,
    depth (where measured) undistorted and resized with nearest sampling.
    """
    names = posed.names[::every]
    out_dir = Path(out_dir)
    stamp = out_dir / "prepared.json"
    key = _spec_hash(posed, names, image_size)
    cams_file = out_dir / "cameras.txt"
    if not (stamp.is_file() and json.loads(stamp.read_text()).get("key") == key):
        lines = []
        for n in names:
            image, cam = _rectify(read_rgb(posed.image_dir / n), posed.cameras[n], image_size)
            dst = out_dir / "images" / n
            dst.parent.mkdir(parents=True, exist_ok=True)
            ok, buf = cv2.imencode(".png", image[:, :, ::-1])
            if not ok:
                raise RuntimeError(f"cannot encode {dst}")
            tmp = dst.with_name(f".{dst.name}.tmp")
            tmp.write_bytes(buf.tobytes())
            tmp.replace(dst)
            if posed.depth is not None:
                d, _ = _rectify(posed.depth(n), posed.cameras[n], image_size, nearest=True)
                atomic_save_npy(out_dir / "depth" / f"{n}.npy", d.astype(np.float32))
            lines.append(cam.to_line(n))
        atomic_write_text(cams_file, "\n".join(lines) + "\n")
        atomic_write_text(stamp, json.dumps({"key": key, "names": names, "depth": posed.depth is not None}))
    cams = dict(Camera.from_line(line) for line in cams_file.read_text().splitlines() if line.strip())
    depth = None
    if json.loads(stamp.read_text())["depth"]:
        def depth(name: str) -> np.ndarray:
            return np.load(out_dir / "depth" / f"{name}.npy", allow_pickle=False)
    return PosedImages(out_dir / "images", names, cams, {n: posed.poses[n] for n in names}, depth)


def _rectify(array: np.ndarray, cam: Camera, image_size: int, nearest: bool = False):
    """(array undistorted and resized so its long side is at most image_size, its PINHOLE Camera).

    Undistortion runs at full size (bilinear, or nearest for depth), then the resize
    (INTER_AREA, or nearest). Camera parameters are in COLMAP's convention throughout.
    """
    H, W = array.shape[:2]
    K, dist = cam.opencv()
    pinhole = Camera.pinhole(K, W, H)
    if np.any(dist):
        Kc = pinhole.K_center()                          # OpenCV's pixel centres are the matcher's
        maps = cv2.initUndistortRectifyMap(Kc, np.asarray(dist, np.float64), None, Kc, (W, H), cv2.CV_32FC1)
        array = cv2.remap(array, *maps, cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    array, _ = resize_long_side(array, image_size, enlarge=False,
                                interpolation=cv2.INTER_NEAREST if nearest else cv2.INTER_AREA)
    h, w = array.shape[:2]
    return array, pinhole.scaled(w / W, h / H)


def scene_map(posed: PosedImages, cache_dir: Path, pairs_per_image: int = 20) -> SceneMap:
    """A SIFT point cloud of the prepared images, triangulated with their known poses (cached)."""
    opts = SiftMapOptions(max_image_size=-1, max_num_features=8192, pairs_per_image=pairs_per_image)
    return build_sift_map(posed.image_dir, posed.names, posed.cameras, posed.poses, opts, cache_dir=cache_dir)


def covisible(smap: SceneMap, name: str, k: int, min_shared: int) -> list[str]:
    """The k map images sharing most points with `name` (at least min_shared), best first."""
    mine = set(smap.obs_ids[name].tolist())
    shared = [(len(mine.intersection(smap.obs_ids[m].tolist())), m) for m in smap.names if m != name]
    return [m for c, m in sorted(shared, key=lambda x: (-x[0], x[1])) if c >= min_shared][:k]


def scene_samples(posed: PosedImages, smap: SceneMap, n_cand: int, prefix: str, min_shared: int = 30,
                  min_obs: int = 50) -> list[QuerySample]:
    """One QuerySample per image of `posed` that has at least 2 co-visible references.

    n_cand: candidate references per query (training draws n_refs of them per step);
    prefix: prepended to image names (unique across scenes); min_shared: points a reference
    must share with the query; min_obs: observed points a reference must have.
    """
    images = {n: read_rgb(posed.image_dir / n) for n in posed.names}
    K = {n: posed.cameras[n].K_center().astype(np.float32) for n in posed.names}
    refs = {}
    for n in posed.names:
        if len(smap.obs_ids[n]) < min_obs:
            continue
        xyz = smap.points3d[smap.obs_ids[n]].astype(np.float32)
        refs[n] = RefView(images[n], K[n], posed.poses[n].astype(np.float32), smap.obs_xy[n].astype(np.float32),
                          xyz, f"{prefix}/{n}")
    out = []
    for n in posed.names:
        cand = [m for m in covisible(smap, n, 2 * n_cand, min_shared) if m in refs][:n_cand]
        if len(cand) < 2:
            continue
        depth = posed.depth(n) if posed.depth is not None else None
        out.append(QuerySample(images[n], K[n], posed.poses[n].astype(np.float32), depth, [refs[m] for m in cand],
                               f"{prefix}/{n}"))
    return out
