"""Multi-view triangulation of a query's matches from the reference cameras (host numpy).

`triangulate_matches`: each reference view's matched query keypoints are anchors; a query keypoint
of another reference within `link_px` of an anchor is the same query point, and its reference
keypoint, moved to the anchor's query position along the local affine map kq -> kr
(`_local_jacobian`), adds that reference's ray. The rays (distortion honoured) are triangulated
linearly and refined by Gauss-Newton (`triangulate_rays`); while a point's worst reprojection error
exceeds `max_reproj_px`, its worst reference drops (down to `min_views`); a point is kept when its
rays span at least `min_angle_deg`. No query pose, no map points.

    tri = triangulate_matches(kq, kr, valid, cameras, poses)             # [V, N] per match
    X = triangulate_rays(rays, P, use, refine_iters)                      # [A, 3], rays already linked
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple, Sequence

import numpy as np


@dataclass(frozen=True)
class TriangulationConfig:
    """link_px: query keypoints of two references closer than this are the same query point.
    affine_k: matches the local affine map kq -> kr that moves a linked keypoint is fitted to.
    max_reproj_px: largest reprojection error in any reference used (pixels).
    min_angle_deg: smallest largest angle between the rays of a point.
    refine_iters: Gauss-Newton steps on the reprojection error after the DLT.
    min_views: fewest views a point keeps (2; training labels with the query ray ask for 3)."""

    link_px: float = 4.0
    affine_k: int = 16
    max_reproj_px: float = 2.0
    min_angle_deg: float = 2.0
    refine_iters: int = 3
    min_views: int = 2

    def __post_init__(self):
        if not (self.link_px > 0 and self.max_reproj_px > 0 and self.min_angle_deg >= 0):
            raise ValueError(f"TriangulationConfig needs link_px > 0, max_reproj_px > 0, min_angle_deg >= 0: {self}")
        if self.affine_k < 3:
            raise ValueError(f"affine_k must be >= 3 (an affine map has 6 unknowns), got {self.affine_k}")


class Triangulated(NamedTuple):
    """Per match of a [V, N] MatchSet stack.

    pts3d: [V, N, 3] float64 world points (0 where not ok).
    ok: [V, N] bool, the point passed every check.
    n_views: [V, N] int, references whose rays made the point (0 where not ok).
    reproj_px: [V, N] largest reprojection error over those references (inf where not ok).
    """

    pts3d: np.ndarray
    ok: np.ndarray
    n_views: np.ndarray
    reproj_px: np.ndarray

    @classmethod
    def none(cls, shape) -> "Triangulated":
        """No point triangulated, for matches of `shape` ([V, N])."""
        return cls(np.zeros(tuple(shape) + (3,)), np.zeros(shape, bool), np.zeros(shape, np.int64), np.full(shape, np.inf))


def _local_jacobian(src, dst, w=None, xp=np, axis=1):
    """Linear part of the least-squares affine map src -> dst of each neighbourhood.

    src, dst: [..., 2] neighbour positions (e.g. [A, k, 2]), the neighbours along `axis`;
    w: optional weights, their shape without the last axis (default 1); xp: the array module
    (numpy, or jax.numpy inside a jitted function). Returns J (the shape without `axis` and
    the last axis, then [2, 2], e.g. [A, 2, 2]) with dst - mean(dst) ~ (src - mean(src)) @ J,
    means weighted. A tiny ridge keeps collinear neighbourhoods finite.
    """
    w = xp.ones(src.shape[:-1], src.dtype) if w is None else w
    w = w / xp.maximum(w.sum(axis, keepdims=True), 1e-12)
    x0, x1, y0, y1 = (t - (w * t).sum(axis, keepdims=True) for t in (src[..., 0], src[..., 1], dst[..., 0], dst[..., 1]))
    # the 2 x 2 normal equations and their solution entry by entry (numpy's batched einsum and
    # solve, and XLA's batched dots, are several times slower at this size)
    wx0, wx1 = w * x0, w * x1
    ridge = 1e-6 / src.shape[axis]
    a, b, d = (wx0 * x0).sum(axis) + ridge, (wx0 * x1).sum(axis), (wx1 * x1).sum(axis) + ridge
    b00, b01, b10, b11 = ((wx * y).sum(axis) for wx in (wx0, wx1) for y in (y0, y1))
    det = a * d - b * b                        # J = [[d, -b], [-b, a]] / det @ [[b00, b01], [b10, b11]]
    return xp.stack([xp.stack([d * b00 - b * b10, d * b01 - b * b11], -1),
                     xp.stack([a * b10 - b * b00, a * b11 - b * b01], -1)], -2) / det[..., None, None]


def triangulate_rays(rays, P, use, refine_iters: int):
    """Multi-view linear triangulation + Gauss-Newton on normalised-plane residuals.

    rays: [A, V, 2] normalised image coordinates; P: [V, 3, 4] world-to-camera [R | t];
    use: [A, V] bool, at least 2 views per row. Returns X [A, 3].
    """
    x, y = rays[..., 0:1], rays[..., 1:2]
    rows = np.concatenate([x * P[None, :, 2] - P[None, :, 0], y * P[None, :, 2] - P[None, :, 1]], axis=1)
    w = np.concatenate([use, use], axis=1)[..., None]
    rows = rows * w                                                               # [A, 2V, 4]
    rows /= np.linalg.norm(rows, axis=-1, keepdims=True) + 1e-300
    # rows . (X, 1) = 0 in least squares: 3 x 3 normal equations in closed form (a batched
    # SVD of [2V, 4] took ~60 % of the triangulation); Gauss-Newton then minimises the true error
    a, c = rows[..., :3], rows[..., 3]
    H = (a[..., :, None] * a[..., None, :]).sum(1)
    return _gauss_newton(damped_solve(H, -(a * c[..., None]).sum(1)), rays, P, use, refine_iters)


def damped_solve(H, b):
    """H^-1 b for symmetric positive semi-definite H [..., 3, 3] and b [..., 3], never raising.

    Levenberg's damping of 1e-9 of the mean eigenvalue (plus 1e-12) keeps exactly singular
    systems, e.g. the Gauss-Newton matrix of parallel rays, solvable: the step along their null
    direction is then ~0 instead of a LinAlgError. Rows with non-finite entries get 0. In
    closed form (the adjugate; numpy's batched solve of 3 x 3 took 1.5x as long).
    """
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        lam = 1e-9 * np.trace(H, axis1=-2, axis2=-1) / 3 + 1e-12
        Hd = H + lam[..., None, None] * np.eye(3)
        c0, c1, c2 = (np.cross(Hd[..., (i + 1) % 3, :], Hd[..., (i + 2) % 3, :]) for i in range(3))
        adj = np.stack([c0, c1, c2], -1)                     # adj(Hd): columns are row cross products
        det = (Hd[..., 0, :] * c0).sum(-1)
        x = (adj * b[..., None, :]).sum(-1) / det[..., None]
    ok = np.isfinite(x).all(-1, keepdims=True)
    return np.where(ok, x, 0.0)


def _gauss_newton(X, rays, P, use, iters: int):
    """`iters` Gauss-Newton steps on the normalised-plane residuals of points X [A, 3] seen along
    rays [A, V, 2] by the views `use` [A, V] of P [V, 3, 4]. Returns X [A, 3]."""
    R, t = P[:, :, :3], P[:, :, 3]
    for _ in range(iters):
        cam = np.einsum("vij,aj->avi", R, X) + t[None]                           # [A, V, 3]
        z = cam[..., 2:3]
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            res = cam[..., :2] / z - rays                                         # [A, V, 2]
            # d(cam_xy / z)/dX = (R[:2] - (cam_xy / z) R[2]) / z
            J = (R[None, :, :2, :] - (cam[..., :2] / z)[..., None] * R[None, :, 2:3, :]) / z[..., None]
            m = use[..., None, None] & np.isfinite(J)
            J = np.where(m, J, 0.0)
            res = np.where(m[..., 0], res, 0.0)
            H = np.einsum("avki,avkj->aij", J, J)
            g = np.einsum("avki,avk->ai", J, res)
        X = X - damped_solve(H, g)
    return X


def _reprojection(X, rays, P, focal):
    """Per-view reprojection error in pixels ([A, V]) and depths ([A, V])."""
    cam = np.einsum("vij,aj->avi", P[:, :, :3], X) + P[None, :, :, 3]
    z = cam[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        err = np.linalg.norm(cam[..., :2] / z[..., None] - rays, axis=-1) * focal[None]
    return np.where(np.isfinite(err), err, np.inf), z


def _max_ray_angle(X, centres, use):
    """Largest angle (deg) between the rays from the used camera centres to X. X [A, 3]."""
    d = X[:, None, :] - centres[None]                                              # [A, V, 3]
    d /= np.linalg.norm(d, axis=-1, keepdims=True) + 1e-300
    cos = np.einsum("avi,awi->avw", d, d)
    pair = use[:, :, None] & use[:, None, :]
    cos = np.where(pair, cos, 1.0)
    return np.degrees(np.arccos(np.clip(cos.min(axis=(1, 2)), -1.0, 1.0)))


def triangulate_matches(kq, kr, valid, cameras: Sequence, poses, cfg: TriangulationConfig = TriangulationConfig(),
                        query=None) -> Triangulated:
    """Triangulates every match of a query from the reference cameras (module docstring).

    kq, kr: [V, N, 2] query / reference keypoints (matcher convention: integer = pixel centre);
    valid: [V, N] bool; cameras: V' <= V reference `maps.Camera`s (COLMAP parameters, distortion
    honoured); poses: [V', 4, 4] world-to-camera of the references.
    Views beyond len(cameras) must be all-invalid padding.
    query: optional (Camera, [4, 4] world-to-camera) of the query, for training labels with
      known query poses: its ray through each anchor's own query keypoint joins every point
      (it is never dropped and counts in n_views).
    Returns Triangulated.
    """
    from scipy.spatial import cKDTree

    kq, kr = np.asarray(kq, np.float64), np.asarray(kr, np.float64)
    valid = np.asarray(valid, bool)
    V, N = valid.shape
    nv = len(cameras)
    if valid[nv:].any():
        raise ValueError(f"{V - nv} views have valid matches but no camera")
    out = Triangulated.none((V, N))
    cams = list(cameras) + ([query[0]] if query is not None else [])
    nc = len(cams)                                   # the query, if given, is column nv
    min_views = max(2, cfg.min_views)
    if nc < min_views:
        return out
    P = np.concatenate([np.asarray(poses, np.float64)[:nv]] + ([np.asarray(query[1], np.float64)[None]]
                                                                if query is not None else []))[:, :3, :]
    centres = -np.einsum("vji,vj->vi", P[:, :, :3], P[:, :, 3])
    focal = np.array([np.sqrt(abs(np.linalg.det(c.K()[:2, :2]))) for c in cams])
    droppable = np.arange(nc) < nv
    idx = [np.flatnonzero(valid[v]) for v in range(nv)]
    trees = [cKDTree(kq[v, i]) if len(i) >= 3 else None for v, i in enumerate(idx)]
    for v in range(nv):
        a = idx[v]
        if len(a) == 0:
            continue
        anchors = kq[v, a]                                                         # [A, 2]
        ref_xy = np.zeros((len(a), nc, 2))
        use = np.zeros((len(a), nc), bool)
        ref_xy[:, v], use[:, v] = kr[v, a], True
        if query is not None:
            ref_xy[:, nv], use[:, nv] = anchors, True
        for u in range(nv):
            if u == v or trees[u] is None:
                continue
            linked = trees[u].query(anchors, k=1)[0] < cfg.link_px
            if not linked.any():
                continue
            # move the linked keypoint to the anchor's query position along the local affine map
            nb = trees[u].query(anchors[linked], k=min(cfg.affine_k, len(idx[u])))[1]
            sel = idx[u][nb]                                                       # [L, k], nearest first
            J = _local_jacobian(kq[u, sel], kr[u, sel])
            near = sel[:, 0]
            ref_xy[linked, u] = kr[u, near] + np.einsum("ac,acd->ad", anchors[linked] - kq[u, near], J)
            use[linked, u] = True
        rays = np.full((len(a), nc, 2), np.nan)
        for u in range(nc):
            m = use[:, u]
            if m.any():
                rays[m, u] = cams[u].cam_from_img(ref_xy[m, u])
        use &= np.isfinite(rays).all(-1)
        rays = np.where(use[..., None], rays, 0.0)
        cand = use.sum(1) >= min_views
        X = np.full((len(a), 3), np.nan)
        worst_err = np.full(len(a), np.inf)
        active = cand.copy()
        for _ in range(nc - 1):                # reference views drop one at a time while > min_views remain
            rows = np.flatnonzero(active)
            if len(rows) == 0:
                break
            X[rows] = triangulate_rays(rays[rows], P, use[rows], cfg.refine_iters)
            e, z = _reprojection(X[rows], rays[rows], P, focal)
            e = np.where(use[rows], np.where(z > 0, e, np.inf), -np.inf)
            worst_err[rows] = e.max(1)
            worst = np.where(droppable[None], e, -np.inf).argmax(1)
            drop = (worst_err[rows] > cfg.max_reproj_px) & (use[rows].sum(1) > min_views)
            use[rows[drop], worst[drop]] = False
            active[:] = False
            active[rows[drop]] = True
        ok = cand & (worst_err <= cfg.max_reproj_px) & np.isfinite(X).all(1)
        ok[ok] = _max_ray_angle(X[ok], centres, use[ok]) >= cfg.min_angle_deg
        out.pts3d[v, a[ok]] = X[ok]
        out.ok[v, a[ok]] = True
        out.n_views[v, a[ok]] = use[ok].sum(1)
        out.reproj_px[v, a[ok]] = worst_err[ok]
    return out
