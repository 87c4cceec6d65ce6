"""Posed image sets: images with cameras and world-to-camera poses, and depth where it was
measured, read from the layouts public data comes in. Every reader returns `PosedImages`;
`read_posed` picks the reader from the folder's contents.

  layout   folder contents                                            depth
  colmap   a COLMAP model (cameras/images/points3D .bin or .txt) and   -
           an image folder
  strecha  images/NNNN.jpg + gt_dense_cameras/NNNN.jpg.camera          -
  dvmvs    K.txt, poses.txt (one camera-to-world 4x4 per line),        depth/*.png (uint16 mm)
           images/*.png (deep-video-mvs sample data)
  idr      cameras.npz (world_mat_i = K [R | t]) + image/*.png         -
           (IDR / NeuS DTU scans)
  nerf     transforms.json (camera-to-world, OpenGL axes; fl_x, fl_y,  -
           cx, cy, optional k1 k2 p1 p2) + the images it names
  llff     poses_bounds.npy (per image a camera-to-world 3x4 in LLFF   -
           axes and h, w, focal of the full-size images) + images/ or
           images_N/ (LLFF / NeRF forward-facing scenes)

Poses and intrinsics are checked on reading (`maps.check_pose`, `Camera`): a non-finite or
non-rotation pose names its file.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..cameras import Camera, check_pose
from ..errors import MapError
from . import PosedImages
from .evalset import EvalDataset, Protocol


def _read_matrix_lines(path: Path, width: int) -> np.ndarray:
    try:
        vals = np.loadtxt(path, ndmin=2)
    except (OSError, ValueError) as e:
        raise MapError(f"cannot read {path}: {e}") from e
    if vals.shape[1] != width:
        raise MapError(f"{path}: expected {width} numbers per line, got {vals.shape[1]}")
    return vals


def read_dvmvs(scene_dir) -> PosedImages:
    """deep-video-mvs layout: K.txt, poses.txt (camera-to-world, row-major 4x4 per line, in the
    order of images/*.png), images/*.png, depth/*.png (uint16 millimetres, 0 = unknown)."""
    import cv2

    scene = Path(scene_dir)
    K = _read_matrix_lines(scene / "K.txt", 3)
    if K.shape != (3, 3):
        raise MapError(f"{scene / 'K.txt'}: expected a 3x3 matrix")
    c2w = _read_matrix_lines(scene / "poses.txt", 16).reshape(-1, 4, 4)
    names = sorted(p.name for p in (scene / "images").glob("*.png"))
    if len(names) != len(c2w):
        raise MapError(f"{scene}: {len(names)} images but {len(c2w)} poses")
    first = cv2.imread(str(scene / "images" / names[0]), cv2.IMREAD_UNCHANGED)
    if first is None:
        raise MapError(f"cannot decode {scene / 'images' / names[0]}")
    cam = Camera.from_K_center(K, first.shape[1], first.shape[0])
    poses = {n: check_pose(np.linalg.inv(T), f"{scene / 'poses.txt'} line {i + 1}")
             for i, (n, T) in enumerate(zip(names, c2w))}

    def depth(name: str) -> np.ndarray:
        raw = cv2.imread(str(scene / "depth" / name), cv2.IMREAD_UNCHANGED)
        if raw is None or raw.dtype != np.uint16:
            raise MapError(f"depth {scene / 'depth' / name} is missing or not a uint16 PNG")
        return raw.astype(np.float32) / 1000.0

    return PosedImages(scene / "images", names, {n: cam for n in names}, poses, depth)


def read_idr(scene_dir) -> PosedImages:
    """IDR / NeuS layout (DTU scans): cameras.npz with world_mat_i (K [R | t], 4x4) for
    image/NNNNNN.png in sorted order."""
    import cv2

    from ..npfiles import load_npz

    scene = Path(scene_dir)
    cams = load_npz(scene / "cameras.npz")
    names = sorted(p.name for p in (scene / "image").glob("*.png"))
    if not names:
        raise MapError(f"no images in {scene / 'image'}")
    h, w = cv2.imread(str(scene / "image" / names[0]), cv2.IMREAD_UNCHANGED).shape[:2]
    cameras, poses = {}, {}
    for i, n in enumerate(names):
        key = f"world_mat_{i}"
        if key not in cams:
            raise MapError(f"{scene / 'cameras.npz'} has no {key} for {n}")
        K, R, c = cv2.decomposeProjectionMatrix(np.asarray(cams[key], np.float64)[:3, :4])[:3]
        K = K / K[2, 2]
        if abs(K[0, 1]) > 1e-3 * K[0, 0]:
            raise MapError(f"{scene / 'cameras.npz'} {key}: skewed intrinsics are not supported")
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = -R @ (c[:3, 0] / c[3, 0])
        cameras[n] = Camera.from_K_center(K, w, h)
        poses[n] = check_pose(T, f"{scene / 'cameras.npz'} {key}")
    return PosedImages(scene / "image", names, cameras, poses)


def read_nerf(scene_dir) -> PosedImages:
    """NeRF / instant-ngp transforms.json: per frame a camera-to-world transform_matrix in
    OpenGL axes (x right, y up, z backwards), shared fl_x, fl_y, cx, cy, w, h and optional
    OpenCV k1, k2, p1, p2. Frames whose image is missing are left out."""
    scene = Path(scene_dir)
    path = scene / "transforms.json"
    try:
        meta = json.loads(path.read_text())
        w, h = int(meta["w"]), int(meta["h"])
        params = [float(meta[k]) for k in ("fl_x", "fl_y", "cx", "cy")]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise MapError(f"cannot read {path}: {e}") from e
    dist = [float(meta.get(k, 0.0)) for k in ("k1", "k2", "p1", "p2")]
    # cx, cy are COLMAP's (pixel centre at +0.5): colmap2nerf copies them, and NeRF rays go
    # through pixel centres i + 0.5
    cam = Camera("OPENCV", w, h, tuple(params + dist)) if any(dist) else Camera("PINHOLE", w, h, tuple(params))
    gl_to_cv = np.diag([1.0, -1.0, -1.0, 1.0])
    names, poses = [], {}
    for k, frame in enumerate(meta.get("frames", [])):
        name = str(frame["file_path"])
        if not (scene / name).is_file():
            continue
        c2w = np.asarray(frame["transform_matrix"], np.float64) @ gl_to_cv
        poses[name] = check_pose(np.linalg.inv(c2w), f"{path} frame {k}")
        names.append(name)
    if not names:
        raise MapError(f"{path}: no frame has its image")
    names.sort()
    return PosedImages(scene, names, {n: cam for n in names}, poses)


def read_llff(scene_dir) -> PosedImages:
    """LLFF layout (NeRF's forward-facing scenes): poses_bounds.npy, one row of 17 numbers per
    image in sorted name order: a 3x5 matrix [R | centre | (h, w, focal)] whose rotation columns
    are the camera's down, right and backward axes in the world (COLMAP's), for the full-size
    images, then the near and far depth bounds. Images: images/, else the images_N/ folder with
    the smallest N (sizes downscaled by N; the intrinsics follow each image's own size). The
    principal point is the image centre and the lens undistorted, as LLFF assumes."""
    import cv2

    scene = Path(scene_dir)
    path = scene / "poses_bounds.npy"
    try:
        rows = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise MapError(f"cannot read {path}: {e}") from e
    if rows.ndim != 2 or rows.shape[1] != 17:
        raise MapError(f"{path}: expected one row of 17 numbers per image, got shape {rows.shape}")
    folders = sorted((p for p in scene.glob("images_*") if p.name[7:].isdigit()), key=lambda p: int(p.name[7:]))
    image_dir = scene / "images" if (scene / "images").is_dir() else (folders[0] if folders else scene / "images")
    names = sorted(p.name for p in image_dir.glob("*") if p.suffix.lower() in (".png", ".jpg", ".jpeg"))
    if len(names) != len(rows):
        raise MapError(f"{scene}: {len(names)} images in {image_dir.name}/ but {len(rows)} poses in {path.name}")
    cameras, poses = {}, {}
    for i, (n, row) in enumerate(zip(names, rows.astype(np.float64))):
        m = row[:15].reshape(3, 5)
        full_h, full_w, focal = m[:, 4]
        img = cv2.imread(str(image_dir / n), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise MapError(f"cannot decode {image_dir / n}")
        h, w = img.shape[:2]
        scale = w / full_w
        if not np.isfinite(scale) or abs(h / full_h - scale) > 0.01 * scale:
            raise MapError(f"{image_dir / n}: {w}x{h} is not the {full_w:g}x{full_h:g} of {path.name} row {i} scaled")
        c2w = np.eye(4)
        c2w[:3, :3] = np.stack([m[:, 1], m[:, 0], -m[:, 2]], axis=1)     # (down, right, back) -> OpenCV
        c2w[:3, 3] = m[:, 3]
        cameras[n] = Camera("PINHOLE", w, h, (focal * scale, focal * scale, w / 2, h / 2))
        poses[n] = check_pose(np.linalg.inv(c2w), f"{path} row {i}")
    return PosedImages(image_dir, names, cameras, poses)


def read_colmap(model_dir, image_dir) -> PosedImages:
    """The registered images of a COLMAP model with their cameras and poses."""
    from ..maps import SceneMap

    smap = SceneMap.from_colmap(model_dir, image_dir)
    return PosedImages(Path(image_dir), smap.names, smap.cameras, smap.poses)


def detect_layout(path) -> str:
    """The layout of a folder (see the module docstring), or MapError naming what was looked for."""
    p = Path(path)
    checks = (("dvmvs", ("K.txt", "poses.txt", "images")), ("idr", ("cameras.npz", "image")),
              ("nerf", ("transforms.json",)), ("llff", ("poses_bounds.npy",)), ("strecha", ("gt_dense_cameras", "images")))
    for layout, files in checks:
        if all((p / f).exists() for f in files):
            return layout
    if any((p / f).exists() for f in ("images.bin", "images.txt")):
        return "colmap"
    raise MapError(f"{p}: not a known posed-image layout (looked for {[f for _, fs in checks for f in fs]} "
                   "or a COLMAP model)")


def read_posed(path, layout: str | None = None, image_dir=None) -> PosedImages:
    """Reads a posed image set; layout None = `detect_layout`. image_dir: the images of a COLMAP model."""
    from .strecha import load_scene

    layout = layout or detect_layout(path)
    if layout == "colmap":
        if image_dir is None:
            raise MapError(f"{path}: a COLMAP model needs its image folder")
        return read_colmap(path, image_dir)
    readers = {"dvmvs": read_dvmvs, "idr": read_idr, "nerf": read_nerf, "llff": read_llff,
               "strecha": load_scene}
    if layout not in readers:
        raise MapError(f"unknown layout {layout!r}; known: {sorted(readers) + ['colmap']}")
    return readers[layout](path)


def _load(scene, protocol, cache_dir):
    from .strecha import posed_eval

    return posed_eval(read_posed(scene), "posed", Path(scene).name, protocol.topk, cache_dir)


EVAL = EvalDataset(
    "posed", Protocol(image_size=1536, qt_size=4, topk=5, ransac=12.0, min_obs=10, n_matches=8192, n_features=8000),
    _load, about="any posed image set (the layouts of datasets/posed.py) under the Strecha protocol: "
                 "even-numbered images map, odd-numbered ones query")
