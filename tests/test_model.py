"""The 2D-3D step: observed assignment, PIN substitution, views, CPA, padding, retracing."""
import jax
import numpy as np
import pytest

from deviloc_jax.cpa import cpa, valid_cells
from deviloc_jax.model import assign_observed, infer_2d3d, lift_view, lift_views
from deviloc_jax.models.pin import PIN, PINConfig, init_params

CFG = PINConfig(dim_point=16, dim_model=32, nhead=2, n_propa_layers=1, n_infer_layers=1, dim_feat=8)
V, N, NO, C = 2, 48, 20, 8


def _assign_reference(kr, obs2d, qt):
    """Upstream get_obs_data in numpy: per keypoint, nearest observed point if closer than qt."""
    d = np.linalg.norm(obs2d[:, None] - kr[None], axis=-1)        # [No, Nk] as torch.cdist
    mask = (d < qt) & (d == d.min(axis=0, keepdims=True))
    obs_ids, kpt_ids = np.nonzero(mask)
    return obs_ids, kpt_ids


def test_assign_observed_matches_upstream_rule():
    rng = np.random.default_rng(0)
    obs2d = rng.uniform(0, 50, (30, 2)).astype(np.float32)
    obs3d = rng.normal(size=(30, 3)).astype(np.float32)
    kr = np.concatenate([obs2d[:10] + rng.uniform(-1.2, 1.2, (10, 2)), rng.uniform(0, 50, (40, 2))]).astype(np.float32)
    obs2d[29] = (100.0, 100.0)
    kr[10] = (102.0, 100.0)   # exactly qt from its nearest observed point: not observed (strict <)
    pts3d, is_obs = assign_observed(kr, np.ones(50, bool), obs2d, obs3d, np.ones(30, bool), 2.0)
    obs_ids, kpt_ids = _assign_reference(kr, obs2d, 2.0)
    want = np.zeros(50, bool)
    want[kpt_ids] = True
    np.testing.assert_array_equal(is_obs, want)
    assert 10 <= want.sum() < 50 and not want[10]
    np.testing.assert_array_equal(np.asarray(pts3d)[kpt_ids], obs3d[obs_ids])
    assert np.all(np.asarray(pts3d)[~want] == 0)


def test_assign_observed_ignores_padding():
    obs2d = np.array([[0.0, 0.0], [10.0, 10.0], [10.5, 10.0]], np.float32)
    obs3d = np.arange(9, dtype=np.float32).reshape(3, 3)
    kr = np.array([[10.4, 10.0], [0.5, 0.0], [30.0, 30.0]], np.float32)
    pts3d, is_obs = assign_observed(kr, np.array([True, True, False]), obs2d, obs3d,
                                    np.array([True, True, False]), 2.0)
    # keypoint 0: the padded obs 2 is nearer, so the valid obs 1 must be taken; keypoint 2 is padding
    np.testing.assert_array_equal(is_obs, [True, True, False])
    np.testing.assert_array_equal(pts3d[0], obs3d[1])


def _views(rng, n_obs_hits=6):
    K = np.tile(np.array([[200.0, 0, 80], [0, 200, 60], [0, 0, 1]], np.float32), (V, 1, 1))
    T = np.tile(np.eye(4, dtype=np.float32), (V, 1, 1))
    T[:, :3, 3] = rng.normal(size=(V, 3)) * 0.1
    obs_cam = rng.uniform([-1, -1, 3], [1, 1, 6], (V, NO, 3))
    obs3d = (obs_cam - T[:, None, :3, 3]).astype(np.float32)
    proj = np.einsum("vij,vnj->vni", K, obs_cam)
    obs2d = (proj[..., :2] / proj[..., 2:]).astype(np.float32)
    kr = rng.uniform(0, 160, (V, N, 2)).astype(np.float32)
    kr[:, :n_obs_hits] = obs2d[:, :n_obs_hits] + np.float32(0.3)
    return dict(kq=rng.uniform(0, 60, (V, N, 2)).astype(np.float32), kr=kr,
                kr_feats=rng.normal(size=(V, N, C)).astype(np.float32), valid=np.ones((V, N), bool),
                obs_pts2d=obs2d, obs_pts3d=obs3d, obs_feats=rng.normal(size=(V, NO, C)).astype(np.float32),
                obs_valid=np.ones((V, NO), bool), K=K, T=T)


ORDER = ("kq", "kr", "kr_feats", "valid", "obs_pts2d", "obs_pts3d", "obs_feats", "obs_valid", "K", "T")
KW = dict(qt_size=2.0, conf_thr=0.1, max_cells=V * N)
_lift1 = jax.jit(lift_view, static_argnums=1, static_argnames="qt_size")
_pin = jax.jit(lambda p, *a: PIN(CFG).apply({"params": p}, *a))


@pytest.fixture(scope="module")
def params():
    return init_params(CFG, jax.random.PRNGKey(3))


def test_lift_view_substitutes_observed_points(params):
    x = _views(np.random.default_rng(1))
    v = {k: x[k][0] for k in ORDER}
    out = _lift1(params, CFG, *(v[k] for k in ORDER[1:]), qt_size=2.0)
    assert np.asarray(out.is_observed)[:6].all() and not np.asarray(out.is_observed)[6:].any()
    np.testing.assert_array_equal(np.asarray(out.pts3d)[:6], v["obs_pts3d"][:6])
    np.testing.assert_array_equal(np.asarray(out.conf)[:6], 1.0)
    k3, c = _pin(
        params, v["obs_pts3d"], v["obs_feats"], v["obs_valid"], v["kr"], v["kr_feats"], v["valid"], v["K"], v["T"])
    np.testing.assert_allclose(np.asarray(out.pts3d)[6:], np.asarray(k3)[6:], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(out.conf)[6:], np.asarray(c)[6:], rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("view_batching", ["vmap", "map"])
def test_infer_2d3d_is_views_then_cpa_and_batched_equals_loop(params, view_batching):
    x = _views(np.random.default_rng(2))
    out = infer_2d3d(params, CFG, *(x[k] for k in ORDER), **KW, view_batching=view_batching)
    for i in range(V):
        vi = _lift1(params, CFG, *(x[k][i] for k in ORDER[1:]), qt_size=2.0)
        for a, b in zip(jax.tree_util.tree_map(lambda t: t[i], out.views), vi):
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)
    m = cpa(x["kq"].reshape(-1, 2), out.views.pts3d.reshape(-1, 3), out.views.conf.reshape(-1),
            out.views.valid.reshape(-1), **KW)
    assert int(out.merged.n_cells) == int(m.n_cells) > 0 and int(out.merged.n_dropped) == 0
    for a, b in zip(valid_cells(out.merged), valid_cells(m)):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-6)


def test_infer_2d3d_padding_and_no_retrace(params):
    rng = np.random.default_rng(4)
    x = _views(rng)
    out = infer_2d3d(params, CFG, *(x[k] for k in ORDER), **KW)
    size = infer_2d3d._cache_size()
    pm, po = 16, 8
    pad = {}
    for k, n in (("kq", pm), ("kr", pm), ("kr_feats", pm), ("obs_pts2d", po), ("obs_pts3d", po), ("obs_feats", po)):
        pad[k] = np.concatenate([x[k], rng.normal(size=(V, n) + x[k].shape[2:]).astype(np.float32) * 30], 1)
    pad["valid"] = np.concatenate([x["valid"], np.zeros((V, pm), bool)], 1)
    pad["obs_valid"] = np.concatenate([x["obs_valid"], np.zeros((V, po), bool)], 1)
    pad["K"], pad["T"] = x["K"], x["T"]
    outp = infer_2d3d(params, CFG, *(pad[k] for k in ORDER), **KW)
    for a, b in zip(valid_cells(outp.merged), valid_cells(out.merged)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(outp.views.pts3d[:, :N], out.views.pts3d, rtol=1e-5, atol=1e-5)
    # same shapes, new values: no new trace
    infer_2d3d(params, CFG, *(x[k] + np.float32(0.25) if x[k].dtype == np.float32 else x[k] for k in ORDER), **KW)
    assert infer_2d3d._cache_size() == size + 1   # only the padded shape was new


def test_lift_views_rejects_unknown_batching(params):
    x = _views(np.random.default_rng(2))
    with pytest.raises(ValueError, match="view_batching"):
        lift_views(params, CFG, *(x[k] for k in ORDER[1:]), qt_size=2.0, view_batching="pmap")


def test_lift_views_with_zero_distortion_equals_plain(params):
    x = _views(np.random.default_rng(2))
    plain = infer_2d3d(params, CFG, *(x[k] for k in ORDER), **KW).views
    f = jax.jit(lambda p, *a: lift_views(p, CFG, *a[:-1], qt_size=2.0, dist=a[-1]))
    a = f(params, *(x[k] for k in ORDER[1:]), np.zeros((V, 8), np.float32))
    np.testing.assert_allclose(a.pts3d, plain.pts3d, rtol=1e-4, atol=1e-4)
    np.testing.assert_array_equal(a.is_observed, plain.is_observed)
