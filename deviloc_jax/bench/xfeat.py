"""XFeat* benchmarks: the full semi-dense matching of one image pair, as the original's
`match_xfeat_star` does it (both images extracted at scales 0.6 and 1.3, top-k 4000,
mutual NN, refinement MLP on the mutual matches), plus padding to the matcher's default
2048-entry MatchSet: XFeatStarMatcher.extract twice and match once, as the pipeline runs it.

Inputs are deterministic synthetic textures (1084 mutual matches at 1024x683). Run time
depends on the content only through the refinement bucket (`xfeat.refine_buckets`: the
smallest of 512, 768, 1024, 1536, ... rows holding the mutual matches), as the original's
refinement cost depends on its mutual-match count. Reference on the same machine kind
(brief): PyTorch XFeat* ~0.8-1.0 s at 768x512 and ~0.9-1.3 s at 1024x683.
"""
from __future__ import annotations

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


def _refine_flops(params, rows: int) -> float | None:
    """FLOPs of XFeat*'s refinement MLP on `rows` descriptor pairs."""
    import jax
    import jax.numpy as jnp

    from deviloc_jax.models.xfeat import XFeatModel

    mlp = jax.jit(lambda p, x: XFeatModel().apply({"params": p}, x, method=XFeatModel.fine_matcher))
    return flops_of(mlp, params, jnp.zeros((rows, 128), jnp.float32))


def _star_pair(h: int, w: int, runs: int) -> Record:
    import dataclasses
    import functools

    import jax
    import jax.numpy as jnp

    from deviloc_jax.models import xfeat as X

    matcher = X.XFeatStarMatcher(config=dataclasses.replace(X.CONFIGS["xfeat_star"], image_size=max(h, w)))
    a, b = ((_texture(h, w, seed) * 255).astype(np.uint8) for seed in (0, 1))

    def pair():
        return matcher.match(matcher.extract(a), matcher.extract(b))

    fa, fb = matcher.extract(a), matcher.extract(b)
    inputs = matcher._inputs(jnp.asarray(a))
    # XLA's cost analysis counts a while loop's body once and a lax.switch at its costliest
    # branch: add the MNN's other row blocks, count the refinement bucket that runs
    k = fa.descriptors.shape[0]
    n_mutual = int(jnp.sum(X.mutual_nn(fa.descriptors, fb.descriptors, None, None)[2]))
    bucket = next(r for r in X.refine_buckets(k) if r >= n_mutual)
    mnn_all, mnn_body = (flops_of(jax.jit(functools.partial(X.mutual_nn, valid0=None, valid1=None, **kw)),
                                  fa.descriptors, fb.descriptors) for kw in ({"block": k}, {}))  # one block, default
    fl = dict(inputs=flops_of(matcher._inputs, jnp.asarray(a)),
              extract=flops_of(matcher._extract, matcher.params, inputs, (h, w)),
              match=flops_of(matcher._match, matcher.params, fa, fb), mnn_all=mnn_all, mnn_body=mnn_body,
              refine_all=_refine_flops(matcher.params, k), refine_run=_refine_flops(matcher.params, bucket))
    flops = None if None in fl.values() else (2 * fl["inputs"] + 2 * fl["extract"] + fl["match"]
                                              + fl["mnn_all"] - fl["mnn_body"] - fl["refine_all"] + fl["refine_run"])
    cfg = matcher.config
    return time_call(f"xfeat_star_{w}x{h}", pair, runs=runs, flops=flops,
                     note=f"XFeat* pair {w}x{h}, top-k {cfg.top_k}, {n_mutual} mutual, refinement on {bucket} rows; "
                          "torch ~0.8-1.3 s")


def xfeat_star_768x512(runs: int = 10) -> Record:
    return _star_pair(512, 768, runs)


def xfeat_star_1024x683(runs: int = 10) -> Record:
    return _star_pair(683, 1024, runs)
