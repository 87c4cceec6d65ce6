"""DeViLoc's 2D-3D step after the matcher: observed-point assignment, PIN, CPA.

For every reference view v, the matcher gives query/reference keypoints
(kq, kr) with reference features; the view's observed (SfM) points come with
their 2D positions, 3D positions and features. A reference keypoint within
qt_size pixels of its nearest observed point takes that point's 3D position
with confidence 1; every other keypoint gets its 3D point from PIN. The
per-view 2D-3D matches (kq, pts3d, conf) of all views are then merged by CPA.

    views = lift_views(pin_params, pin_cfg, kr, kr_feats, valid, obs_pts2d, obs_pts3d,
                       obs_feats, obs_valid, K, T, qt_size=2.0)           # [V, N] per view
    out = infer_2d3d(pin_params, pin_cfg, kq, kr, kr_feats, valid, obs_pts2d, obs_pts3d,
                     obs_feats, obs_valid, K, T, qt_size=2.0, conf_thr=0.1, max_cells=8192)
    out.merged  # CPAResult: what PnP-RANSAC consumes;  out.views: the un-aggregated ViewPoints

Shapes: V views, N matches per view (matcher's n_matches), No observed points
per view, C feature width (PIN's dim_feat). All padded, with validity masks.
"""
from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from deviloc_jax.cpa import CPAResult, cpa
from deviloc_jax.models.pin import PIN, PINConfig
from deviloc_jax.xla_options import jit as xla_jit


def assign_observed(kr, kr_valid, obs_pts2d, obs_pts3d, obs_valid, qt_size: float):
    """Matches reference keypoints to observed points (upstream `get_obs_data`, static shapes).

    A keypoint is observed when its nearest valid observed point is closer than
    qt_size pixels (strictly); it then takes that point's 3D position. Ties in the
    nearest distance go to the lowest observed index. Distances are exact; upstream's torch.cdist
    uses its matmul form for > 25 points, which can differ by ~1e-4 px right at the threshold.
    kr: [Nk, 2] reference keypoints; kr_valid: [Nk] bool.
    obs_pts2d: [No, 2] observed keypoints (same pixels); obs_pts3d: [No, 3]; obs_valid: [No] bool.
    Returns (pts3d [Nk, 3] (0 where not observed), is_observed [Nk] bool).
    """
    diff = kr[:, None, :] - obs_pts2d[None, :, :]
    sq = jnp.where(obs_valid[None, :].astype(bool), jnp.sum(diff * diff, axis=-1), jnp.inf)   # [Nk, No]
    nearest = jnp.argmin(sq, axis=1)                          # one fused pass, [Nk, No] never stored
    d = kr - obs_pts2d[nearest]
    is_observed = kr_valid.astype(bool) & jnp.any(obs_valid) & (jnp.sqrt(jnp.sum(d * d, axis=-1)) < qt_size)
    pts3d = jnp.where(is_observed[:, None], obs_pts3d[nearest], 0.0)
    return pts3d, is_observed


class ViewPoints(NamedTuple):
    """Per-view 2D-3D matches before aggregation (a pytree; leading [V] when batched).

    pts3d: [N, 3] world points of the reference keypoints; conf: [N] (1 for observed
    points, PIN confidence otherwise, 0 on padding); is_observed: [N] bool; valid: [N] bool.
    """

    pts3d: Any
    conf: Any
    is_observed: Any
    valid: Any


def lift_view(pin_params, pin_cfg: PINConfig, kr, kr_feats, valid, obs_pts2d, obs_pts3d, obs_feats,
              obs_valid, K, T, *, qt_size: float, dist=None, softmax_shift: str = "auto") -> ViewPoints:
    """3D points for the reference keypoints of one view (observed assignment + PIN).

    pin_params: PIN params; pin_cfg: its PINConfig.
    kr: [N, 2] reference keypoints (pixels of K); kr_feats: [N, C]; valid: [N] bool.
    obs_pts2d: [No, 2]; obs_pts3d: [No, 3] world; obs_feats: [No, C]; obs_valid: [No] bool.
    K: [3, 3]; T: [4, 4] world-to-camera; qt_size: observed-assignment radius (pixels).
    dist: optional [8] OpenCV distortion of the reference keypoints (PIN only).
    softmax_shift: PIN's (`models.pin.attention`); "max" under vmap.
    Returns ViewPoints.
    """
    valid = valid.astype(bool)
    obs_pts3d_kr, is_obs = assign_observed(kr, valid, obs_pts2d, obs_pts3d, obs_valid, qt_size)
    pin_pts3d, pin_conf = PIN(pin_cfg, softmax_shift=softmax_shift).apply(
        {"params": pin_params}, obs_pts3d, obs_feats, obs_valid, kr, kr_feats, valid & ~is_obs, K, T, dist)
    pts3d = jnp.where(is_obs[:, None], obs_pts3d_kr, pin_pts3d)
    conf = jnp.where(is_obs, 1.0, pin_conf)
    return ViewPoints(pts3d, conf, is_obs, valid)


def lift_views(pin_params, pin_cfg: PINConfig, kr, kr_feats, valid, obs_pts2d, obs_pts3d, obs_feats,
               obs_valid, K, T, *, qt_size: float, dist=None, view_batching: str | None = None) -> ViewPoints:
    """`lift_view` over V views: every array argument gets a leading [V] axis (dist [V, 8]).

    view_batching: "vmap" (all views at once) or "map" (one view after the other, `lax.map`);
      None = "map" on the CPU backend, where it is 1.5-2.2x faster (PIN's attention blocks keep
      their size instead of growing V-fold, docs/benchmarks.md), else "vmap". Same results.
      PIN's softmax shift is "auto" with "map" and "max" with "vmap" (see `models.pin.attention`).
    """
    if view_batching is None:
        view_batching = "map" if jax.default_backend() == "cpu" else "vmap"
    if view_batching not in ("vmap", "map"):
        raise ValueError(f"view_batching must be 'vmap', 'map' or None, got {view_batching!r}")
    xs = (kr, kr_feats, valid, obs_pts2d, obs_pts3d, obs_feats, obs_valid, K, T, dist)   # dist may be None

    def one(x):
        *arrays, d = x
        return lift_view(pin_params, pin_cfg, *arrays, qt_size=qt_size, dist=d,
                         softmax_shift="max" if view_batching == "vmap" else "auto")

    return jax.vmap(one)(xs) if view_batching == "vmap" else jax.lax.map(one, xs)


class Deviloc2D3D(NamedTuple):
    """Output of `infer_2d3d`: merged matches and the per-view matches they came from.

    merged: CPAResult over all V*N matches (query keypoints -> world points).
    views: ViewPoints with leading [V] axis.
    """

    merged: CPAResult
    views: ViewPoints


@xla_jit(preset="attention", static_argnames=("pin_cfg", "qt_size", "conf_thr", "max_cells", "view_batching"))
def infer_2d3d(pin_params, pin_cfg: PINConfig, kq, kr, kr_feats, valid, obs_pts2d, obs_pts3d, obs_feats,
               obs_valid, K, T, dist=None, *, qt_size: float, conf_thr: float | None,
               max_cells: int, view_batching: str | None = None) -> Deviloc2D3D:
    """The whole DeViLoc 2D-3D step after matching, for one query and V reference views (jitted).

    kq: [V, N, 2] query keypoints (query pixels); kr: [V, N, 2] reference keypoints;
    kr_feats: [V, N, C] reference features at kr; valid: [V, N] bool (MatchSet.valid).
    obs_pts2d: [V, No, 2]; obs_pts3d: [V, No, 3]; obs_feats: [V, No, C]; obs_valid: [V, No].
    K: [V, 3, 3]; T: [V, 4, 4]; dist: optional [V, 8] distortion of the reference views.
    qt_size: pixels, used for both the observed assignment and CPA (upstream config qt_size).
    conf_thr: CPA threshold (inference, upstream 0.1); None = training (keep all).
    max_cells: static size of the merged output (>= V * N is always enough).
    view_batching: how the views are lifted, see `lift_views` (None = by backend).
    Returns Deviloc2D3D. `cpa.valid_cells(out.merged)` raises if cells were dropped (never with
    max_cells >= V * N).
    """
    views = lift_views(pin_params, pin_cfg, kr, kr_feats, valid, obs_pts2d, obs_pts3d, obs_feats, obs_valid,
                       K, T, qt_size=qt_size, dist=dist, view_batching=view_batching)
    n = kq.shape[0] * kq.shape[1]
    merged = cpa(kq.reshape(n, 2), views.pts3d.reshape(n, 3), views.conf.reshape(n), views.valid.reshape(n),
                 qt_size=qt_size, conf_thr=conf_thr, max_cells=max_cells)
    return Deviloc2D3D(merged, views)
