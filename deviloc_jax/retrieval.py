"""Reference retrieval: hloc pairs files, pairs from poses, global descriptors.

Pairs are `dict[query_name, list[ref_name]]`, best reference first (the order of an
hloc pairs file `query ref` per line).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .cameras import camera_center

from .atomic import atomic_write_text


def read_pairs(path) -> dict[str, list[str]]:
    """hloc pairs file -> query -> references in file order (duplicates dropped)."""
    pairs: dict[str, list[str]] = {}
    for k, line in enumerate(Path(path).read_text().splitlines(), 1):
        elems = line.split()
        if not elems or elems[0].startswith("#"):
            continue
        if len(elems) != 2:
            raise ValueError(f"{path}:{k}: expected 'query reference', got {line!r}")
        refs = pairs.setdefault(elems[0], [])
        if elems[1] not in refs:
            refs.append(elems[1])
    return pairs


def write_pairs(path, pairs: dict[str, list[str]]) -> None:
    """Writes an hloc pairs file atomically."""
    atomic_write_text(path, "".join(f"{q} {r}\n" for q, refs in pairs.items() for r in refs))


def _centre_and_axis(T):
    T = np.asarray(T, np.float64)
    return camera_center(T), T[2, :3]  # centre, optical axis in world (row 3 of R)


def pairs_from_poses(query_poses: dict[str, np.ndarray], ref_poses: dict[str, np.ndarray], k: int,
                     max_angle_deg: float = 60.0, exclude_self: bool = True) -> dict[str, list[str]]:
    """The k references with the closest camera centres whose optical axes are within
    max_angle_deg of the query's. Poses: name -> [4,4] world-to-camera."""
    ref_names = list(ref_poses)
    if not ref_names:
        raise ValueError("pairs_from_poses: no reference poses")
    rc, ra = map(np.array, zip(*(_centre_and_axis(ref_poses[n]) for n in ref_names)))
    pairs = {}
    for q, T in query_poses.items():
        c, a = _centre_and_axis(T)
        dist = np.linalg.norm(rc - c, axis=1)
        angle = np.degrees(np.arccos(np.clip(ra @ a, -1, 1)))
        ok = angle <= max_angle_deg
        if exclude_self:
            ok &= np.array([n != q for n in ref_names])
        order = [i for i in np.argsort(dist, kind="stable") if ok[i]]
        pairs[q] = [ref_names[i] for i in order[:k]]
    return pairs


def global_descriptor(feats_dense: np.ndarray) -> np.ndarray:
    """Generalised-mean (p=3) pooled, L2-normalised global descriptor of dense features.

    feats_dense: [h, w, C] (or [n, C]) local descriptors of one image. Returns [C] float32.
    Signed features are pooled as sign-preserving power means.
    """
    f = np.asarray(feats_dense, np.float64).reshape(-1, feats_dense.shape[-1])
    f = f / (np.linalg.norm(f, axis=1, keepdims=True) + 1e-8)
    p = 3.0
    g = np.mean(np.sign(f) * np.abs(f) ** p, axis=0)
    g = np.sign(g) * np.abs(g) ** (1 / p)
    return (g / (np.linalg.norm(g) + 1e-12)).astype(np.float32)


def pairs_from_descriptors(query_desc: dict[str, np.ndarray], ref_desc: dict[str, np.ndarray], k: int,
                           exclude_self: bool = True) -> dict[str, list[str]]:
    """The k references with the highest cosine similarity of global descriptors [C]."""
    ref_names = list(ref_desc)
    R = np.stack([ref_desc[n] for n in ref_names])
    pairs = {}
    for q, d in query_desc.items():
        sim = R @ d
        order = np.argsort(-sim, kind="stable")
        pairs[q] = [ref_names[i] for i in order if not (exclude_self and ref_names[i] == q)][:k]
    return pairs


def retrieval_recall(pairs: dict[str, list[str]], truth: dict[str, list[str]]) -> float:
    """Mean fraction of each query's `truth` references found in its retrieved list."""
    vals = [len(set(pairs.get(q, [])) & set(t)) / len(t) for q, t in truth.items() if t]
    if not vals:
        raise ValueError("retrieval_recall: empty ground-truth pairs")
    return float(np.mean(vals))


def dense_map(feats) -> np.ndarray:
    """The dense descriptor map inside a matcher's features: XFeat* `desc_map` [h, w, 64] or
    TopicFM `fine` [h, w, 128]."""
    if hasattr(feats, "desc_map"):
        return np.asarray(feats.desc_map)
    if isinstance(feats, dict) and "fine" in feats:
        return np.asarray(feats["fine"])
    raise TypeError(f"no dense descriptor map in features of type {type(feats).__name__}")


def pairs_from_matcher(matcher, query_images: dict, ref_images: dict, k: int, read_image=None) -> dict[str, list[str]]:
    """Global-descriptor retrieval from the matcher's own dense features (GeM-pooled).

    query_images, ref_images: name -> image path. On the shared Strecha scenes (odd images vs
    even ones, XFeat* at 768 px) the top-1 retrieved reference is a pose neighbour of the
    query for every query; see docs/results.md for recalls.
    """
    from .images import read_rgb

    read_image = read_image or getattr(matcher, "read_image", read_rgb)
    desc = lambda imgs: {n: global_descriptor(dense_map(matcher.extract(read_image(p)))) for n, p in imgs.items()}
    return pairs_from_descriptors(desc(query_images), desc(ref_images), k)
