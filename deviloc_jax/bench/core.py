"""Benchmarks of the DeViLoc core: jitted PIN forward and CPA (random inputs, upstream sizes)."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from deviloc_jax.bench import Record, flops_of, pin_inputs, time_call
from deviloc_jax.xla_options import jit as xla_jit


def _pin(nk: int, no: int, runs: int, attention_impl: str = "auto") -> Record:
    """attention_impl: PIN's ("auto": the fused kernel where it runs; "xla": XLA's attention,
    the `_xla` records, to show what the kernel gains on this CPU)."""
    from deviloc_jax.models import fused_attention
    from deviloc_jax.models.pin import PIN, CONFIGS, init_params

    cfg = CONFIGS["topicfm"]
    params = init_params(cfg)
    args = tuple(jnp.asarray(a) for a in pin_inputs(nk, no, cfg.dim_feat))
    fn = xla_jit(lambda p, *a: PIN(cfg, attention_impl=attention_impl).apply({"params": p}, *a), options="attention")
    kernel = attention_impl == "auto" and fused_attention.runs_by_default()
    # XLA counts a while loop's body once and a custom call not at all: take the FLOPs of the same
    # graph with XLA's attention and no query blocks
    unblocked = jax.jit(lambda p, *a: PIN(cfg, attn_block_bytes=None, attention_impl="xla").apply(
        {"params": p}, *a))
    suffix = "_xla" if attention_impl == "xla" else ""
    return time_call(f"pin_{nk}x{no}{suffix}", lambda: fn(params, *args), runs=runs,
                     flops=flops_of(unblocked, params, *args),
                     note=f"PIN forward, {nk} keypoints, {no} observed points, dim_feat {cfg.dim_feat}, attention "
                          + (f"fused C++ kernel ({fused_attention.chosen_isa()})" if kernel else "XLA"))


def pin_2048x1000(runs: int = 10) -> Record:
    return _pin(2048, 1000, runs)


def pin_4096x2000(runs: int = 10) -> Record:
    return _pin(4096, 2000, runs)


def pin_2048x1000_xla(runs: int = 10) -> Record:
    return _pin(2048, 1000, runs, "xla")


def pin_4096x2000_xla(runs: int = 10) -> Record:
    return _pin(4096, 2000, runs, "xla")


def _cpa(views: int, n: int, runs: int) -> Record:
    from deviloc_jax.cpa import cpa

    rng = np.random.default_rng(0)
    m = views * n
    base = rng.uniform(0, 640, (n, 2))
    pts2d = jnp.asarray((np.tile(base, (views, 1)) + rng.normal(size=(m, 2))).astype(np.float32))
    pts3d = jnp.asarray(rng.normal(size=(m, 3)).astype(np.float32))
    conf = jnp.asarray(rng.uniform(0, 1, m).astype(np.float32))
    valid = jnp.ones(m, bool)
    fn = jax.jit(lambda *a: cpa(*a, qt_size=2.0, conf_thr=0.1, max_cells=m))
    return time_call(f"cpa_{views}x{n}", lambda: fn(pts2d, pts3d, conf, valid), runs=runs,
                     flops=flops_of(fn, pts2d, pts3d, conf, valid),
                     note=f"CPA eval mode, {views} views x {n} matches, qt 2")


def cpa_3x2048(runs: int = 10) -> Record:
    return _cpa(3, 2048, runs)


def cpa_10x2048(runs: int = 10) -> Record:
    return _cpa(10, 2048, runs)
