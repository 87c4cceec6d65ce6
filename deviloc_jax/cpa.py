"""CPA, DeViLoc's Confidence-based Point Aggregation, with static shapes.

The 2D-3D matches of all reference views are grouped by their quantized query
keypoint Q_s(k) = round(k / s) * s (round half to even, as torch.round), and each
group becomes one match: confidence-weighted means of keypoints and 3D points,
and the mean confidence. The arithmetic follows upstream exactly:

    mean_conf = mean(conf);  pts = mean(pts * conf) / (mean_conf + 1e-6)

Cells come out in ascending lexicographic order of the quantized (x, y)
(torch.unique(dim=0, sorted=True)), padded to `max_cells` with a validity mask.
Cells beyond `max_cells` are counted in `n_dropped`, never silently lost:
`aggregate` raises or warns on them.

    res = cpa(pts2d, pts3d, conf, valid, qt_size=2.0, conf_thr=0.1, max_cells=4096)  # jitted
    res = aggregate(..., on_overflow="raise")                                        # checked
    pts2d, pts3d, conf = valid_cells(res)        # numpy rows; raises if cells were dropped
"""
from __future__ import annotations

import warnings
from functools import partial
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .errors import DevilocError


class CPAResult(NamedTuple):
    """Aggregated 2D-3D matches, padded to max_cells (a pytree).

    pts2d: [C, 2] merged query keypoints; pts3d: [C, 3] merged world points;
    conf: [C] mean confidence; valid: [C] bool (first n_cells True);
    n_cells: [] int32 number of cells found (may exceed C);
    n_dropped: [] int32 cells that did not fit in C (0 when everything fitted).
    """

    pts2d: Any
    pts3d: Any
    conf: Any
    valid: Any
    n_cells: Any
    n_dropped: Any


class CPAOverflowError(DevilocError, RuntimeError):
    """More aggregated cells than the static bound max_cells."""


@partial(jax.jit, static_argnames=("qt_size", "conf_thr", "max_cells"))
def cpa(pts2d, pts3d, conf, valid, *, qt_size: float, conf_thr: float | None, max_cells: int) -> CPAResult:
    """Confidence-based point aggregation (jitted; differentiable in pts3d and conf).

    pts2d: [M, 2] query keypoints (pixels); pts3d: [M, 3] world points; conf: [M];
    valid: [M] bool, False on padding.
    qt_size: quantization step s in pixels (upstream qt_size, 2).
    conf_thr: inference threshold, matches with conf <= conf_thr are dropped first;
      None keeps every valid match (training mode).
    max_cells: static size C of the output.
    Returns CPAResult.
    """
    keep = valid.astype(bool)
    if conf_thr is not None:
        keep = keep & (jax.lax.stop_gradient(conf) > conf_thr)
    q = jnp.round(pts2d / qt_size).astype(jnp.int32)   # cell index; same order as round(k/s)*s
    qx = jnp.where(keep, q[:, 0], jnp.iinfo(jnp.int32).max)   # dropped rows sort last
    qy = jnp.where(keep, q[:, 1], 0)
    sx, sy, order = jax.lax.sort((qx, qy, jnp.arange(qx.shape[0])), num_keys=2, is_stable=True)  # x, then y
    skeep = keep[order]
    new_cell = jnp.concatenate([jnp.ones((1,), bool), (sx[1:] != sx[:-1]) | (sy[1:] != sy[:-1])]) & skeep
    cell = jnp.cumsum(new_cell.astype(jnp.int32)) - 1
    n_cells = jnp.sum(new_cell.astype(jnp.int32))
    seg = jnp.where(skeep, cell, max_cells)      # out of range = not summed
    c = conf[order]

    def mean(x):
        total = jax.ops.segment_sum(x, seg, num_segments=max_cells, indices_are_sorted=True)
        return total / count.reshape((-1,) + (1,) * (x.ndim - 1))

    count = jnp.maximum(jax.ops.segment_sum(jnp.ones_like(c), seg, num_segments=max_cells,
                                            indices_are_sorted=True), 1.0)
    mconf = mean(c)
    denom = (mconf + 1e-6)[:, None]
    m2d = mean(pts2d[order] * c[:, None]) / denom
    m3d = mean(pts3d[order] * c[:, None]) / denom
    cell_valid = jnp.arange(max_cells) < n_cells
    return CPAResult(m2d, m3d, mconf, cell_valid, n_cells, jnp.maximum(n_cells - max_cells, 0))


def check_dropped(res: CPAResult, on_overflow: str = "raise") -> CPAResult:
    """Raises CPAOverflowError (on_overflow="raise") or warns ("warn") when res dropped cells."""
    if on_overflow not in ("raise", "warn"):
        raise ValueError(f"on_overflow must be 'raise' or 'warn', got {on_overflow!r}")
    n_dropped = int(res.n_dropped)
    if n_dropped:
        msg = (f"CPA found {int(res.n_cells)} cells but max_cells={res.valid.shape[-1]}: {n_dropped} cells "
               f"dropped; raise max_cells (it must be >= the number of distinct quantized keypoints)")
        if on_overflow == "raise":
            raise CPAOverflowError(msg)
        warnings.warn(msg, RuntimeWarning, stacklevel=3)
    return res


def aggregate(pts2d, pts3d, conf, valid, *, qt_size: float, conf_thr: float | None, max_cells: int,
              on_overflow: str = "raise") -> CPAResult:
    """`cpa` plus `check_dropped`: never returns a result with silently dropped cells."""
    res = cpa(pts2d, pts3d, conf, valid, qt_size=qt_size, conf_thr=conf_thr, max_cells=max_cells)
    return check_dropped(res, on_overflow)


def valid_cells(res: CPAResult, on_overflow: str = "raise") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The valid rows of a CPAResult as numpy: (pts2d [n,2], pts3d [n,3], conf [n]).

    Checks `n_dropped` first (see `check_dropped`).
    """
    check_dropped(res, on_overflow)
    v = np.asarray(res.valid)
    return np.asarray(res.pts2d)[v], np.asarray(res.pts3d)[v], np.asarray(res.conf)[v]
