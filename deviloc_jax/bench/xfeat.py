"""XFeat* benchmarks: the full semi-dense matching of one image pair, as the original's
`match_xfeat_star` does it (both images extracted at scales 0.6 and 1.3, top-k 4000,
mutual NN, refinement MLP on up to 75% of the features = 3000 mutual matches), plus
padding to the matcher's default 2048-entry MatchSet, in one jitted call.

Inputs are deterministic synthetic textures: with static shapes the run time does not
depend on the content. Reference on the same machine kind (brief): PyTorch XFeat*
~0.8-1.0 s at 768x512 and ~0.9-1.3 s at 1024x683.
"""
from __future__ import annotations

import functools

import numpy as np

from deviloc_jax.bench import Record, flops_of, time_call


def _texture(h: int, w: int, seed: int) -> np.ndarray:
    """[h, w, 3] float32 in [0, 1]: smoothed noise at several scales (plenty of keypoints)."""
    import cv2

    rng = np.random.default_rng(seed)
    img = np.zeros((h, w), np.float32)
    for cell in (4, 16, 64):
        small = rng.random((h // cell + 2, w // cell + 2)).astype(np.float32)
        img += cv2.resize(small, (w + 2 * cell, h + 2 * cell), interpolation=cv2.INTER_CUBIC)[cell:cell + h, cell:cell + w]
    img = (img - img.min()) / (img.max() - img.min())
    return np.repeat(img[:, :, None], 3, axis=2)


def _star_pair(h: int, w: int, runs: int) -> Record:
    import jax
    import jax.numpy as jnp

    from deviloc_jax.models import xfeat as X

    cfg = X.PRESETS["xfeat_star"]
    params = jax.tree_util.tree_map(jnp.asarray, X.load_xfeat_params())
    dense = functools.partial(X.dense_features, top_k=cfg.top_k, scales=cfg.star_scales, split=cfg.star_split)

    @jax.jit
    def match_pair(p, a, b):
        return X._match_pair(p, dense(p, a), dense(p, b), fine_conf=cfg.fine_conf, n_matches=cfg.n_matches,
                             keypoint_shift=cfg.keypoint_shift, refine_fraction=cfg.refine_fraction)

    a, b = jnp.asarray(_texture(h, w, 0)), jnp.asarray(_texture(h, w, 1))
    rec = time_call(f"xfeat_star_{w}x{h}", lambda: match_pair(params, a, b), runs=runs,
                    flops=flops_of(match_pair, params, a, b),
                    note=f"XFeat* pair {w}x{h}, top-k {cfg.top_k}, incl. refinement; torch ~0.8-1.3 s")
    return rec


def xfeat_star_768x512(runs: int = 10) -> Record:
    return _star_pair(512, 768, runs)


def xfeat_star_1024x683(runs: int = 10) -> Record:
    return _star_pair(683, 1024, runs)
