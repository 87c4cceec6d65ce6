"""Frozen-matcher outputs of a QuerySample as fixed-size arrays, and their on-disk cache.

The matcher is frozen during PIN training (as upstream), so its outputs are computed
once per (query, reference) pair and cached as one .npz per sample:

    kq [V, N, 2]  kr [V, N, 2]  kr_feats [V, N, C]  valid [V, N]        matches (query/ref pixels)
    obs_pts2d [V, No, 2]  obs_pts3d [V, No, 3]  obs_feats [V, No, C]  obs_valid [V, No]
    K [V, 3, 3]  T [V, 4, 4]                                             reference cameras
    q_K [3, 3]  q_T [4, 4]  q_depth [Hd, Wd]                             query ground truth

V is the number of candidate references stored (training picks topk of them),
N = n_matches, No = max_obs, C = the matcher's dim_feat, (Hd, Wd) = depth_hw (the query
depth zero-padded). Features are stored as float16, depth as float16.

Matchers: "xfeat" (XFeat*, 64-d), "topicfm" (TopicFM fine features, 128-d), and
"oracle": ground-truth matches (query pixels with depth projected into the reference,
0.5 px noise) with features from a fixed random projection of 7x7 gray patches; a
stand-in for tests and debugging only, never for a shipped model.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import cv2
import numpy as np

from deviloc_jax.datasets import QuerySample, pad_points
from deviloc_jax.atomic import atomic_savez, atomic_write_text
from deviloc_jax.cameras import Camera
from deviloc_jax.pixels import resize_long_side, to_original, to_resized

from .config import TrainConfig

FEATURE_KEYS = ("kq", "kr", "kr_feats", "valid", "obs_pts2d", "obs_pts3d", "obs_feats", "obs_valid", "K", "T")
QUERY_KEYS = ("q_K", "q_T", "q_depth")


def frozen_matcher(cfg: TrainConfig):
    """The frozen matcher named by cfg.matcher (None for "oracle"), at cfg.image_size."""
    from deviloc_jax.matchers import make_matcher

    if cfg.matcher == "oracle":
        return None
    return make_matcher(cfg.matcher, cfg.image_size, cfg.n_matches, weights=cfg.matcher_weights)


def _pad_depth(depth: np.ndarray, hw: tuple[int, int], name: str) -> np.ndarray:
    H, W = depth.shape
    if H > hw[0] or W > hw[1]:
        raise ValueError(f"query {name}: depth {depth.shape} larger than depth_hw {tuple(hw)}; raise depth_hw")
    out = np.zeros(hw, np.float16)
    out[:H, :W] = depth
    return out


def _query_arrays(sample: QuerySample, cfg: TrainConfig, depth: np.ndarray | None = None) -> dict:
    depth = sample.depth if depth is None else depth
    return {"q_K": np.asarray(sample.K, np.float32), "q_T": np.asarray(sample.T, np.float32),
            "q_depth": _pad_depth(np.asarray(depth, np.float32), tuple(cfg.depth_hw), sample.name)}


def _pinhole(K: np.ndarray, image: np.ndarray) -> Camera:
    """A PINHOLE Camera (COLMAP convention) of a matcher-convention K and its image."""
    return Camera.from_K_center(K, image.shape[1], image.shape[0])


def triangulated_depth(sample: QuerySample, kq, kr, valid) -> np.ndarray:
    """Sparse query depth labels where the query has none measured: each match triangulated
    with the query's known pose and the references it links (at least 3 views: the query ray
    and 2 references; `triangulation.triangulate_matches` with its checks), its camera-frame z
    written at the match's query pixel (rounded half to even, as the loss samples it).

    kq, kr: [V, N, 2] (query / reference pixels of the sample's images); valid: [V, N].
    Returns [H, W] float32, 0 where no label.
    """
    from deviloc_jax.triangulation import TriangulationConfig, triangulate_matches

    H, W = sample.image.shape[:2]
    tri = triangulate_matches(kq, kr, valid, [_pinhole(r.K, r.image) for r in sample.refs],
                              np.stack([r.T for r in sample.refs]), TriangulationConfig(min_views=3),
                              query=(_pinhole(sample.K, sample.image), sample.T))
    T = np.asarray(sample.T, np.float64)
    z = (tri.pts3d[tri.ok] @ T[:3, :3].T + T[:3, 3])[:, 2]
    px = np.round(np.asarray(kq, np.float64)[tri.ok]).astype(np.int64)
    inside = (px[:, 0] >= 0) & (px[:, 0] < W) & (px[:, 1] >= 0) & (px[:, 1] < H) & (z > 0)
    depth = np.zeros((H, W), np.float32)
    depth[px[inside, 1], px[inside, 0]] = z[inside]
    return depth


def featurize(sample: QuerySample, matcher, cfg: TrainConfig, rng: np.random.Generator,
              memo: dict | None = None) -> dict:
    """Runs the frozen matcher on a sample -> the arrays listed in the module docstring.

    Images with a long side above cfg.image_size are resized to it for the matcher and its
    keypoints scaled back to original pixels (upstream img_size, keypoints x scale).
    rng subsamples observed points beyond cfg.max_obs. memo: optional {image name: features}
    reused across samples (names must be unique per image); it is trimmed to 64 entries.
    """
    if matcher is None:
        return oracle_featurize(sample, cfg, rng)

    def extract(image, name):
        if memo is not None and name and name in memo:
            return memo[name]
        image, scale = resize_long_side(image, cfg.image_size, enlarge=False)
        out = matcher.extract(image), scale
        if memo is not None and name:
            while len(memo) >= 64:
                memo.pop(next(iter(memo)))
            memo[name] = out
        return out

    fq, sq = extract(sample.image, sample.name)
    per_ref = {k: [] for k in FEATURE_KEYS}
    for ref in sample.refs:
        fr, sr = extract(ref.image, ref.name)
        m = matcher.match(fq, fr)
        valid = np.asarray(m.valid, bool)
        kq = to_original(np.asarray(m.kq, np.float32), sq)
        kr_net = np.asarray(m.kr, np.float32)
        o2, o3, ov = pad_points(ref.obs_pts2d, ref.obs_pts3d, cfg.max_obs, rng)
        feats = np.asarray(matcher.sample(fr, np.concatenate([kr_net, to_resized(o2, sr)])), np.float16)
        n = len(kr_net)
        vals = {"kq": np.where(valid[:, None], kq, 0), "kr": np.where(valid[:, None], to_original(kr_net, sr), 0),
                "kr_feats": feats[:n], "valid": valid, "obs_pts2d": o2, "obs_pts3d": o3,
                "obs_feats": np.where(ov[:, None], feats[n:], 0).astype(np.float16), "obs_valid": ov,
                "K": np.asarray(ref.K, np.float32), "T": np.asarray(ref.T, np.float32)}
        for k in FEATURE_KEYS:
            per_ref[k].append(vals[k])
    out = {k: np.stack(v) for k, v in per_ref.items()}
    labels = None if sample.depth is not None else triangulated_depth(sample, out["kq"], out["kr"], out["valid"])
    return out | _query_arrays(sample, cfg, labels)


def _patch_projection(dim: int) -> np.ndarray:
    return np.random.default_rng(12345).normal(0, 1 / 7, (49, dim)).astype(np.float32)


def _patch_features(image: np.ndarray, xy: np.ndarray, proj: np.ndarray) -> np.ndarray:
    gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY).astype(np.float32) / 255.0
    off = np.stack(np.meshgrid(np.arange(-3, 4), np.arange(-3, 4)), -1).reshape(-1, 2).astype(np.float32)
    pts = (xy[:, None, :] + off[None]).reshape(-1, 2)
    vals = cv2.remap(gray, pts[:, 0].reshape(-1, 49).astype(np.float32), pts[:, 1].reshape(-1, 49).astype(np.float32),
                     cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT).reshape(len(xy), 49)
    vals = vals - vals.mean(1, keepdims=True)
    f = vals @ proj
    return (f / (np.linalg.norm(f, axis=1, keepdims=True) + 1e-6)).astype(np.float16)


def oracle_featurize(sample: QuerySample, cfg: TrainConfig, rng: np.random.Generator) -> dict:
    """Ground-truth matches with patch features (see module docstring); same arrays as `featurize`."""
    from deviloc_jax.models.pin import CONFIGS

    dim = CONFIGS[cfg.pin].dim_feat
    proj = _patch_projection(dim)
    H, W = sample.depth.shape
    ys, xs = np.nonzero(sample.depth > 0)
    per_ref = {k: [] for k in FEATURE_KEYS}
    Kq, Tq = sample.K.astype(np.float64), sample.T.astype(np.float64)
    for ref in sample.refs:
        pick = rng.choice(len(xs), min(len(xs), 4 * cfg.n_matches), replace=False)
        kq = np.stack([xs[pick], ys[pick]], 1).astype(np.float64)
        d = sample.depth[ys[pick], xs[pick]].astype(np.float64)
        cam = np.concatenate([kq, np.ones((len(kq), 1))], 1) @ np.linalg.inv(Kq).T * d[:, None]
        world = (cam - Tq[:3, 3]) @ Tq[:3, :3]
        rc = world @ ref.T[:3, :3].T.astype(np.float64) + ref.T[:3, 3]
        uv = (rc / rc[:, 2:3]) @ ref.K.T.astype(np.float64)
        rh, rw = ref.image.shape[:2]
        inside = (rc[:, 2] > 0) & (uv[:, 0] >= 0) & (uv[:, 0] <= rw - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= rh - 1)
        kq, kr = kq[inside][: cfg.n_matches], uv[inside, :2][: cfg.n_matches] + rng.normal(0, 0.5, (min(int(inside.sum()), cfg.n_matches), 2))
        n = len(kq)
        valid = np.zeros(cfg.n_matches, bool)
        valid[:n] = True
        kq_p = np.zeros((cfg.n_matches, 2), np.float32)
        kr_p = np.zeros((cfg.n_matches, 2), np.float32)
        kq_p[:n], kr_p[:n] = kq, kr
        o2, o3, ov = pad_points(ref.obs_pts2d, ref.obs_pts3d, cfg.max_obs, rng)
        feats = _patch_features(ref.image, np.concatenate([kr_p, o2]), proj)
        vals = {"kq": kq_p, "kr": kr_p, "kr_feats": np.where(valid[:, None], feats[: cfg.n_matches], 0),
                "valid": valid, "obs_pts2d": o2, "obs_pts3d": o3,
                "obs_feats": np.where(ov[:, None], feats[cfg.n_matches:], 0).astype(np.float16), "obs_valid": ov,
                "K": np.asarray(ref.K, np.float32), "T": np.asarray(ref.T, np.float32)}
        for k in FEATURE_KEYS:
            per_ref[k].append(vals[k])
    return {k: np.stack(v) for k, v in per_ref.items()} | _query_arrays(sample, cfg)


def cache_key(cfg: TrainConfig, split: str) -> str:
    """What a cache's content depends on (sources, matcher, sizes, seeds) -> short hash."""
    fields = ("source", "data", "matcher", "pin", "n_scenes", "n_val_scenes", "scene_views", "image_hw",
              "real_sources", "topk", "random_topk", "n_matches", "max_obs", "min_obs", "image_size", "depth_hw", "seed")
    d = {k: cfg.to_dict()[k] for k in fields} | {"split": split, "format": 1}
    if cfg.source == "posed":
        d |= {"scenes": list(cfg.train_scenes if split == "train" else cfg.val_scenes), "prepared": 1,
              "labels": 1}
    if cfg.matcher_weights:
        d["matcher_weights"] = cfg.matcher_weights
    return hashlib.sha1(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()[:12]


def build_cache(cfg: TrainConfig, split: str, cache_root: Path, datasets_root: Path | None,
                progress: bool = True) -> list[Path]:
    """Featurizes every sample of a split into cache_root/<split>-<key>/NNNNNN.npz (resumable:
    finished files are kept, a half-written one never exists). Returns the file list."""
    from tqdm import tqdm

    out = Path(cache_root) / f"{split}-{cache_key(cfg, split)}"
    done = out / "index.json"
    if done.exists():
        return [out / n for n in json.loads(done.read_text())["files"]]
    out.mkdir(parents=True, exist_ok=True)
    names, samples_of = _sample_source(cfg, split, datasets_root, Path(cache_root))
    matcher = frozen_matcher(cfg)
    files, memo = [], {}
    for i in tqdm(range(len(names)), desc=f"features {split}", disable=not progress):
        f = out / f"{i:06d}.npz"
        if not f.exists():
            rng = np.random.default_rng([cfg.seed, i, 0 if split == "train" else 1])
            atomic_savez(f, **featurize(samples_of(i), matcher, cfg, rng, memo))
        files.append(f)
    atomic_write_text(done, json.dumps({"config": cfg.to_dict(), "names": names,
                                        "files": [f.name for f in files]}, default=str, indent=1))
    return files


def _sample_source(cfg: TrainConfig, split: str, datasets_root: Path | None, cache_root: Path):
    """(names, i -> QuerySample) for a split of cfg.source."""
    from . import sources

    if cfg.source in ("synthetic", "posed"):
        samples = sources.build_samples(cfg, split, datasets_root, cache_root)
        return [s.name for s in samples], samples.__getitem__
    if cfg.source == "megadepth":
        ds, ids = sources.megadepth_samples(cfg, split)
        names = ["/".join(map(str, ds.items[i])) for i in ids]
        return names, lambda i: ds.load(ids[i], np.random.default_rng([cfg.seed, i]))
    raise ValueError(f"unknown source {cfg.source!r}: 'synthetic', 'posed' or 'megadepth'")
