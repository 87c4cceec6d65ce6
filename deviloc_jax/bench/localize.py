"""Benchmarks of the localization stages after matching: PnP-RANSAC, baseline lifting, and
the whole DeViLoc 2D-3D step for a query with 5 references (random PIN weights)."""
from __future__ import annotations

import numpy as np

from . import Record, time_call


def _synthetic_pnp(n: int, outlier_ratio: float, seed: int = 0):
    from ..cameras import Camera, qvec_to_rotmat

    rng = np.random.default_rng(seed)
    cam = Camera("SIMPLE_RADIAL", 1536, 1024, (1380.0, 768.0, 512.0, 0.0))
    R = qvec_to_rotmat([0.97, 0.05, -0.2, 0.1])
    t = np.array([0.3, -0.2, 1.0])
    X = np.c_[rng.uniform(-4, 4, (n, 2)), rng.uniform(6, 14, n)]
    uv = X[:, :2] / X[:, 2:] * 1380.0 + [767.5, 511.5]
    bad = rng.random(n) < outlier_ratio
    uv[bad] = rng.uniform(0, 1024, (bad.sum(), 2))
    return uv, (X - t) @ R, cam


def pnp_2000(runs: int) -> Record:
    from ..pnp import PnPOptions, estimate_pose

    uv, X, cam = _synthetic_pnp(2000, 0.3)
    opts = PnPOptions(ransac=12.0)
    return time_call("pnp_2000", lambda: estimate_pose(uv, X, cam, opts).T, runs=runs,
                     note="pycolmap LO-RANSAC+refine, 2000 matches, 30% outliers, 12 px")


def lift_observed_5x8192(runs: int) -> Record:
    from ..lifting import observed_points

    rng = np.random.default_rng(0)
    kr = rng.uniform(0, 1500, (5, 8192, 2)).astype(np.float32)
    o2d = rng.uniform(0, 1500, (5, 2048, 2)).astype(np.float32)
    o3d = rng.normal(size=(5, 2048, 3)).astype(np.float32)
    args = (kr, np.ones((5, 8192), bool), o2d, o3d, np.ones((5, 2048), bool), 4.0)
    return time_call("lift_observed_5x8192", lambda: observed_points(*args)[0], runs=runs,
                     note="baseline snap, 5 views x 8192 matches, 2048 observed points, KD-tree")


def infer_2d3d_5x2048x1024(runs: int) -> Record:
    import jax
    import jax.numpy as jnp

    from ..lifting import infer_2d3d
    from ..models.pin import CONFIGS, init_params

    cfg = CONFIGS["xfeat"]
    params = init_params(cfg)
    V, N, No, C = 5, 2048, 1024, cfg.dim_feat
    k = jax.random.split(jax.random.PRNGKey(0), 5)
    kq = jax.random.uniform(k[0], (V, N, 2)) * 1000
    kr = jax.random.uniform(k[1], (V, N, 2)) * 1000
    feats = jax.random.normal(k[2], (V, N, C))
    o2d = jax.random.uniform(k[3], (V, No, 2)) * 1000
    o3d = jnp.concatenate([jax.random.normal(k[4], (V, No, 2)), jnp.full((V, No, 1), 8.0)], axis=-1)
    ofeats = jax.random.normal(k[4], (V, No, C))
    K = jnp.tile(jnp.array([[1000.0, 0, 500], [0, 1000, 500], [0, 0, 1]]), (V, 1, 1))
    T = jnp.tile(jnp.eye(4), (V, 1, 1))
    args = (params, cfg, kq, kr, feats, jnp.ones((V, N), bool), o2d, o3d, ofeats, jnp.ones((V, No), bool), K, T)
    kw = dict(qt_size=4.0, conf_thr=0.1, max_cells=V * N)
    return time_call("infer_2d3d_5x2048x1024", lambda: infer_2d3d(*args, **kw).merged.pts3d, runs=runs,
                     note="observed snap + PIN (xfeat preset) + CPA, 5 views x 2048 matches, 1024 observed")
