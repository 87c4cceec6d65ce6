"""TopicFM benchmarks: one whole pair match (both backbones + TopicFormer + coarse + fine + top-k),
with the median of each stage timed alone (`Record.stages`: backbone for both images, transformer,
coarse_matching, fine on the bucket that ran), as `bench.torch_original` times the original's.

Weights and images: the converted reference checkpoint and the topicfm_pair.npz ScanNet
frames (resized) when the reference folder is present, else random weights and a
synthetic textured pair. Speed depends on the weights only through the number of valid
coarse matches (the fine stage runs on the smallest bucket holding them); the record's
note says which bucket ran.
"""
from __future__ import annotations

import numpy as np

from deviloc_jax.bench import Record, flops_of, time_call


def bench_pair(h: int, w: int, dtype=None):
    """(matcher, grey0, grey1, scale, source) for an h x w pair."""
    import cv2

    from deviloc_jax.crosscheck import reference_dir
    from deviloc_jax.models.topicfm import TopicFMConfig, TopicFMMatcher, init_params, params_from_checkpoint

    ref = reference_dir()
    cfg = TopicFMConfig(match_thr=1e-4, border_rm=0)  # the reference fixtures' thresholds
    if (ref / "deviloc_random.ckpt").exists() and (ref / "topicfm_pair.npz").exists():
        from deviloc_jax.checkpoint import load_torch_checkpoint

        params, _ = params_from_checkpoint(load_torch_checkpoint(ref / "deviloc_random.ckpt"), cfg)
        d = np.load(ref / "topicfm_pair.npz")
        imgs = [cv2.resize(d[k][0], (w, h)) for k in ("image0", "image1")]
        source = "reference weights, ScanNet pair"
    else:
        params = init_params(cfg)
        rng = np.random.default_rng(0)
        base = cv2.GaussianBlur(rng.uniform(size=(h + 16, w + 16)).astype(np.float32), (0, 0), 3)
        imgs = [base[:h, :w], base[16:, 16:]]
        source = "random weights, synthetic pair"
    grey = [np.ascontiguousarray(i, np.float32)[..., None] for i in imgs]
    return TopicFMMatcher(params, cfg, dtype=dtype), grey[0], grey[1], np.array([2.0, 2.0], np.float32), source


def _fine_flops(m, fq, fr, k: int) -> float | None:
    """FLOPs of TopicFM's fine stage on k cells of the pair (fq, fr)."""
    import jax
    import jax.numpy as jnp

    from deviloc_jax.models.topicfm import TopicFM

    hw0, hw1 = fq["coarse"].shape[:2], fr["coarse"].shape[:2]
    cells, mk = jnp.zeros((1, k), jnp.int32), jnp.zeros((1, k, 2), jnp.float32)
    fine = jax.jit(lambda p, f0, f1: m.model.apply(
        {"params": p}, cells, cells, f0, f1, hw0, hw1, mk, mk, fq["scale"][None], fr["scale"][None],
        method=TopicFM._fine_stage))
    return flops_of(fine, m.params, fq["fine"][None], fr["fine"][None])


def _stage_times(m, g0, g1, scale, bucket: int, runs: int) -> dict[str, float]:
    """Median ms of each stage of one pair match, each jitted and timed alone."""
    import jax.numpy as jnp

    from deviloc_jax.models.topicfm import TopicFM, coarse_matching
    from deviloc_jax.xla_options import jit as xla_jit

    cfg = m.config
    fq, fr = m.extract_grey(g0, scale), m.extract_grey(g1, scale)
    hw0, hw1 = fq["coarse"].shape[:2], fr["coarse"].shape[:2]
    flat = [f["coarse"].reshape(1, -1, f["coarse"].shape[-1]) for f in (fq, fr)]
    transformer = xla_jit(lambda p, a, b: m.model.apply({"params": p}, a, b,
                                                        method=lambda mod, a, b: mod.coarse_net(a, b)),
                          options="attention")
    f0, f1 = transformer(m.params, *flat)
    coarse = xla_jit(lambda a, b: coarse_matching(a, b, hw0, hw1, cfg.match_thr, cfg.border_rm), options="attention")
    co = coarse(f0, f1)
    # the best coarse matches, as `TopicFM.match_stages` hands them to the fine stage
    cells = jnp.argsort(-jnp.where(co["valid"], co["conf"], -1.0), axis=1)[:, :bucket]
    j = jnp.take_along_axis(co["j_ids"], cells, axis=1)
    mk = jnp.zeros((1, bucket, 2), jnp.float32)
    fine = xla_jit(lambda p, c0, c1, a, b: m.model.apply(
        {"params": p}, c0, c1, a, b, hw0, hw1, mk, mk, fq["scale"][None], fr["scale"][None],
        method=TopicFM._fine_stage), options="attention")
    calls = {"backbone": lambda: (m.extract_grey(g0, scale), m.extract_grey(g1, scale)),
             "transformer": lambda: transformer(m.params, *flat),
             "coarse_matching": lambda: coarse(f0, f1),
             "fine": lambda: fine(m.params, cells, j, fq["fine"][None], fr["fine"][None])}
    return {k: time_call(k, fn, runs=runs, warmup=1).median_ms for k, fn in calls.items()}


def _record(name: str, h: int, w: int, runs: int, dtype=None) -> Record:
    import jax.numpy as jnp

    from deviloc_jax.models.topicfm import fine_buckets

    m, g0, g1, scale, source = bench_pair(h, w, dtype)

    def pair():
        return m.match(m.extract_grey(g0, scale), m.extract_grey(g1, scale))

    fq, fr = m.extract_grey(g0, scale), m.extract_grey(g1, scale)
    n_valid = int(np.sum(pair().valid))
    n_cells = (h // 8) * (w // 8)
    bucket = next(k for k in fine_buckets(n_cells) if k >= n_valid)
    # XLA counts a lax.switch as its costliest branch: swap the all-cells fine stage for the
    # bucket that runs
    fl = dict(extract=flops_of(m._extract, m.params, jnp.asarray(g0)), match=flops_of(m._match, m.params, fq, fr),
              fine_all=_fine_flops(m, fq, fr, n_cells), fine_run=_fine_flops(m, fq, fr, bucket))
    flops = None if None in fl.values() else 2 * fl["extract"] + fl["match"] - fl["fine_all"] + fl["fine_run"]
    rec = time_call(name, pair, runs=runs, warmup=1, flops=flops,
                    note=f"{source}; {n_valid} matches, fine stage on {bucket} cells"
                         f"{'; ' + str(jnp.dtype(dtype)) + ' backbone' if dtype is not None else ''}")
    rec.stages = _stage_times(m, g0, g1, scale, bucket, runs)
    return rec


def topicfm_640x480(runs: int = 10) -> Record:
    return _record("topicfm_640x480", 480, 640, runs)


def topicfm_864x640(runs: int = 10) -> Record:
    return _record("topicfm_864x640", 640, 864, runs)


def bf16_drift(h: int = 480, w: int = 640, runs: int = 3) -> dict:
    """Speed and match drift of a bfloat16 backbone against float32 on the same pair.

    Returns dict(fp32_ms, bf16_ms, n_fp32, n_bf16, identical_coarse (fraction of fp32 coarse
    matches present in bf16), px_p99 (99th percentile of the fine keypoint error, pixels, over
    the shared coarse matches), px_max).
    """
    import jax
    import jax.numpy as jnp

    from deviloc_jax.models.topicfm import TopicFM

    out, times = {}, {}
    for tag, dtype in (("fp32", None), ("bf16", jnp.bfloat16)):
        m, g0, g1, scale, _ = bench_pair(h, w, dtype)
        model = TopicFM(m.config, dtype=dtype)
        dense = jax.jit(lambda p, *a: model.apply({"params": p}, *a, method=TopicFM.match))

        def pair():
            a, b = m.extract_grey(g0, scale), m.extract_grey(g1, scale)
            s = a["scale"][None]
            return dense(m.params, a["coarse"][None], b["coarse"][None], a["fine"][None], b["fine"][None], s, s)

        out[tag] = jax.tree_util.tree_map(np.asarray, pair())
        times[tag] = time_call(tag, pair, runs=runs, warmup=0).median_ms
    a, b = out["fp32"], out["bf16"]
    va, vb = a["valid"][0], b["valid"][0]
    same = va & vb & (a["j_ids"][0] == b["j_ids"][0])
    err = np.concatenate([np.linalg.norm(a[k][0][same] - b[k][0][same], axis=-1) for k in ("mkpts0_f", "mkpts1_f")])
    return dict(fp32_ms=times["fp32"], bf16_ms=times["bf16"], n_fp32=int(va.sum()), n_bf16=int(vb.sum()),
                identical_coarse=float(same.sum() / max(va.sum(), 1)),
                px_p99=float(np.percentile(err, 99)) if err.size else float("nan"),
                px_max=float(err.max()) if err.size else float("nan"))
