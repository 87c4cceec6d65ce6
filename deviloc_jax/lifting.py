"""Lifting: 2D-2D matches of a query against V reference views -> 2D-3D matches.

The steps, each usable alone (shapes: V views, N matches per view, No observed points per
view, C feature width; all padded with validity masks):

  1. observed assignment  `assign_observed` (jit) / `observed_points` (host; alone, the
     hloc-style baseline): a reference keypoint strictly within qt_size px of an observed map
     point takes that point (confidence 1).
  2. multi-view triangulation  `triangulation.triangulate_matches` (host numpy): a query keypoint
     matched into two or more references links reference keypoints whose cameras are known;
     their rays are triangulated and checked (reprojection, ray angle). No query pose, no map points.
  3. PIN  `lift_view` / `lift_views` (jit, vmap or lax.map over views): a depth and a
     confidence for every keypoint from the view's observed points.
  4. CPA  `cpa.cpa`: the 2D-3D matches of all views pooled per s-pixel query cell.

Methods built from them (`METHODS`, what each needs in a `MethodSpec`; `lift_query` runs one on a
query's stacked views):

  "deviloc"        triangulation, then observed assignment where no point triangulates (the
                   more precise kind first, `combine`), then PIN for the rest (keypoints seen
                   in one reference or failing the checks) when those two give fewer than
                   `pin_below` matches, pooled by CPA; PIN's points only fill the CPA cells no
                   observed or triangulated point falls in (default);
  "pin-cpa"        the paper's DeViLoc: observed assignment + PIN + CPA (`infer_2d3d`);
  "pin-only"       observed assignment + PIN, views concatenated, no CPA (paper Model-B);
  "triangulation"  triangulated points only, pooled by CPA;
  "baseline"       observed assignment only (hloc-style, paper Model-A);
  "sparse"         hloc's pipeline on a map triangulated from the matcher's own keypoints:
                   observed assignment by keypoint identity (`lift_by_identity`).

    views = lift_views(pin_params, pin_cfg, kr, kr_feats, valid, obs_pts2d, obs_pts3d,
                       obs_feats, obs_valid, K, T, qt_size=2.0)           # [V, N] per view
    out = infer_2d3d(pin_params, pin_cfg, kq, kr, kr_feats, valid, obs_pts2d, obs_pts3d,
                     obs_feats, obs_valid, K, T, qt_size=2.0, conf_thr=0.1, max_cells=8192)
    tri = triangulation.triangulate_matches(kq, kr, valid, cameras, poses)   # host, [V, N] per match
    lifted = lift_query("deviloc", kq, kr, valid, obs_pts2d, obs_pts3d, obs_valid, cameras, poses,
                        pin=lambda mask: ..., qt_size=4.0, conf_thr=0.1)
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from deviloc_jax.cpa import CPAResult, cpa
from deviloc_jax.models.pin import PIN, PINConfig
from deviloc_jax.triangulation import Triangulated, TriangulationConfig, _local_jacobian, triangulate_matches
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
              obs_valid, K, T, *, qt_size: float, dist=None, softmax_shift: str = "auto",
              chunk: int | None = None) -> ViewPoints:
    """3D points for the reference keypoints of one view (observed assignment + PIN).

    pin_params: PIN params; pin_cfg: its PINConfig.
    kr: [N, 2] reference keypoints (pixels of K); kr_feats: [N, C]; valid: [N] bool.
    obs_pts2d: [No, 2]; obs_pts3d: [No, 3] world; obs_feats: [No, C]; obs_valid: [No] bool.
    K: [3, 3]; T: [4, 4] world-to-camera; qt_size: observed-assignment radius (pixels).
    dist: optional [8] OpenCV distortion of the reference keypoints (PIN only).
    softmax_shift: PIN's (`models.attention.attention`); "max" under vmap.
    chunk: None = PIN on all N keypoints at once. An int: PIN's observed stream once, then its
      keypoint stream on chunks of this many keypoints one after the other (`lax.map`), a chunk
      without a keypoint for PIN skipped (`lax.cond`: padding costs nothing where valid keypoints
      come first). Same results; pays only outside vmap (under vmap both branches run).
    Returns ViewPoints.
    """
    valid = valid.astype(bool)
    obs_pts3d_kr, is_obs = assign_observed(kr, valid, obs_pts2d, obs_pts3d, obs_valid, qt_size)
    pin = PIN(pin_cfg, softmax_shift=softmax_shift)
    variables = {"params": pin_params}
    for_pin = valid & ~is_obs
    n = kr.shape[0]
    if chunk is None or chunk >= n:
        pin_pts3d, pin_conf = pin.apply(variables, obs_pts3d, obs_feats, obs_valid, kr, kr_feats, for_pin, K, T, dist)
    else:
        obs = pin.apply(variables, obs_pts3d, obs_feats, obs_valid, T, method=PIN.observed)
        m = -(-n // chunk)

        def split(x):
            return jnp.pad(x, [(0, m * chunk - n)] + [(0, 0)] * (x.ndim - 1)).reshape((m, chunk) + x.shape[1:])

        def one(x):
            def run():
                return pin.apply(variables, obs, *x, K, T, dist, method=PIN.keypoints)
            return jax.lax.cond(jnp.any(x[2]), run, lambda: _zeros_like_output(run))

        pts, conf = jax.lax.map(one, (split(kr), split(kr_feats), split(for_pin)))
        pin_pts3d, pin_conf = pts.reshape(m * chunk, 3)[:n], conf.reshape(m * chunk)[:n]
    pts3d = jnp.where(is_obs[:, None], obs_pts3d_kr, pin_pts3d)
    conf = jnp.where(is_obs, 1.0, pin_conf)
    return ViewPoints(pts3d, conf, is_obs, valid)


def _zeros_like_output(fn):
    """Zeros shaped like fn()'s output (a pytree), without running it: what PIN and `lift_view` give
    for keypoints that are all invalid."""
    return jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), jax.eval_shape(fn))


# keypoints per PIN chunk of `lift_views`' sequential path: large enough to keep the matmuls
# efficient, small enough that a view's padding is mostly skipped (docs/benchmarks.md)
PIN_CHUNK = 512


def lift_views(pin_params, pin_cfg: PINConfig, kr, kr_feats, valid, obs_pts2d, obs_pts3d, obs_feats,
               obs_valid, K, T, *, qt_size: float, dist=None, view_batching: str | None = None) -> ViewPoints:
    """`lift_view` over V views: every array argument gets a leading [V] axis (dist [V, 8]).

    view_batching: "vmap" (all views at once) or "map" (one view after the other, `lax.map`);
      None = "map" on the CPU backend, where it is 1.5-2.2x faster (PIN's attention blocks keep
      their size instead of growing V-fold, docs/benchmarks.md), else "vmap". Same results.
      PIN's softmax shift is "auto" with "map" and "max" with "vmap" (see `models.attention.attention`).
      "map" also skips views without a valid keypoint and runs PIN in chunks of PIN_CHUNK keypoints,
      skipping chunks of padding (`lift_view`'s chunk).
    """
    if view_batching is None:
        view_batching = "map" if jax.default_backend() == "cpu" else "vmap"
    if view_batching not in ("vmap", "map"):
        raise ValueError(f"view_batching must be 'vmap', 'map' or None, got {view_batching!r}")
    xs = (kr, kr_feats, valid, obs_pts2d, obs_pts3d, obs_feats, obs_valid, K, T, dist)   # dist may be None

    def one(x):
        *arrays, d = x
        if view_batching == "vmap":
            return lift_view(pin_params, pin_cfg, *arrays, qt_size=qt_size, dist=d, softmax_shift="max")

        def run():
            return lift_view(pin_params, pin_cfg, *arrays, qt_size=qt_size, dist=d, chunk=PIN_CHUNK)
        return jax.lax.cond(jnp.any(arrays[2]), run, lambda: _zeros_like_output(run))

    return jax.vmap(one)(xs) if view_batching == "vmap" else jax.lax.map(one, xs)


class Deviloc2D3D(NamedTuple):
    """Output of `infer_2d3d`: merged matches and the per-view matches they came from.

    merged: CPAResult over all V*N matches (query keypoints -> world points).
    views: ViewPoints with leading [V] axis.
    """

    merged: CPAResult
    views: ViewPoints


@xla_jit(options="attention", static_argnames=("pin_cfg", "qt_size", "conf_thr", "max_cells", "view_batching"))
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


# ---------------------------------------------------------------- host-side lifting
def observed_points(kr, valid, o2d, o3d, ovalid, qt_size: float, return_xy: bool = False):
    """Observed assignment on the host (KD-tree), the rule of `assign_observed`: a reference
    keypoint takes its nearest valid observed point when that is strictly closer than qt_size.

    kr: [V, N, 2]; valid: [V, N]; o2d: [V, No, 2]; o3d: [V, No, 3]; ovalid: [V, No].
    Returns (pts3d [V, N, 3] float32, 0 where not observed; is_observed [V, N] bool), and with
    return_xy the observations they snapped onto (xy [V, N, 2] float64, 0 where not observed).
    """
    from scipy.spatial import cKDTree

    V, N = np.shape(valid)
    pts3d = np.zeros((V, N, 3), np.float32)
    xy = np.zeros((V, N, 2))
    is_obs = np.zeros((V, N), bool)
    for v in range(V):
        ov, kv = np.flatnonzero(ovalid[v]), np.flatnonzero(valid[v])
        # the bound is a little looser than qt_size so that the strict rule below decides ties
        dist, idx = cKDTree(np.asarray(o2d[v])[ov]).query(np.asarray(kr[v])[kv],
                                                          distance_upper_bound=qt_size * (1 + 1e-6))
        hit = dist < qt_size
        pts3d[v, kv[hit]] = np.asarray(o3d[v])[ov[idx[hit]]]
        xy[v, kv[hit]] = np.asarray(o2d[v])[ov[idx[hit]]]
        is_obs[v, kv[hit]] = True
    return (pts3d, is_obs, xy) if return_xy else (pts3d, is_obs)


def snapped_query_keypoints(kq, kr, valid, obs_xy, is_obs, k: int = 16):
    """Query keypoints moved to where the observation their reference keypoint snapped onto appears:
    a reference keypoint kr snapped onto an observed point o (`observed_points`) moves its query
    keypoint to kq + (o - kr) J, J the local affine map kr -> kq fitted to the view's k matches
    nearest to kr. The snap alone pairs kq with a point seen up to qt_size px away.

    kq, kr: [V, N, 2]; valid: [V, N]; obs_xy: [V, N, 2], is_obs: [V, N] (`observed_points` with
    return_xy). Returns [V, N, 2] float32, kq where nothing snapped.
    """
    from scipy.spatial import cKDTree

    kq64, kr64 = np.asarray(kq, np.float64), np.asarray(kr, np.float64)
    out = np.array(kq, np.float32, copy=True)
    for v in range(np.shape(valid)[0]):
        kv, a = np.flatnonzero(valid[v]), np.flatnonzero(is_obs[v])
        if len(kv) < 3 or len(a) == 0:
            continue
        sel = kv[cKDTree(kr64[v, kv]).query(kr64[v, a], k=min(k, len(kv)))[1]]          # [A, k]
        J = _local_jacobian(kr64[v][sel], kq64[v][sel])
        out[v, a] = kq64[v, a] + np.einsum("ac,acd->ad", np.asarray(obs_xy[v, a], np.float64) - kr64[v, a], J)
    return out


# Kinds of lifted matches (`combine`), in the order they take precedence.
OBSERVED, TRIANGULATED, INFERRED = 1, 2, 3


def cells_without_geometry(kq, kind, qt_size: float):
    """[...] bool: the INFERRED matches whose CPA query cell (`cpa`'s round(k / s)) holds no
    OBSERVED or TRIANGULATED match; kq [..., 2], kind [...] (`combine`)."""
    kind = np.asarray(kind)
    _, cell = np.unique(np.round(np.asarray(kq) / qt_size).reshape(-1, 2), axis=0, return_inverse=True)
    cell = cell.reshape(kind.shape)
    geometric = (kind == OBSERVED) | (kind == TRIANGULATED)
    return (kind == INFERRED) & ~np.isin(cell, cell[geometric])


def combine(valid, obs_pts3d, is_obs, tri: "Triangulated", pin_pts3d, pin_conf):
    """DeViLoc's per-match choice: a triangulated point, else an observed one, else PIN's.

    Triangulated first: under the true pose they are ~0.8 px from their query keypoints as
    matched, ~0.25 px sub-pixel refined; the observed snaps (a map point within qt_size of the
    reference keypoint) ~2.7-3.5 px (docs/results.md).

    valid: [V, N]; obs_pts3d, is_obs: `observed_points`; tri: `triangulate_matches`;
    pin_pts3d: [V, N, 3], pin_conf: [V, N] PIN's output (read only where neither applies).
    Returns (pts3d [V, N, 3] float32, conf [V, N] float32: 1 for observed and triangulated
    points, PIN's confidence otherwise; kind [V, N] int8: OBSERVED / TRIANGULATED / INFERRED,
    0 on padding).
    """
    valid = np.asarray(valid, bool)
    obs = is_obs & ~tri.ok
    kind = np.where(tri.ok, TRIANGULATED, np.where(obs, OBSERVED, INFERRED)).astype(np.int8) * valid
    pts3d = np.where(tri.ok[..., None], tri.pts3d, np.where(obs[..., None], obs_pts3d, pin_pts3d))
    conf = np.where(obs | tri.ok, 1.0, pin_conf) * valid
    return pts3d.astype(np.float32), conf.astype(np.float32), kind


# A matched reference keypoint coincides with its map observation up to float32 rounding (the
# COLMAP model stores xy + 0.5); distinct keypoints lie >= 1 px apart.
KEYPOINT_IDENTITY_PX = 1e-3


def lift_by_identity(kq, obs3d, is_obs):
    """The 2D-3D matches of method "sparse": each matched reference keypoint that is a map
    observation takes its point, and each (query keypoint, 3D point) pair counts once (a query
    keypoint matched into several views of one point is one correspondence, as in hloc).

    kq: [V, N, 2] query keypoints; obs3d: [V, N, 3], is_obs: [V, N] bool (`observed_points`
    at radius KEYPOINT_IDENTITY_PX). Returns Lifted (confidence 1, kind OBSERVED), in
    first-seen order.
    """
    keep = np.flatnonzero(np.asarray(is_obs).reshape(-1))
    kq = np.asarray(kq, np.float32).reshape(-1, 2)
    obs3d = np.asarray(obs3d, np.float32).reshape(-1, 3)
    rows = np.concatenate([kq[keep], obs3d[keep]], axis=1)
    keep = keep[np.sort(np.unique(rows, axis=0, return_index=True)[1])]
    ones = np.ones(len(keep), np.float32)
    return _unpooled(LiftedMatches(kq[keep], obs3d[keep], ones, np.full(len(keep), OBSERVED, np.int8)))


@dataclass(frozen=True)
class MethodSpec:
    """What a lifting method needs from the rest of the pipeline: the one table every caller reads
    (argparse choices and help, PIN weights, map checks, sub-pixel refinement, the matcher, the map,
    the second pass); `lift_query` runs it.

    name; help: one line for --help. pin: runs PIN (needs its weights, and a matcher with features
    at every keypoint). triangulates: triangulates from the references' cameras (needs no map points
    in a reference). subpixel: the matches' query keypoints are sub-pixel refined (unless turned
    off). matcher: the one matcher it runs with (None: any). sparse_map: runs on the map of the
    same images and poses triangulated from the matcher's own keypoints (`sparse.sparse_map_like`),
    not the map as given. second_pass: a weak or missing pose gets the second pass (`localize.SecondPass`).
    """

    name: str
    help: str
    pin: bool = False
    triangulates: bool = False
    subpixel: bool = True
    matcher: str | None = None
    sparse_map: bool = False
    second_pass: bool = False

    @property
    def needs_observations(self) -> bool:
        """Lifts onto the given map's observed points only: a map without per-image observations gives it nothing."""
        return not self.triangulates and not self.sparse_map


# the first is the default. "baseline" never refines (its snap onto map points discards the query
# keypoint's precision and would only lose the dropped matches), nor does "sparse" (hloc's pipeline
# as users run it)
METHODS: dict[str, MethodSpec] = {s.name: s for s in (
    MethodSpec("deviloc", "multi-view triangulation, else observed map points, PIN for the rest when those are "
               "fewer than --pin-below (cells without either), CPA (default)", pin=True, triangulates=True,
               second_pass=True),
    MethodSpec("pin-cpa", "the paper's observed + PIN + CPA", pin=True),
    MethodSpec("pin-only", "observed + PIN without CPA", pin=True),
    MethodSpec("triangulation", "triangulated points only, CPA", triangulates=True),
    MethodSpec("baseline", "hloc-style snap onto map points", subpixel=False),
    MethodSpec("sparse", "hloc's pipeline, XFeat + LighterGlue keypoints and a map triangulated from them",
               subpixel=False, matcher="xfeat-lg", sparse_map=True),
)}
DEFAULT_METHOD = next(iter(METHODS))
# "deviloc" runs PIN below this many observed + triangulated matches per query (the default of
# LocalizeConfig.pin_below and --pin-below; docs/results.md)
PIN_BELOW = 500


KIND_NAMES = {OBSERVED: "observed", TRIANGULATED: "triangulated", INFERRED: "inferred"}


class LiftedMatches(NamedTuple):
    """Every lifted match of a query before CPA (for diagnostics): kq [M, 2] query keypoints,
    pts3d [M, 3], conf [M], kind [M] int8 (OBSERVED / TRIANGULATED / INFERRED)."""

    kq: np.ndarray
    pts3d: np.ndarray
    conf: np.ndarray
    kind: np.ndarray

    def counts(self) -> dict[str, int]:
        """Matches per kind, by name."""
        return {name: int(np.sum(self.kind == k)) for k, name in KIND_NAMES.items()}


class Lifted(NamedTuple):
    """2D-3D matches of one query, as PnP takes them.

    pts2d: [M, 2] query keypoints; pts3d: [M, 3] world points; conf: [M];
    matches: the LiftedMatches they were pooled from;
    inferred: [M] bool, True where only PIN's points made the match (its CPA cell holds no observed or
      triangulated point): what `localize` gates by the geometric consensus.
    observed: [M] bool, True where an observed map point is in the match (its CPA cell holds one):
      what `localize`'s second pass keeps of a pose whose references are far (no triangulation in it).
    """

    pts2d: np.ndarray
    pts3d: np.ndarray
    conf: np.ndarray
    matches: LiftedMatches
    inferred: np.ndarray
    observed: np.ndarray


def _unpooled(raw: LiftedMatches) -> Lifted:
    """Lifted of matches that go to PnP as they are (no CPA)."""
    return Lifted(raw.kq, raw.pts3d, raw.conf, raw, raw.kind == INFERRED, raw.kind == OBSERVED)


def cell_kinds(kq, conf, kind, qt_size: float, conf_thr: float) -> np.ndarray:
    """[C, INFERRED + 1] bool over the cells `cpa.cpa` makes of matches kq [M, 2], conf [M], kind [M] (the
    kept ones): [c, k] is True where a match of kind k (OBSERVED, TRIANGULATED, INFERRED) falls in cell c.
    Cells in cpa's order (sorted by the quantized x, then y; the matches with conf <= conf_thr left out
    first, as cpa does)."""
    keep = np.asarray(conf) > conf_thr
    q = np.round(np.asarray(kq, np.float32)[keep] / np.float32(qt_size)).astype(np.int32)
    cells, cell = np.unique(q.reshape(-1, 2), axis=0, return_inverse=True)
    out = np.zeros((len(cells), INFERRED + 1), bool)
    out[cell.reshape(-1), np.asarray(kind)[keep]] = True
    return out


def lift_query(method: str, kq, kr, valid, obs_pts2d, obs_pts3d, obs_valid, cameras: Sequence, poses, *,
               pin: Callable | None, qt_size: float, conf_thr: float,
               triangulation: TriangulationConfig = TriangulationConfig(), pin_below: int = 0,
               timings: dict | None = None, snap_affine: bool = False) -> Lifted:
    """Runs lifting method `method` (one of METHODS, module docstring) on one query.

    kq, kr: [V, N, 2]; valid: [V, N]; obs_pts2d: [V, No, 2]; obs_pts3d: [V, No, 3]; obs_valid:
    [V, No]; cameras: the V' <= V reference `maps.Camera`s (views beyond are padding);
    poses: [V', 4, 4] world-to-camera.
    pin: mask [V, N] bool -> (pts3d [V, N, 3], conf [V, N]), PIN's points for the masked
      keypoints (only called by the methods whose MethodSpec.pin is set).
    qt_size: observed radius ("sparse": KEYPOINT_IDENTITY_PX) and CPA cell (px); conf_thr:
      PIN points with conf <= it are dropped.
    pin_below: "deviloc" calls PIN only when observed + triangulated matches number fewer (0: always).
    snap_affine: "deviloc": an observed match's query keypoint moves to where its map point is seen
      (`snapped_query_keypoints`).
    timings: optional dict that gets the seconds of each step added (observed, triangulate, cpa;
      PIN's own are the callable's business).
    Returns Lifted.
    """
    import time

    from deviloc_jax.cpa import aggregate, valid_cells

    if method not in METHODS:
        raise ValueError(f"lifting method must be one of {tuple(METHODS)}, got {method!r}")
    timings = {} if timings is None else timings

    def timed(stage, fn, *args, **kw):
        t0 = time.perf_counter()
        out = fn(*args, **kw)
        timings[stage] = timings.get(stage, 0.0) + time.perf_counter() - t0
        return out

    def pooled(pts3d, conf, keep, kind):
        n = keep.size
        res = timed("cpa", aggregate, kq.reshape(n, 2), pts3d.reshape(n, 3), conf.reshape(n), keep.reshape(n),
                    qt_size=qt_size, conf_thr=conf_thr, max_cells=n)
        raw = LiftedMatches(kq[keep], pts3d[keep], conf[keep], kind[keep])
        pts2d_, pts3d_, conf_ = valid_cells(res)
        holds = cell_kinds(raw.kq, raw.conf, raw.kind, qt_size, conf_thr)
        if len(holds) != len(pts2d_):
            raise AssertionError(f"{len(holds)} cells on the host but {len(pts2d_)} from CPA")
        return Lifted(pts2d_, pts3d_, conf_, raw, ~(holds[:, OBSERVED] | holds[:, TRIANGULATED]), holds[:, OBSERVED])

    kq = np.asarray(kq, np.float32)
    valid = np.asarray(valid, bool)
    if method == "sparse":
        obs3d, is_obs = timed("observed", observed_points, kr, valid, obs_pts2d, obs_pts3d, obs_valid,
                              KEYPOINT_IDENTITY_PX)
        return lift_by_identity(kq, obs3d, is_obs)
    obs3d, is_obs, obs_xy = timed("observed", observed_points, kr, valid, obs_pts2d, obs_pts3d, obs_valid, qt_size,
                                  return_xy=True)
    if method == "baseline":
        ones = np.ones(int(is_obs.sum()), np.float32)
        return _unpooled(LiftedMatches(kq[is_obs], obs3d[is_obs], ones, np.full(len(ones), OBSERVED, np.int8)))
    tri = (timed("triangulate", triangulate_matches, kq, kr, valid, cameras, poses, triangulation)
           if METHODS[method].triangulates else Triangulated.none(valid.shape))
    if method == "triangulation":
        return pooled(tri.pts3d.astype(np.float32), tri.ok.astype(np.float32), tri.ok,
                      np.full(valid.shape, TRIANGULATED, np.int8))
    rest = valid & ~is_obs & ~tri.ok
    if method == "deviloc" and pin_below and int((valid & ~rest).sum()) >= pin_below:
        rest = np.zeros_like(rest)          # geometry suffices: no PIN points
    pin3d, pin_conf = pin(rest) if rest.any() else (np.zeros(valid.shape + (3,)), np.zeros(valid.shape))
    pts3d, conf, kind = combine(valid, obs3d, is_obs, tri, pin3d, pin_conf)
    if method == "deviloc" and snap_affine:
        snapped = timed("observed", snapped_query_keypoints, kq, kr, valid, obs_xy, is_obs)
        kq = np.where((kind == OBSERVED)[..., None], snapped, kq)
    if method == "pin-only":
        keep = valid & (conf > conf_thr)
        return _unpooled(LiftedMatches(kq[keep], pts3d[keep], conf[keep], kind[keep]))
    if method == "deviloc":   # PIN's points (where it ran) only fill cells no map or triangulated point takes
        return pooled(pts3d, conf, valid & ((kind != INFERRED) | (rest & cells_without_geometry(kq, kind, qt_size))),
                      kind)
    return pooled(pts3d, conf, valid, kind)
