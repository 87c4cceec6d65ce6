"""PIN: golden outputs of the PyTorch original, padding invariance, vmap, retracing, distortion."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from deviloc_jax.crosscheck.core import check_pin
from deviloc_jax.models.attention import attention
from deviloc_jax.models.pin import PIN, PINConfig, init_params, key_map

SMALL = PINConfig(dim_point=16, dim_model=32, nhead=2, n_propa_layers=1, n_infer_layers=1, dim_feat=8)
SMALL_PRIOR = dataclasses.replace(SMALL, depth_prior=3)
K = np.array([[400.0, 0, 160], [0, 420, 120], [0, 0, 1]], np.float32)


def _pose(rng):
    a = rng.normal(size=3) * 0.2
    Kx = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    R = np.eye(3) + np.sin(np.linalg.norm(a)) / np.linalg.norm(a) * Kx + \
        (1 - np.cos(np.linalg.norm(a))) / np.linalg.norm(a) ** 2 * Kx @ Kx
    T = np.eye(4, dtype=np.float32)
    T[:3, :3], T[:3, 3] = R, rng.normal(size=3)
    return T


def _view(rng, no=24, nk=40, c=8):
    T = _pose(rng)
    cam = rng.uniform([-2, -2, 3], [2, 2, 9], size=(no, 3))
    world = (cam - T[:3, 3]) @ T[:3, :3]
    return dict(obs_pts3d=world.astype(np.float32), obs_feats=rng.normal(size=(no, c)).astype(np.float32),
                obs_valid=np.ones(no, bool), kpts2d=rng.uniform(0, 320, (nk, 2)).astype(np.float32),
                kpts_feats=rng.normal(size=(nk, c)).astype(np.float32), kpts_valid=np.ones(nk, bool), K=K, T=T)


ORDER = ("obs_pts3d", "obs_feats", "obs_valid", "kpts2d", "kpts_feats", "kpts_valid", "K", "T")


def _perturbed(cfg, seed=1):
    params = init_params(cfg, jax.random.PRNGKey(seed))
    # non-trivial scales and gammas (and a non-zero depth residual), so wrong handling of them shows
    noise = np.random.default_rng(seed)
    return jax.tree_util.tree_map(lambda x: x * 1.3 if x.ndim == 1 else x + noise.normal(0, 0.02, x.shape), params)


@pytest.fixture(scope="module", params=[SMALL, SMALL_PRIOR], ids=["upstream", "depth_prior"])
def small(request):
    cfg = request.param
    fn = jax.jit(lambda p, *a: PIN(cfg).apply({"params": p}, *a))
    return _perturbed(cfg), fn, cfg


def test_untrained_depth_prior_is_the_nearest_observed_point_rule():
    """depth_prior PIN at initialisation: each keypoint gets the camera depth of the valid observed
    point nearest to it in the image (numpy, by projection), whatever the features."""
    rng = np.random.default_rng(5)
    v = _view(rng)
    v["obs_valid"] = np.arange(len(v["obs_valid"])) % 4 != 1
    T = v["T"]
    cam = v["obs_pts3d"] @ T[:3, :3].T + T[:3, 3]
    uv = cam[:, :2] / cam[:, 2:] @ np.diag([K[0, 0], K[1, 1]]) + K[:2, 2]
    # keypoints next to observed points, masked ones included (their neighbour must not be taken)
    v["kpts2d"] = (uv[np.arange(40) % len(uv)] + rng.normal(0, 2, (40, 2))).astype(np.float32)
    params = init_params(SMALL_PRIOR, jax.random.PRNGKey(3))
    k3, conf = jax.jit(PIN(SMALL_PRIOR).apply)({"params": params}, *(v[k] for k in ORDER))
    focal = np.sqrt(K[0, 0] * K[1, 1])
    rays = np.c_[(v["kpts2d"] - K[:2, 2]) / [K[0, 0], K[1, 1]], np.ones(40)]
    d = np.linalg.norm((rays[:, None, :2] - cam[None, :, :2] / cam[None, :, 2:]) * focal, axis=-1)
    nearest = np.where(v["obs_valid"][None], d, np.inf).argmin(1)
    z = (np.asarray(k3) @ T[:3, :3].T + T[:3, 3])[:, 2]
    np.testing.assert_allclose(z, cam[nearest, 2], rtol=1e-5)
    nearest_masked = np.where(v["obs_valid"][None], np.inf, d).min(1)
    assert np.any(nearest_masked < d[np.arange(40), nearest])      # a masked point was nearer for some
    assert np.all((np.asarray(conf) > 0) & (np.asarray(conf) < 1))


def test_confidence_trust_term():
    """conf_prior: zero at initialisation (the confidence of the same params without the term); a
    negative weight on log1p(distance) lowers the confidence of keypoints far from any observed
    point, exactly by that logit; without a depth prior the config is refused."""
    rng = np.random.default_rng(2)
    v = _view(rng)
    cfg = dataclasses.replace(SMALL_PRIOR, conf_prior=1)
    params = _perturbed(SMALL_PRIOR)
    with_term = init_params(cfg, jax.random.PRNGKey(1))
    assert set(with_term) - set(params) == {"conf_prior"} and not np.any(with_term["conf_prior"]["kernel"])
    with_term = params | {"conf_prior": with_term["conf_prior"]}
    run = jax.jit(lambda c, p, *a: PIN(c).apply({"params": p}, *a), static_argnums=0)
    k_plain, c_plain = run(SMALL_PRIOR, params, *(v[k] for k in ORDER))
    k_term, c_term = run(cfg, with_term, *(v[k] for k in ORDER))
    np.testing.assert_array_equal(k_term, k_plain)
    np.testing.assert_array_equal(c_term, c_plain)
    w = -0.5
    with_term["conf_prior"] = {"kernel": np.array([[w], [0.0]], np.float32), "bias": np.zeros(1, np.float32)}
    _, c_neg = run(cfg, with_term, *(v[k] for k in ORDER))
    # the distance in px from each keypoint to the nearest valid observed point, by projection
    T = v["T"]
    cam = v["obs_pts3d"] @ T[:3, :3].T + T[:3, 3]
    rays = np.c_[(v["kpts2d"] - K[:2, 2]) / [K[0, 0], K[1, 1]], np.ones(len(v["kpts2d"]))]
    focal = np.sqrt(K[0, 0] * K[1, 1])
    dist = np.linalg.norm((rays[:, None, :2] - cam[None, :, :2] / cam[None, :, 2:]) * focal, axis=-1).min(1)
    logit = lambda c: np.log(c) - np.log1p(-c)  # noqa: E731
    np.testing.assert_allclose(logit(np.asarray(c_neg, np.float64)) - logit(np.asarray(c_plain, np.float64)),
                               w * np.log1p(dist), rtol=2e-3, atol=2e-3)
    with pytest.raises(ValueError, match="conf_prior needs depth_prior"):
        PIN(dataclasses.replace(SMALL, conf_prior=1)).init(jax.random.PRNGKey(0), *(v[k] for k in ORDER))


def test_matches_pytorch_reference(reference):
    checks = check_pin(reference)
    assert len(checks) == 6
    bad = [c for c in checks if not c.passed]
    assert not bad, bad


def test_key_map_covers_every_param():
    from deviloc_jax.models.pin import param_template

    flat = {"/".join(str(k.key) for k in path) for path, _ in
            jax.tree_util.tree_flatten_with_path(param_template(SMALL))[0]}
    mapped = {"/".join(p) for p, _ in key_map(SMALL).values()}
    assert mapped == flat
    assert len(key_map(PINConfig())) == 151  # the tensors of upstream Pts3DInfer


def test_padding_does_not_change_valid_outputs(small):
    params, fn, cfg = small
    rng = np.random.default_rng(0)
    v = _view(rng)
    k3, c = fn(params, *(v[k] for k in ORDER))
    pad = dict(v)
    po, pk = 7, 9
    for key, n in (("obs_pts3d", po), ("obs_feats", po), ("kpts2d", pk), ("kpts_feats", pk)):
        junk = rng.normal(size=(n,) + v[key].shape[1:]).astype(np.float32) * 50  # far outside the depth range
        pad[key] = np.concatenate([v[key], junk])
    pad["obs_valid"] = np.arange(len(v["obs_valid"]) + po) < len(v["obs_valid"])
    pad["kpts_valid"] = np.arange(len(v["kpts_valid"]) + pk) < len(v["kpts_valid"])
    # one padded keypoint is a copy of a valid one (position and features): keypoints never attend
    # to each other, so even a twin changes nothing
    nk = len(v["kpts2d"])
    pad["kpts2d"][nk], pad["kpts_feats"][nk] = v["kpts2d"][3], v["kpts_feats"][3]
    k3p, cp = fn(params, *(pad[k] for k in ORDER))
    np.testing.assert_allclose(np.asarray(k3p)[:nk], k3, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(cp)[:nk], c, rtol=1e-5, atol=1e-6)
    assert np.all(np.asarray(cp)[nk:] == 0) and np.all(np.asarray(k3p)[nk:] == 0)
    assert np.all((np.asarray(c) > 0) & (np.asarray(c) < 1))


def test_masked_observed_points_are_ignored(small):
    """Invalidating observed points = removing them (attention keys and depth range)."""
    params, fn, cfg = small
    v = _view(np.random.default_rng(1))
    keep = np.arange(len(v["obs_valid"])) % 3 != 0
    masked = dict(v, obs_valid=keep)
    removed = dict(v, obs_pts3d=v["obs_pts3d"][keep], obs_feats=v["obs_feats"][keep], obs_valid=keep[keep])
    a = fn(params, *(masked[k] for k in ORDER))
    b = fn(params, *(removed[k] for k in ORDER))
    np.testing.assert_allclose(a[0], b[0], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(a[1], b[1], rtol=1e-5, atol=1e-6)
    full = fn(params, *(v[k] for k in ORDER))
    assert np.abs(np.asarray(full[1]) - np.asarray(a[1])).max() > 1e-4  # the mask does matter


def test_no_valid_observed_point_gives_zero_confidence(small):
    params, fn, cfg = small
    v = _view(np.random.default_rng(2))
    v["obs_valid"] = np.zeros_like(v["obs_valid"])
    k3, c = fn(params, *(v[k] for k in ORDER))
    assert np.all(np.asarray(c) == 0) and np.all(np.isfinite(np.asarray(k3)))


def test_vmap_over_views_equals_loop_and_no_retrace(small):
    params, fn, cfg = small
    rng = np.random.default_rng(3)
    views = [_view(rng) for _ in range(3)]
    stacked = [np.stack([v[k] for v in views]) for k in ORDER]
    traces = []

    def f(p, *a):
        traces.append(1)
        return jax.vmap(lambda *x: PIN(cfg).apply({"params": p}, *x))(*a)

    jf = jax.jit(f)
    k3, c = jf(params, *stacked)
    for i, v in enumerate(views):
        k3i, ci = fn(params, *(v[k] for k in ORDER))
        np.testing.assert_allclose(k3[i], k3i, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(c[i], ci, rtol=1e-5, atol=1e-6)
    other = [x + np.float32(0.5) if x.dtype == np.float32 else x for x in stacked]
    jf(params, *other)
    assert len(traces) == 1


def test_pin_with_zero_distortion_equals_plain(small):
    params, fn, cfg = small
    v = _view(np.random.default_rng(5))
    args = [v[k] for k in ORDER]
    a = fn(params, *args)
    b = jax.jit(lambda p, *x: PIN(cfg).apply({"params": p}, *x))(params, *args, np.zeros(8, np.float32))
    np.testing.assert_allclose(a[0], b[0], rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(a[1], b[1], atol=1e-5)


@pytest.mark.parametrize("row_sums", ["ones", "reduce"])
@pytest.mark.parametrize("softmax_shift", ["bound", "max"])
def test_query_blocks_equal_one_block_with_gradients(softmax_shift, row_sums):
    """Blocked attention (per head, padded last block) gives the values and gradients of one block,
    with the row sums from a ones column or a reduction."""
    rng = np.random.default_rng(6)
    qh, kh, vh = (jnp.asarray(rng.normal(size=(2, n, 8)).astype(np.float32)) for n in (40, 24, 24))
    kv_valid = np.arange(24) < 17

    def f(q, k, v, block_bytes):
        out = attention(q, k, v, kv_valid, block_bytes, softmax_shift, row_sums)
        return jnp.sum(out * jnp.cos(jnp.arange(8.0))[None, None, :]), out

    grads = jax.jit(jax.value_and_grad(f, argnums=(0, 1, 2), has_aux=True), static_argnums=3)
    (_, o1), g1 = grads(qh, kh, vh, None)
    (_, o2), g2 = grads(qh, kh, vh, 16 * 24 * 4)   # 16-query blocks: 2 heads x 3 blocks, the last padded
    np.testing.assert_allclose(o2, o1, rtol=1e-5, atol=1e-6)
    for a, b in zip(g1, g2):
        np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-6)
    assert np.all(np.asarray(g1[1])[:, 17:] == 0)                # masked keys get no gradient
    w = jax.nn.softmax(jnp.einsum("hqd,hkd->hqk", qh, kh) + jnp.where(kv_valid, 0, -jnp.inf)[None, None, :], axis=-1)
    np.testing.assert_allclose(o1, jnp.einsum("hqk,hkd->hqd", w, vh), rtol=1e-5, atol=1e-6)


def test_bound_shift_falls_back_to_the_row_max_where_the_bound_is_loose():
    """softmax_shift="bound" equals the row-max softmax where the bound |q| max|k| lies far above
    a row's logits (every exp underflows, so the block is recomputed) and with no valid key."""
    rng = np.random.default_rng(7)
    kh = jnp.asarray(np.tile([[[6.0] + [0.0] * 7]], (1, 24, 1)) + rng.normal(size=(1, 24, 8)) * 0.1, jnp.float32)
    qh = jnp.asarray(rng.normal(size=(1, 40, 8)) * 0.3, jnp.float32)
    qh = qh.at[0, :5, 0].set(-20.0)       # 5 rows: logits ~ -120, the bound ~ +120 above them
    vh = jnp.asarray(rng.normal(size=(1, 24, 8)), jnp.float32)
    shift = jnp.linalg.norm(qh[0, :5], axis=-1) * jnp.max(jnp.linalg.norm(kh[0], axis=-1)) - 40.0
    assert float(jnp.max(jnp.exp(qh[0, :5] @ kh[0].T - shift[:, None]))) == 0.0   # the fast path alone fails
    for kv_valid in (np.ones(24, bool), np.arange(24) < 9, np.zeros(24, bool)):
        want = attention(qh, kh, vh, kv_valid, None)
        for sums in ("ones", "reduce"):
            got = jax.jit(lambda q, k, v, m: attention(q, k, v, m, 16 * 24 * 4, "bound", sums))(qh, kh, vh, kv_valid)
            assert np.all(np.isfinite(np.asarray(got)))
            np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(want[0], np.broadcast_to(np.asarray(vh[0]).mean(0), (40, 8)), rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="softmax_shift"):
        attention(qh, kh, vh, np.ones(24, bool), softmax_shift="exact")
    with pytest.raises(ValueError, match="row_sums"):
        attention(qh, kh, vh, np.ones(24, bool), row_sums="ones column")


def test_pin_softmax_shifts_agree(small):
    """PIN with the bound shift and with the row max give the same outputs."""
    params, _, cfg = small
    v = [_view(np.random.default_rng(8))[k] for k in ORDER]
    out = {sh: jax.jit(lambda p, *a, sh=sh: PIN(cfg, softmax_shift=sh).apply({"params": p}, *a))(params, *v)
           for sh in ("bound", "max")}
    for a, b in zip(out["bound"], out["max"]):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)
    assert np.abs(np.asarray(out["bound"][0]) - np.asarray(out["max"][0])).max() > 0   # two paths ran


def test_auto_softmax_shift_takes_the_bound_on_large_blocks_only():
    """"auto" uses the bound (its jaxpr holds the recompute's cond) from 8 MiB logit blocks."""
    def uses_bound(nq, nk, shift="auto"):
        q = jax.ShapeDtypeStruct((2, nq, 64), jnp.float32)
        kv = jax.ShapeDtypeStruct((2, nk, 64), jnp.float32)
        jaxpr = jax.make_jaxpr(lambda q, k, v, m: attention(q, k, v, m, softmax_shift=shift))(
            q, kv, kv, jax.ShapeDtypeStruct((nk,), jnp.bool_))
        return "cond[" in str(jaxpr)

    assert uses_bound(2048, 1024) and uses_bound(4096, 2048)   # blocks of 8 and 16 MiB
    assert not uses_bound(2048, 1000) and not uses_bound(512, 256)
    assert uses_bound(512, 256, "bound") and not uses_bound(4096, 2048, "max")


def test_gelu_is_the_exact_erf_gelu():
    """models.layers.gelu (torch's formula) equals jax.nn.gelu(approximate=False) in float32
    (up to the cancellation in 1 + erf for x << 0, which torch's kernel shares: < 1e-6 absolute)."""
    from deviloc_jax.models.layers import gelu

    x = jnp.linspace(-8.0, 8.0, 4001, dtype=jnp.float32)
    np.testing.assert_allclose(gelu(x), jax.nn.gelu(x, approximate=False), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(gelu(jnp.array([-1.0, 0.0, 1.0])), [-0.15865525, 0.0, 0.84134475], rtol=1e-6)


@pytest.mark.parametrize("barrier", [True, False])
def test_depth_prior_takes_the_k_nearest_from_xla_topk_not_a_full_sort(monkeypatch, barrier):
    """The depth prior's k nearest observed points come from XLA:CPU's TopK kernel: a sort of all
    [Nk, No] distances was ~10x slower at 4096 x 1024 (docs/benchmarks.md). Without the
    optimization barrier of `_nearest_depth_prior` (monkeypatched away), XLA sorts."""
    if not barrier:
        monkeypatch.setattr(jax.lax, "optimization_barrier", lambda x: x)
    v = _view(np.random.default_rng(3), no=48, nk=64)
    params = init_params(SMALL_PRIOR)
    hlo = jax.jit(lambda p, *a: PIN(SMALL_PRIOR).apply({"params": p}, *a)).lower(
        params, *(v[k] for k in ORDER)).compile().as_text()
    assert ("TopK" in hlo and " sort(" not in hlo) == barrier
