"""Training / validation sources, each reduced to a list of `QuerySample`s.

  synthetic_samples(cfg, split)   generated scenes (deviloc_jax.datasets.synthetic)
  sevenscenes_samples(root)       7-Scenes RGB-D frames (the shared stairs sample)
  megadepth_pair_samples(root)    the shared MegaDepth pair with depth, both directions
  megadepth_samples(cfg, split)   MegaDepth in the upstream preprocessed layout

Real frames without a SfM model get their observed points from depth
(`observations_from_depth`): corners back-projected with the measured depth,
jittered like triangulated points, with a few outliers.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from deviloc_jax.datasets import QuerySample, RefView
from deviloc_jax.datasets.megadepth_train import read_depth_h5
from deviloc_jax.images import read_rgb
from deviloc_jax.npfiles import load_npz
from deviloc_jax.cameras import camera_center, check_pose
from deviloc_jax.pixels import resize_long_side

from .config import TrainConfig

SYNTHETIC_VAL_SEED = 100_000  # validation scenes use seeds from here on, never seen in training


def observations_from_depth(image: np.ndarray, depth: np.ndarray, K: np.ndarray, T: np.ndarray,
                            rng: np.random.Generator, max_obs: int = 1000, noise_px: float = 0.7,
                            outlier_ratio: float = 0.04) -> tuple[np.ndarray, np.ndarray]:
    """SfM-like observed points of an RGB-D view.

    image: [H, W, 3] uint8; depth: [H, W] metres (0 = unknown); K [3,3]; T [4,4] world-to-camera.
    Corners with valid depth are back-projected; the 3D points get triangulation-like noise
    (noise_px across the ray, 2x along it) and outlier_ratio of them are moved 5-30 % along
    the ray; 2D observations get noise_px detector noise.
    Returns (pts2d [n, 2], pts3d [n, 3] world), float32.
    """
    gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    c = cv2.goodFeaturesToTrack(gray, max_obs, 0.005, 5)
    if c is None:
        return np.zeros((0, 2), np.float32), np.zeros((0, 3), np.float32)
    xy = np.round(c.reshape(-1, 2)).astype(int)
    d = depth[xy[:, 1], xy[:, 0]].astype(np.float64)
    xy, d = xy[d > 0], d[d > 0]
    rays = np.concatenate([xy, np.ones((len(xy), 1))], 1) @ np.linalg.inv(K.astype(np.float64)).T
    cam = rays * d[:, None]
    f = float(K[0, 0])
    unit = cam / np.linalg.norm(cam, axis=1, keepdims=True)
    sigma = (noise_px * np.linalg.norm(cam, axis=1) / f)[:, None]
    cam = cam + rng.normal(0, 1, cam.shape) * sigma + unit * rng.normal(0, 2, (len(cam), 1)) * sigma
    out = rng.random(len(cam)) < outlier_ratio
    cam[out] *= 1 + rng.choice([-1, 1], (int(out.sum()), 1)) * rng.uniform(0.05, 0.3, (int(out.sum()), 1))
    R, t = T[:3, :3].astype(np.float64), T[:3, 3].astype(np.float64)
    world = (cam - t) @ R
    pts2d = xy + rng.normal(0, noise_px, xy.shape)
    return pts2d.astype(np.float32), world.astype(np.float32)


def _rank_by_pose(Ts: list[np.ndarray], i: int) -> list[int]:
    """Other views ordered by similarity to view i (centre distance + viewing-angle penalty)."""
    ci, zi = camera_center(Ts[i]), Ts[i][2, :3]
    scores = []
    for j, T in enumerate(Ts):
        if j == i:
            continue
        ang = np.arccos(np.clip(zi @ T[2, :3], -1, 1))
        scores.append((np.linalg.norm(camera_center(T) - ci) + ang, j))
    return [j for _, j in sorted(scores)]


def _rgbd_samples(views: list[tuple[str, np.ndarray, np.ndarray, np.ndarray, np.ndarray]], topk: int,
                  rng: np.random.Generator) -> list[QuerySample]:
    """views: (name, image, K, T, depth). Each view becomes a query with its topk nearest views."""
    obs = [observations_from_depth(im, d, K, T, rng) for _, im, K, T, d in views]
    Ts = [v[3] for v in views]
    out = []
    for i, (name, im, K, T, d) in enumerate(views):
        refs = [RefView(views[j][1], views[j][2], views[j][3], obs[j][0], obs[j][1], views[j][0])
                for j in _rank_by_pose(Ts, i)[:topk]]
        out.append(QuerySample(im, K, T, d, refs, name))
    return out


def sevenscenes_samples(root: str | Path, topk: int = 2, seed: int = 0) -> list[QuerySample]:
    """7-Scenes frames (seq-XX/frame-XXXXXX.{color.jpg,depth.png,pose.txt}) as QuerySamples.

    Depth (uint16 mm, 0/65535 invalid, f=585) is registered to the colour camera (f=525,
    same centre (320, 240)) by rescaling about the principal point, the usual approximation.
    """
    root = Path(root)
    frames = sorted(root.glob("seq-*/frame-*.color.jpg"))
    if not frames:
        raise FileNotFoundError(f"no 7-Scenes frames (seq-*/frame-*.color.jpg) under {root}")
    K = np.array([[525.0, 0, 320.0], [0, 525.0, 240.0], [0, 0, 1]], np.float32)
    views = []
    for f in frames:
        stem = str(f)[: -len(".color.jpg")]
        image = read_rgb(f)
        raw = cv2.imread(stem + ".depth.png", cv2.IMREAD_UNCHANGED)
        if raw is None:
            raise FileNotFoundError(f"missing depth {stem}.depth.png")
        dm = raw.astype(np.float32) / 1000.0
        dm[(raw == 0) | (raw == 65535)] = 0
        H, W = image.shape[:2]
        ys, xs = np.mgrid[0:H, 0:W].astype(np.float32)
        mx = 320.0 + (xs - 320.0) * 585.0 / 525.0
        my = 240.0 + (ys - 240.0) * 585.0 / 525.0
        depth = cv2.remap(dm, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        c2w = np.loadtxt(stem + ".pose.txt").reshape(4, 4)
        T = np.linalg.inv(c2w).astype(np.float32)
        views.append((f"7scenes/{f.parent.name}/{f.name}", image, K, T, depth))
    return _rgbd_samples(views, topk, np.random.default_rng(seed))


def megadepth_pair_samples(root: str | Path, long_side: int = 640, seed: int = 0) -> list[QuerySample]:
    """The shared MegaDepth pair (sample.npz entries 1474, 1462), each image the other's reference.

    Images and depth are resized to long_side (depth nearest) and K scaled accordingly.
    """
    root = Path(root)
    info = load_npz(root / "sample.npz", objects=True)   # object arrays, read without running code
    views = []
    for i in (1474, 1462):
        image_path, depth_path = str(info["image_paths"][i]), str(info["depth_paths"][i])
        image = read_rgb(root / image_path)
        depth = read_depth_h5(root / depth_path)
        image, scale = resize_long_side(image, long_side)
        h, w = image.shape[:2]
        K = np.asarray(info["intrinsics"][i], np.float64).copy()
        K[:2] /= scale[:, None]
        depth = cv2.resize(depth, (w, h), interpolation=cv2.INTER_NEAREST)
        views.append((f"megadepth/{image_path}", image, K.astype(np.float32),
                      check_pose(np.asarray(info["poses"][i], np.float64), f"{root / 'sample.npz'} poses[{i}]")
                      .astype(np.float32), depth))
    return _rgbd_samples(views, 1, np.random.default_rng(seed))


def synthetic_samples(cfg: TrainConfig, split: str) -> list[QuerySample]:
    """Generated scenes: train = seeds cfg.seed + [0, n_scenes) (queries and mapping views as
    queries), val = SYNTHETIC_VAL_SEED + [0, n_val_scenes) (queries only).

    Each sample carries 2 x topk candidate references when cfg.random_topk (training picks
    topk of them at random per step), topk otherwise.
    """
    from deviloc_jax.datasets.synthetic import make_scene

    n_map, n_q = cfg.scene_views
    n_cand = cfg.topk * (2 if cfg.random_topk and split == "train" else 1)
    out = []
    seeds = (range(cfg.seed, cfg.seed + cfg.n_scenes) if split == "train"
             else range(SYNTHETIC_VAL_SEED, SYNTHETIC_VAL_SEED + cfg.n_val_scenes))
    for s in seeds:
        scene = make_scene(s, n_mapping=n_map, n_queries=n_q, hw=tuple(cfg.image_hw))
        samples = scene.query_samples(n_cand)
        if split == "train":
            samples += scene.mapping_samples(n_cand)
        for q in samples:
            q.name = f"synthetic{s}/{q.name}"
            for r in q.refs:
                r.name = f"synthetic{s}/{r.name}"
        out += samples
    return out


def megadepth_samples(cfg: TrainConfig, split: str):
    """The upstream MegaDepth index under cfg.data -> (MegaDepth2D3D, query indices of the split).

    Scenes: cfg.train_scenes / cfg.val_scenes when given (upstream configs/megadepth.yml lists),
    else the first 90 % of the index's scene ids train and the rest validate.
    """
    from deviloc_jax.datasets.megadepth_train import MegaDepth2D3D

    root = Path(cfg.data or "data/megadepth")
    index = sorted((root / "preprocessed").glob("megadepth_2d3d_*.npy"))
    if not index:
        raise FileNotFoundError(f"no preprocessed/megadepth_2d3d_*.npy under {root}")
    n_cand = cfg.topk * (2 if cfg.random_topk and split == "train" else 1)
    ds = MegaDepth2D3D(root, index[0], root / "preprocessed" / "scene_points3d", topk=n_cand,
                       n_pts=(cfg.min_obs, cfg.max_obs), n_queries_per_scene=200)
    scenes = sorted(ds.images)
    listed = cfg.train_scenes if split == "train" else cfg.val_scenes
    if listed:
        keep = set(listed)
    else:
        cut = max(1, int(0.9 * len(scenes)))
        keep = set(scenes[:cut] if split == "train" else scenes[cut:])
    return ds, [i for i, (sid, _) in enumerate(ds.items) if sid in keep]


def posed_samples(cfg: TrainConfig, split: str, cache_root: Path) -> list[QuerySample]:
    """The posed-image scenes of a split (cfg.train_scenes / cfg.val_scenes): names of
    train/public_data.py's scenes (fetched with `deviloc-jax fetch-data`) or folders of any
    `datasets.posed` layout. Each is prepared at cfg.image_size, mapped with SIFT from its poses
    and turned into one query per image (train/scenes.py)."""
    from deviloc_jax.datasets.posed import read_posed

    from .public_data import SCENES, scene_dir
    from .scenes import prepare_scene, scene_map, scene_samples

    out = []
    for spec in (cfg.train_scenes if split == "train" else cfg.val_scenes):
        if spec in SCENES:
            path, every = scene_dir(spec), SCENES[spec].every
            if not path.is_dir():
                raise FileNotFoundError(f"public scene {spec!r} is not in the cache ({path}): run "
                                        f"`deviloc-jax fetch-data {spec}` first")
        else:
            path, every = Path(spec), 1
        name = spec if spec in SCENES else Path(spec).name
        posed = prepare_scene(read_posed(path), Path(cache_root) / "prepared" / name, cfg.image_size, every)
        smap = scene_map(posed, Path(cache_root))
        n_cand = cfg.topk * (2 if cfg.random_topk and split == "train" else 1)
        out += scene_samples(posed, smap, n_cand, prefix=name, min_obs=cfg.min_obs)
    return out


def build_samples(cfg: TrainConfig, split: str, datasets_root: Path | None,
                  cache_root: Path | None = None) -> list[QuerySample]:
    """All in-memory QuerySamples of a split: the synthetic or posed source, plus real_sources."""
    if cfg.source == "synthetic":
        samples = synthetic_samples(cfg, split)
    elif cfg.source == "posed":
        samples = posed_samples(cfg, split, Path(cache_root))
    else:
        raise ValueError(f"build_samples handles sources 'synthetic' and 'posed'; got {cfg.source!r}")
    if datasets_root is not None:
        if split == "train" and "7scenes" in cfg.real_sources:
            samples += sevenscenes_samples(datasets_root / "7scenes_stairs_sample", cfg.topk)
        if split == "val" and "megadepth_pair" in cfg.real_sources:
            samples += megadepth_pair_samples(datasets_root / "megadepth_sample", long_side=min(cfg.depth_hw))
    return samples
