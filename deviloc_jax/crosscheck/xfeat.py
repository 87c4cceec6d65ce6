"""Cross-check of XFeat / XFeat* against xfeat_pair.npz (original PyTorch, pretrained weights).

Raw network maps (feats, keypoint logits, heatmap of image0) are compared elementwise
within NET_MAP_TOL x the tensor's largest magnitude: against float64 the original's own
float32 error reached 6.7e-6 / 1.7e-6 / 7.6e-6 of that scale over 20 seeded images and weight
perturbations on two CPUs (`crosscheck --live --seeds 20`, docs/crosscheck.md) and the port
stays within 4x it, so port and original may differ by up to 5x it.

Keypoint and match sets are compared as SETS, because the original returns them in an
order that depends on ties and on its padding: a reference entry is "found" when the
port has an entry within 0.05 px (Euclidean in (x, y) for keypoints, in the 4-d
(x0, y0, x1, y1) for matches). A set check passes when >= 99% of the reference entries
are found and the port's count is within 1% of the reference count. `max_abs_err` of a
set check is the largest distance from a reference entry to its nearest port entry.
Scores and descriptors are compared elementwise on the keypoints found.
"""
from __future__ import annotations

import functools
from pathlib import Path

import numpy as np

from deviloc_jax.crosscheck.compare import Check, compare, compare_scaled

FIXTURE = "xfeat_pair.npz"
SET_TOL_PX = 0.05
SET_MIN_FOUND = 0.99
# relative to max |reference|: 5 x the float32 original's largest error against float64 (two CPUs)
NET_MAP_TOL = {"net_feats": 3.4e-5, "net_keypoint_logits": 1e-5, "net_heatmap": 3.9e-5}


def compare_sets(quantity: str, got: np.ndarray, want: np.ndarray, tol: float = SET_TOL_PX) -> tuple[Check, np.ndarray, np.ndarray]:
    """Set comparison of point lists got [N, D], want [M, D].

    Returns (check, found [M] bool, index [M] of the nearest port entry).
    """
    from scipy.spatial import cKDTree

    got, want = np.asarray(got, np.float64), np.asarray(want, np.float64)
    if len(got) == 0 or len(want) == 0:
        ok = len(got) == len(want)
        return (Check(FIXTURE, quantity, 0.0 if ok else float("inf"), 0.0, tol, 0.0, ok,
                      f"{len(got)} entries vs {len(want)} in the reference"),
                np.zeros(len(want), bool), np.zeros(len(want), int))
    dist, idx = cKDTree(got).query(want)
    found = dist <= tol
    frac = float(found.mean())
    count_ok = abs(len(got) - len(want)) <= 0.01 * len(want)
    note = f"{100 * frac:.2f}% of {len(want)} within {tol} px; {len(got)} in the port"
    check = Check(FIXTURE, quantity + " (set)", float(dist.max()), 0.0, tol, 0.0,
                  frac >= SET_MIN_FOUND and count_ok, note)
    return check, found, idx


def check_xfeat_pair(reference_dir: Path) -> list[Check]:
    """All XFeat checks of xfeat_pair.npz, with the PyPI weights (load_xfeat_params)."""
    import jax
    import jax.numpy as jnp

    from deviloc_jax.models import xfeat as X
    from deviloc_jax.xla_options import jit as xla_jit

    ref = np.load(Path(reference_dir) / FIXTURE)
    params = X.load_xfeat_params()
    checks = []

    x = jnp.asarray(ref["net_input"]).transpose(0, 2, 3, 1)
    feats, logits, heat = xla_jit(X._model_apply, options="conv")(params, x)  # as XFeatStarMatcher runs it
    for name, got in (("net_feats", feats), ("net_keypoint_logits", logits), ("net_heatmap", heat)):
        got = np.asarray(got).transpose(0, 3, 1, 2)
        checks.append(compare_scaled(FIXTURE, name, got, ref[name], NET_MAP_TOL[name]))

    # sparse: the fixture ran detectAndCompute(top_k=1024) on 0..255 images
    detect = xla_jit(functools.partial(X.detect_and_compute, top_k=1024), options="conv")
    sparse = []
    for i in (0, 1):
        out = jax.device_get(detect(params, jnp.asarray(ref[f"image{i}"], jnp.float32)))
        v = out.valid
        c, found, idx = compare_sets(f"sparse{i}_keypoints", out.keypoints[v], ref[f"sparse{i}_keypoints"])
        checks.append(c)
        for q, got in (("scores", out.scores[v]), ("descriptors", out.descriptors[v])):
            checks.append(compare(FIXTURE, f"sparse{i}_{q} (found keypoints)", got[idx[found]],
                                  ref[f"sparse{i}_{q}"][found]))
        sparse.append(out)
    m01, _, mutual = jax.device_get(jax.jit(X.mutual_nn)(sparse[0].descriptors, sparse[1].descriptors,
                                                         sparse[0].valid, sparse[1].valid))
    pairs = np.concatenate([sparse[0].keypoints[mutual], sparse[1].keypoints[m01[mutual]]], axis=1)
    want = np.concatenate([ref["match_xfeat_mkpts0"], ref["match_xfeat_mkpts1"]], axis=1)
    checks.append(compare_sets("match_xfeat", pairs, want)[0])

    # XFeat*: match_xfeat_star(top_k=4000) on numpy images, i.e. 0..1 after parse_input
    dense = xla_jit(functools.partial(X.dense_features, top_k=4000), options="conv")
    d0, d1 = (dense(params, jnp.asarray(ref[f"image{i}"], jnp.float32) / 255.0) for i in (0, 1))
    m = jax.device_get(jax.jit(X.star_match)(params, d0, d1))
    pairs = np.concatenate([m.kpts0[m.valid], m.kpts1[m.valid]], axis=1)
    want = np.concatenate([ref["match_xfeat_star_mkpts0"], ref["match_xfeat_star_mkpts1"]], axis=1)
    checks.append(compare_sets("match_xfeat_star", pairs, want)[0])
    return checks
