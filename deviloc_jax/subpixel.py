"""Sub-pixel refinement of the query keypoints of 2D-2D matches (Lucas-Kanade on image patches).

A semi-dense matcher's query keypoints sit about half a pixel (Sampson distance under the true
pose) from where their reference keypoints really are; every 3D point lifted from them inherits
that. For each match, the template is the reference around kr warped onto the query's pixel grid
by the local affine map of the pair (from the match's neighbours), and an inverse-compositional
Lucas-Kanade moves kq (translation only) until the zero-mean, unit-variance patches agree. Matches whose patches still disagree (ZNCC <= min_zncc) or that moved too far are
dropped: they are the ones whose keypoints the matcher placed worst (docs/results.md).

    refiner = SubpixelRefiner(SubpixelConfig(), image_size=1536)
    m = refiner(query_grey, ref_grey, matchset)       # MatchSet, refined and compacted

Images are refined at the matcher's resolution (`image_size`, long side; `pixels.resize_long_side`)
and keypoints map back to the full-resolution pixel grid (`pixels.to_original`).
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from .matching import MatchSet
from .pixels import resize_long_side, to_original, to_resized

# matches per Lucas-Kanade call: every pair of image shapes compiles once, whatever its match count
CHUNK = 1024


@dataclass(frozen=True)
class SubpixelConfig:
    """half: patch half-size (the patch is 2 half + 1 pixels square, at the matcher's resolution).
    iters: Lucas-Kanade steps (each clipped to 1 px).
    neighbours: matches (the match itself included) that fit each match's local affine map.
    min_zncc: a match is kept only if its patches' normalised cross-correlation ends above this.
    max_shift_px: ... and its query keypoint moved less than this (matcher-resolution pixels).
    min_kept: a pair whose check keeps fewer than this many matches keeps the others too, as matched (not
      refined), after the refined ones: on hard pairs (night against day, blur) the patches disagree for
      good matches as well, and dropping them left too little to lift; where enough pass, the rejected
      ones only cost precision (docs/results.md, "Hard queries").
    """

    half: int = 4
    iters: int = 5
    neighbours: int = 16
    min_zncc: float = 0.8
    max_shift_px: float = 2.0
    min_kept: int = 100

    def __post_init__(self):
        if not (self.half >= 1 and self.iters >= 1 and self.neighbours >= 3 and -1 <= self.min_zncc < 1
                and self.max_shift_px > 0 and self.min_kept >= 0):
            raise ValueError("SubpixelConfig needs half >= 1, iters >= 1, neighbours >= 3 (an affine map), "
                             f"-1 <= min_zncc < 1, max_shift_px > 0, min_kept >= 0: {self}")


def grey(image: np.ndarray, image_size: int | None) -> tuple[np.ndarray, np.ndarray]:
    """The float32 grey image [h, w] Lucas-Kanade works on (long side image_size, None: as is)
    and scale [2] (x, y) = full-resolution / its pixels."""
    import cv2

    g = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
    scale = np.ones(2, np.float32)
    if image_size is not None:
        g, scale = resize_long_side(g, image_size, enlarge=False)
    return np.asarray(g, np.float32) / 255.0, scale


def neighbours(kr: np.ndarray, k: int) -> np.ndarray:
    """Indices [M, min(k, M)] of each match's k nearest matches in the reference (itself
    included). kr: [M, 2] reference keypoints."""
    from scipy.spatial import cKDTree

    return cKDTree(kr).query(kr, k=min(k, len(kr)), workers=-1)[1]


def _median0(x):
    """Median over axis 0 of x [k, M], from ranks (XLA sorts many short columns slowly)."""
    k, i = x.shape[0], jnp.arange(x.shape[0])
    # before[a, b]: x[b] comes before x[a] (ties by index, so the ranks are a permutation)
    before = (x[None] < x[:, None]) | ((x[None] == x[:, None]) & (i[None, :, None] < i[:, None, None]))
    rank = before.sum(1)
    mid = (rank == (k - 1) // 2) | (rank == k // 2)
    return (x * mid).sum(0) / mid.sum(0)


def local_affine(src, dst):
    """Linear part J [M, 2, 2] of each match's local affine map reference -> query, fitted to
    its neighbours: (q - q0) ~ (r - r0) @ J, the neighbours off the fit by more than
    max(1 px, 3 x the median) left out. In jax.numpy (jit it).

    src, dst: [k, M, 2] the neighbours' reference and query keypoints, neighbour-major
    (`neighbours` transposed; k >= 3).
    """
    from .triangulation import _local_jacobian

    # about each match's first neighbour: small numbers, so float32 keeps the fit's precision
    src, dst = src - src[:1], dst - dst[:1]
    w = jnp.ones(src.shape[:2], src.dtype)
    for _ in range(2):          # refits without the neighbours the map does not explain (wrong matches)
        J = _local_jacobian(src, dst, w, jnp, axis=0)                                # [M, 2, 2]
        c_src = (w[..., None] * src).sum(0, keepdims=True) / w.sum(0)[None, :, None]
        c_dst = (w[..., None] * dst).sum(0, keepdims=True) / w.sum(0)[None, :, None]
        off = src - c_src
        res = jnp.linalg.norm(dst - c_dst - off[..., :1] * J[None, :, 0] - off[..., 1:] * J[None, :, 1], axis=-1)
        w = (res <= jnp.maximum(1.0, 3 * _median0(res)[None])).astype(src.dtype)
    return _local_jacobian(src, dst, w, jnp, axis=0)


def _bilinear(img, xy):
    """img [h, w, c] at xy [..., 2] (x, y; integer = pixel centre) -> [..., c], and whether inside [...]."""
    h, w = img.shape[:2]
    x, y = xy[..., 0], xy[..., 1]
    inside = (x >= 0) & (y >= 0) & (x <= w - 1) & (y <= h - 1)
    x0 = jnp.clip(jnp.floor(x), 0, w - 2)
    y0 = jnp.clip(jnp.floor(y), 0, h - 2)
    fx, fy = (x - x0)[..., None], (y - y0)[..., None]
    flat = img.reshape(h * w, -1)
    i = y0.astype(jnp.int32) * w + x0.astype(jnp.int32)           # flat: a 1-D gather is faster in XLA
    v = ((1 - fy) * ((1 - fx) * flat[i] + fx * flat[i + 1])
         + fy * ((1 - fx) * flat[i + w] + fx * flat[i + w + 1]))
    return v, inside


def _patches(img, centre, half: int):
    """img [h, w] on the (2 half + 1)^2 grid around each centre [M, 2] (x, y), one window copy
    per patch (the grid shares one fractional offset, so no per-sample gather):
    [M, (2 half + 1)^2] (row-major, x fastest) and whether the window lies inside [M]."""
    h, w = img.shape
    size = 2 * half + 2
    base = jnp.floor(centre)
    f = centre - base
    start = base.astype(jnp.int32) - half                                            # [M, 2] (x, y)
    inside = (start >= 0).all(-1) & (start[:, 0] <= w - size) & (start[:, 1] <= h - size)
    win = jax.vmap(lambda s: jax.lax.dynamic_slice(img, (s[1], s[0]), (size, size)))(start)
    fx, fy = f[:, 0, None, None], f[:, 1, None, None]
    v = ((1 - fy) * ((1 - fx) * win[:, :-1, :-1] + fx * win[:, :-1, 1:])
         + fy * ((1 - fx) * win[:, 1:, :-1] + fx * win[:, 1:, 1:]))
    return v.reshape(len(centre), -1), inside


def _inv2(A):
    """Inverses of 2 x 2 matrices [..., 2, 2] in closed form (a small graph, no LAPACK call)."""
    a, b, c, d = A[..., 0, 0], A[..., 0, 1], A[..., 1, 0], A[..., 1, 1]
    return jnp.stack([jnp.stack([d, -b], -1), jnp.stack([-c, a], -1)], -2) / (a * d - b * c)[..., None, None]


def _normalise(p):
    """Zero mean, unit variance over the last axis, and 1 / std [..., 1]."""
    p = p - p.mean(-1, keepdims=True)
    inv = 1.0 / jnp.sqrt((p * p).mean(-1, keepdims=True) + 1e-12)
    return p * inv, inv


@jax.jit
def reference_texture(ir):
    """What Lucas-Kanade's templates are sampled from: the reference grey image ir [h, w] with
    its Sobel / 8 gradients, [h, w, 3] (intensity, d/dx, d/dy; one gather reads all three)."""
    pad = jnp.pad(ir, 1, mode="edge")
    sx = (pad[:-2, 2:] + 2 * pad[1:-1, 2:] + pad[2:, 2:] - pad[:-2, :-2] - 2 * pad[1:-1, :-2] - pad[2:, :-2]) / 8
    sy = (pad[2:, :-2] + 2 * pad[2:, 1:-1] + pad[2:, 2:] - pad[:-2, :-2] - 2 * pad[:-2, 1:-1] - pad[:-2, 2:]) / 8
    return jnp.stack([ir, sx, sy], -1)


@partial(jax.jit, static_argnames=("half", "iters"))
def lucas_kanade(iq, tex, kq, kr, J, valid, *, half: int, iters: int):
    """Inverse-compositional Lucas-Kanade of query keypoints (translation; fixed local affine).

    The query patch is the (2 half + 1)^2 pixel grid around kq + shift; the template is the
    reference warped onto it by the local affine map (sampled once, at kr + offset @ J^-1).
    iq [hq, wq]: float32 grey query image; tex [hr, wr, 3]: `reference_texture` of the
    reference's (computed once per pair, not per chunk of matches); kq, kr [M, 2] keypoints in
    their pixels (integer = pixel centre); J [M, 2, 2] local affine maps (query offset =
    reference offset @ J); valid [M] bool (padding: its output is unused and changes nothing else).
    Returns shift [M, 2] (add to kq), zncc [M] (patch agreement at the end, in [-1, 1]) and
    inside [M] bool (every sample of both patches fell inside the images).
    """
    # (products of tiny matrices written out entry by entry: XLA's batched dots of 2 x 2 are slow on CPUs)
    r = jnp.arange(-half, half + 1, dtype=jnp.float32)
    d = jnp.stack(jnp.meshgrid(r, r, indexing="xy"), -1).reshape(-1, 2)              # [P, 2]
    Jinv = _inv2(jnp.where(valid[:, None, None], J, jnp.eye(2)[None]))
    tpos = kr[:, None, :] + d[None, :, :1] * Jinv[:, None, 0] + d[None, :, 1:] * Jinv[:, None, 1]   # [M, P, 2]
    tg, t_in = _bilinear(tex, tpos)
    tn, inv = _normalise(tg[..., 0])
    # the patches are zero-mean: so is what a shift changes in them (else H is too big, steps short)
    g = tg[..., 1:]
    g = (g - g.mean(1, keepdims=True)) * inv[..., None]                              # [M, P, 2]
    # d/d(query offset) of the reference at kr + offset @ J^-1
    sd = Jinv[:, None, :, 0] * g[..., :1] + Jinv[:, None, :, 1] * g[..., 1:]          # [M, P, 2]
    sxx, sxy, syy = ((sd[..., 0] * sd[..., 0]).sum(1), (sd[..., 0] * sd[..., 1]).sum(1),
                     (sd[..., 1] * sd[..., 1]).sum(1))
    Hinv = _inv2(jnp.stack([jnp.stack([sxx, sxy], -1), jnp.stack([sxy, syy], -1)], -2) + 1e-9 * jnp.eye(2)[None])

    def step(u, _):
        s, _ = _patches(iq, kq + u, half)
        sn, _ = _normalise(s)
        e = sn - tn
        bx, by = (sd[..., 0] * e).sum(1), (sd[..., 1] * e).sum(1)
        delta = Hinv[..., 0] * bx[:, None] + Hinv[..., 1] * by[:, None]
        norm = jnp.linalg.norm(delta, axis=-1, keepdims=True)
        return u - delta * jnp.minimum(1.0, 1.0 / jnp.maximum(norm, 1e-12)), None

    u, _ = jax.lax.scan(step, jnp.zeros_like(kq), None, length=iters)
    ok = valid & jnp.all(jnp.isfinite(u), -1)
    u = jnp.where(ok[:, None], u, 0.0)
    s, q_in = _patches(iq, kq + u, half)
    sn, _ = _normalise(s)
    zncc = (sn * tn).mean(-1)
    ok &= jnp.isfinite(zncc)
    return jnp.where(ok[:, None], u, 0.0), jnp.where(ok, zncc, -1.0), ok & t_in.all(-1) & q_in


@partial(jax.jit, static_argnames=("half", "iters"))
def refine_chunk(iq, tex, kq, kr, start, nb, valid, *, half: int, iters: int):
    """`lucas_kanade` of a chunk of a pair's matches, their local affine maps fitted on the way.

    kq, kr [N, 2]: all the pair's matches (query / reference keypoints); start: the chunk's
    first row; nb [C, k] int: the chunk's `neighbours` (rows of kq, kr); valid [C] bool.
    iq, tex, half, iters as in `lucas_kanade`. Returns its (shift, zncc, inside), [C] each.
    """
    C = nb.shape[0]
    J = local_affine(kr[nb.T], kq[nb.T])
    return lucas_kanade(iq, tex, jax.lax.dynamic_slice_in_dim(kq, start, C), jax.lax.dynamic_slice_in_dim(kr, start, C),
                        J, valid, half=half, iters=iters)


class SubpixelRefiner:
    """Refines the query keypoints of MatchSets (see the module docstring).

    cfg: SubpixelConfig. image_size: the matcher's long side (None: full resolution).
    Call with the query's and the reference's `grey` images (with their scales) and a MatchSet
    [N]: returns a MatchSet [N] whose first entries are the kept matches (query keypoints
    refined, reference keypoints, confidences as they were) and the rest invalid padding.
    Pairs with fewer than cfg.neighbours valid matches come back unchanged (no local map).
    """

    def __init__(self, cfg: SubpixelConfig, image_size: int | None):
        self.cfg, self.image_size = cfg, image_size

    def __call__(self, q: tuple[np.ndarray, np.ndarray], r: tuple[np.ndarray, np.ndarray], m: MatchSet) -> MatchSet:
        (iq, sq), (ir, sr) = q, r
        valid = np.asarray(m.valid, bool)
        idx = np.flatnonzero(valid)
        if len(idx) < self.cfg.neighbours:
            return m
        # full-resolution pixel centres -> the refinement images' pixel centres
        kq = to_resized(np.asarray(m.kq, np.float64)[idx], sq)
        kr = to_resized(np.asarray(m.kr, np.float64)[idx], sr)
        nb = neighbours(kr, self.cfg.neighbours)
        # shapes depend on the MatchSet's size only: one compile per pair of image shapes
        C = min(len(m.valid), CHUNK)
        n = -(-len(m.valid) // C) * C
        chunks = -(-len(idx) // C)
        nb = np.concatenate([nb, np.zeros((chunks * C - len(nb), nb.shape[1]), nb.dtype)]).astype(np.int32)
        full = lambda a: np.concatenate([a, np.zeros((n - len(a), 2))]).astype(np.float32)  # noqa: E731
        kq_, kr_, iq = full(kq), full(kr), jnp.asarray(iq)
        tex = reference_texture(ir)
        out = [refine_chunk(iq, tex, kq_, kr_, i, nb[i:i + C], np.arange(i, i + C) < len(idx),
                            half=self.cfg.half, iters=self.cfg.iters) for i in range(0, chunks * C, C)]
        shift, zncc, inside = (np.concatenate([np.asarray(o[j]) for o in out])[:len(idx)] for j in range(3))
        keep = inside & (zncc > self.cfg.min_zncc) & (np.linalg.norm(shift, axis=-1) < self.cfg.max_shift_px)
        sel = idx[keep]
        out_q = np.zeros_like(np.asarray(m.kq))
        out_r = np.zeros_like(np.asarray(m.kr))
        out_c = np.zeros_like(np.asarray(m.conf))
        out_v = np.zeros_like(np.asarray(m.valid))
        k = len(sel)
        out_q[:k] = to_original(kq[keep] + shift[keep], sq)
        out_r[:k], out_c[:k], out_v[:k] = np.asarray(m.kr)[sel], np.asarray(m.conf)[sel], True
        if k < self.cfg.min_kept:       # a hard pair: the rest stay as matched
            rest = idx[~keep]
            j = k + len(rest)
            out_q[k:j], out_r[k:j] = np.asarray(m.kq)[rest], np.asarray(m.kr)[rest]
            out_c[k:j], out_v[k:j] = np.asarray(m.conf)[rest], True
        return MatchSet(out_q, out_r, out_c, out_v)
