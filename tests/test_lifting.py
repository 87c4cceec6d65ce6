"""The 2D-3D step: observed assignment, PIN substitution, views, CPA, padding, retracing."""
import jax
import numpy as np
import pytest

from deviloc_jax.cpa import cpa, valid_cells
from deviloc_jax.lifting import assign_observed, infer_2d3d, lift_view, lift_views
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


def test_assign_observed_with_no_valid_observed_point():
    """A reference whose observed points are all padding (zeros): a keypoint on top of the
    padding is still not observed."""
    kr = np.array([[0.0, 0.0], [0.5, 0.2], [5.0, 5.0]], np.float32)
    pts3d, is_obs = assign_observed(kr, np.ones(3, bool), np.zeros((4, 2), np.float32),
                                    np.ones((4, 3), np.float32), np.zeros(4, bool), 2.0)
    assert not np.asarray(is_obs).any() and np.all(np.asarray(pts3d) == 0)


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
    infer_2d3d.clear_cache()                      # counts below do not depend on what ran before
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
    assert not np.asarray(outp.views.conf[:, N:]).any() and not np.asarray(outp.views.pts3d[:, N:]).any()  # 0 on padding
    # same shapes, new values: no new trace
    infer_2d3d(params, CFG, *(x[k] + np.float32(0.25) if x[k].dtype == np.float32 else x[k] for k in ORDER), **KW)
    assert infer_2d3d._cache_size() == size + 1   # only the padded shape was new


def test_lift_views_rejects_unknown_batching(params):
    x = _views(np.random.default_rng(2))
    with pytest.raises(ValueError) as e:
        lift_views(params, CFG, *(x[k] for k in ORDER[1:]), qt_size=2.0, view_batching="pmap")
    assert str(e.value) == "view_batching must be 'vmap', 'map' or None, got 'pmap'"


def test_lift_views_batches_as_asked(params):
    """"map" lifts one view after the other (a loop in the program), "vmap" all at once; None
    picks "map" on the CPU."""
    x = _views(np.random.default_rng(2))

    def primitives(batching):
        jaxpr = jax.make_jaxpr(lambda p, *a: lift_views(p, CFG, *a, qt_size=2.0, view_batching=batching))(
            params, *(x[k] for k in ORDER[1:]))
        return {e.primitive.name for e in jaxpr.jaxpr.eqns}

    assert jax.default_backend() == "cpu"
    assert primitives("map") == {"scan"} and len(primitives("vmap")) > 5
    assert primitives(None) == primitives("map")


def test_lift_views_with_zero_distortion_equals_plain(params):
    x = _views(np.random.default_rng(2))
    plain = infer_2d3d(params, CFG, *(x[k] for k in ORDER), **KW).views
    f = jax.jit(lambda p, *a: lift_views(p, CFG, *a[:-1], qt_size=2.0, dist=a[-1]))
    a = f(params, *(x[k] for k in ORDER[1:]), np.zeros((V, 8), np.float32))
    np.testing.assert_allclose(a.pts3d, plain.pts3d, rtol=1e-4, atol=1e-4)
    np.testing.assert_array_equal(a.is_observed, plain.is_observed)
    # a real distortion reaches every view's PIN
    dist = np.tile(np.float32([0.2, -0.05, 0, 0, 0, 0, 0, 0]), (V, 1))
    d = f(params, *(x[k] for k in ORDER[1:]), dist)
    for i in range(V):
        vi = jax.jit(lambda p, *a: lift_view(p, CFG, *a[:-1], qt_size=2.0, dist=a[-1]))(
            params, *(x[k][i] for k in ORDER[1:]), dist[i])
        np.testing.assert_allclose(d.pts3d[i], vi.pts3d, rtol=1e-5, atol=1e-5)
    assert np.abs(np.asarray(d.pts3d) - np.asarray(a.pts3d)).max() > 1e-3


def test_lift_view_in_chunks_equals_all_at_once(params):
    """PIN's keypoint stream in chunks (the last one padded, one of padding only, skipped) gives
    lift_view's results on all keypoints at once."""
    x = _views(np.random.default_rng(5))
    v = {k: x[k][0] for k in ORDER}
    v["valid"] = np.arange(N) < 30                  # valid first, as the localizer's buckets
    whole = _lift1(params, CFG, *(v[k] for k in ORDER[1:]), qt_size=2.0)
    for chunk in (16, 20):                          # 3 chunks, one without a valid keypoint; 48 = 2 x 20 + 8
        part = jax.jit(lambda p, *a: lift_view(p, CFG, *a, qt_size=2.0, chunk=chunk))(
            params, *(v[k] for k in ORDER[1:]))
        for a, b in zip(part, whole):
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    assert not np.asarray(whole.conf)[30:].any() and not np.asarray(whole.pts3d)[30:].any()
    jaxpr = jax.make_jaxpr(lambda p, *a: lift_view(p, CFG, *a, qt_size=2.0, chunk=16))(
        params, *(v[k] for k in ORDER[1:]))
    bodies = [e.params["jaxpr"].jaxpr for e in jaxpr.jaxpr.eqns if e.primitive.name == "scan"]
    assert any("cond" in {e.primitive.name for e in b.eqns} for b in bodies)   # the chunk loop skips


def test_lift_views_map_skips_views_without_keypoints_and_chunks(params, monkeypatch):
    """"map" (chunks of PIN_CHUNK keypoints, views without a valid keypoint skipped) equals "vmap"."""
    import deviloc_jax.lifting as lifting

    x = _views(np.random.default_rng(6))
    x["valid"] = x["valid"].copy()
    x["valid"][1] = False                            # a padding view
    x["valid"][0, 40:] = False
    args = [x[k] for k in ORDER[1:]]
    ref = jax.jit(lambda p, *a: lift_views(p, CFG, *a, qt_size=2.0, view_batching="vmap"))(params, *args)
    monkeypatch.setattr(lifting, "PIN_CHUNK", 16)
    out = jax.jit(lambda p, *a: lift_views(p, CFG, *a, qt_size=2.0, view_batching="map"))(params, *args)
    for a, b in zip(out, ref):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)
    assert not np.asarray(out.conf)[1].any() and not np.asarray(out.pts3d)[1].any()
    assert np.asarray(out.conf)[0, :40].all()


# ------------------------------------------------------------ host-side observed assignment
def test_observed_assignment_rule():
    from deviloc_jax.lifting import observed_points

    kr = np.array([[[10.0, 10.0], [20.0, 20.0], [30.0, 30.0], [40.0, 40.0], [50.0, 50.0]]])
    kq = kr + 100
    # nearest valid observed points: 1 px (lifted), 2.5 px (not), exactly 2 px (not: strictly closer),
    # an invalid one 0.1 px from keypoint 3 (ignored: its valid one 1.9 px away wins), none near 50
    o2d = np.array([[[11.0, 10.0], [20.0, 22.5], [32.0, 30.0], [40.1, 40.0], [41.9, 40.0], [0.0, 0.0]]])
    o3d = np.array([[[1.0, 1, 1], [2, 2, 2], [3, 3, 3], [8, 8, 8], [4, 4, 4], [9, 9, 9]]])
    ovalid = np.array([[True, True, True, False, True, False]])
    p3, hit = observed_points(kr, np.ones((1, 5), bool), o2d, o3d, ovalid, 2.0)
    assert p3.dtype == np.float32 and p3.shape == (1, 5, 3) and hit.shape == (1, 5)
    np.testing.assert_array_equal(kq[hit], [[110, 110], [140, 140]])
    np.testing.assert_array_equal(p3[hit], [[1, 1, 1], [4, 4, 4]])
    assert not p3[~hit].any()
    # every observed point invalid (a padded view): nothing is lifted, even on top of the padding
    kr0 = np.zeros((1, 2, 2))
    _, none = observed_points(kr0, np.ones((1, 2), bool), np.zeros((1, 3, 2)), np.ones((1, 3, 3)),
                              np.zeros((1, 3), bool), 2.0)
    assert not none.any()
    # just inside the radius (1e-7 relative) is observed; views without valid keypoints are skipped
    kr2 = np.array([[[0.0, 0.0], [9.0, 9.0]], [[0.0, 0.0], [0.0, 0.0]]])
    o2d2 = np.array([[[2.0 * (1 - 1e-7), 0.0]], [[0.0, 0.0]]])
    p3, hit = observed_points(kr2, np.array([[True, True], [False, False]]), o2d2, np.ones((2, 1, 3)),
                              np.ones((2, 1), bool), 2.0)
    np.testing.assert_array_equal(hit, [[True, False], [False, False]])
    np.testing.assert_array_equal(p3[0, 0], [1, 1, 1])


def test_cells_without_geometry():
    from deviloc_jax.lifting import INFERRED, OBSERVED, TRIANGULATED, cells_without_geometry

    # qt 4: cells are round(k / 4); 5.9 and 6.1 round to cells 1 and 2 (6 / 4 = 1.5 rounds to even 2)
    kq = np.array([[[4.0, 4.0], [5.9, 4.0], [6.1, 4.0], [40.0, 40.0], [8.0, 4.0], [0.0, 0.0]]])
    kind = np.array([[OBSERVED, INFERRED, INFERRED, INFERRED, TRIANGULATED, 0]], np.int8)
    np.testing.assert_array_equal(cells_without_geometry(kq, kind, 4.0), [[False, False, False, True, False, False]])
    # cells are (x, y) pairs: same row or same column is not the same cell
    kq = np.array([[4.0, 4.0], [12.0, 4.0], [4.0, 12.0], [12.0, 12.0]])
    kind = np.array([OBSERVED, INFERRED, INFERRED, TRIANGULATED], np.int8)
    np.testing.assert_array_equal(cells_without_geometry(kq, kind, 4.0), [False, True, True, False])


# ------------------------------------------------------------ multi-view triangulation
def _rig(centres, yaws_deg, look_at=(0.0, 0.0, 8.0)):
    """World-to-camera poses looking roughly at `look_at`, and one PINHOLE camera."""
    from deviloc_jax.cameras import Camera

    poses = []
    for c, yaw in zip(centres, yaws_deg):
        a = np.radians(yaw)
        R = np.array([[np.cos(a), 0, -np.sin(a)], [0, 1, 0], [np.sin(a), 0, np.cos(a)]])  # camera-to-world y-rotation
        T = np.eye(4)
        T[:3, :3] = R.T
        T[:3, 3] = -R.T @ np.asarray(c, float)
        poses.append(T)
    return np.stack(poses), Camera("PINHOLE", 640, 480, (500.0, 500.0, 320.0, 240.0))


def _three_references():
    """Three references (a horizontal and a vertical baseline, 6 deg yaws) and a query pose
    [1, 4, 4] between them; one PINHOLE camera for all."""
    poses, cam = _rig([(-1.0, 0, 0), (1.0, 0, 0), (0, 0.8, 0)], [6, -6, 0])
    q_T, _ = _rig([(0.2, 0.1, 0.5)], [1])
    return poses, cam, q_T


def _project(cam, T, X):
    c = X @ T[:3, :3].T + T[:3, 3]
    K = cam.K_center()
    return c[:, :2] / c[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2], c[:, 2]


def _facade(n=400, seed=0):
    """Points on a gently curved surface ~8 m away (locally affine, as real facades)."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-2.5, 2.5, (n, 2))
    return np.c_[xy, 8.0 + 0.3 * np.sin(xy[:, 0]) + 0.1 * xy[:, 1]]


def _stack(cam, poses, q_T, X, q_jitter=0.0, seed=1):
    """Exact matches query <-> each reference (query keypoints jittered per pair, as XFeat*'s
    refined keypoints are), padded to one N."""
    rng = np.random.default_rng(seed)
    kq_true, _ = _project(cam, q_T, X)
    V, N = len(poses), len(X)
    kq, kr = np.zeros((V, N, 2)), np.zeros((V, N, 2))
    for v, T in enumerate(poses):
        kq[v] = kq_true + rng.uniform(-q_jitter, q_jitter, (N, 2))
        # the reference keypoint of the jittered query keypoint: exact on the surface z(x, y)
        kr[v] = _project(cam, T, _backproject_to_surface(cam, q_T, kq[v]))[0]
    return kq, kr, np.ones((V, N), bool)


def _backproject_to_surface(cam, T, kq, iters=30):
    K = cam.K_center()
    rays = np.c_[(kq - K[:2, 2]) / [K[0, 0], K[1, 1]], np.ones(len(kq))] @ T[:3, :3]   # world directions
    o = -T[:3, :3].T @ T[:3, 3]
    s = np.full(len(kq), 8.0)
    for _ in range(iters):                       # fixed point on z = 8 + 0.3 sin x + 0.1 y
        p = o + rays * s[:, None]
        s = (8.0 + 0.3 * np.sin(p[:, 0]) + 0.1 * p[:, 1] - o[2]) / rays[:, 2]
    return o + rays * s[:, None]


def test_triangulation_recovers_exact_points():
    from deviloc_jax.triangulation import triangulate_matches

    poses, cam, q_T = _three_references()
    X = _facade()
    kq, kr, valid = _stack(cam, poses, q_T[0], X)
    tri = triangulate_matches(kq, kr, valid, [cam] * 3, poses)
    assert tri.ok.mean() > 0.95
    rel = np.linalg.norm(tri.pts3d[tri.ok] - np.broadcast_to(X, tri.pts3d.shape)[tri.ok], axis=1) / 8.0
    assert rel.max() < 1e-4, rel.max()
    assert set(np.unique(tri.n_views[tri.ok])) == {3} and tri.reproj_px[tri.ok].max() < 1e-3
    assert np.all(tri.pts3d[~tri.ok] == 0) and np.all(np.isinf(tri.reproj_px[~tri.ok]))


def test_triangulation_moves_linked_keypoints_along_the_local_affine_map():
    """Query keypoints a few px apart per pair still link, and the moved keypoints triangulate
    the point of the anchor's own query keypoint (reprojection well under the 2 px check)."""
    from deviloc_jax.triangulation import triangulate_matches

    poses, cam = _rig([(-1.0, 0, 0), (1.0, 0, 0)], [6, -6])
    q_T, _ = _rig([(0.0, 0.0, 0.5)], [0])
    X = _facade(1500)
    kq, kr, valid = _stack(cam, poses, q_T[0], X, q_jitter=1.5)
    tri = triangulate_matches(kq, kr, valid, [cam] * 2, poses)
    assert tri.ok.mean() > 0.9
    for v in range(2):
        truth = _backproject_to_surface(cam, q_T[0], kq[v])
        err = np.linalg.norm(tri.pts3d[v][tri.ok[v]] - truth[tri.ok[v]], axis=1)
        assert np.median(err) < 2e-3 and np.percentile(err, 95) < 1e-2     # metres at 8 m


def test_triangulation_edge_cases():
    from deviloc_jax.triangulation import TriangulationConfig, triangulate_matches

    X = _facade(200)
    q_T, _ = _rig([(0.0, 0.0, 0.5)], [0])
    # one reference: nothing to triangulate
    poses, cam = _rig([(-1.0, 0, 0)], [6])
    kq, kr, valid = _stack(cam, poses, q_T[0], X)
    assert not triangulate_matches(kq, kr, valid, [cam], poses).ok.any()
    # parallel rays: two references at one centre (a pure rotation) -> 0 deg between rays
    poses, cam = _rig([(0.0, 0, 0), (0.0, 0, 0)], [3, -3])
    kq, kr, valid = _stack(cam, poses, q_T[0], X)
    assert not triangulate_matches(kq, kr, valid, [cam] * 2, poses).ok.any()
    # a 1 m baseline at 8 m spans ~7 deg: rejected only when the bound asks for more
    poses, cam = _rig([(-0.5, 0, 0), (0.5, 0, 0)], [3, -3])
    kq, kr, valid = _stack(cam, poses, q_T[0], X)
    assert triangulate_matches(kq, kr, valid, [cam] * 2, poses).ok.mean() > 0.95
    assert not triangulate_matches(kq, kr, valid, [cam] * 2, poses, TriangulationConfig(min_angle_deg=8.0)).ok.any()
    # points behind the cameras: mirrored keypoints of points behind both -> rejected, never "triangulated"
    behind = X * [1, 1, -1]
    kq_b, kr_b = kq.copy(), kr.copy()
    for v in range(2):
        kr_b[v] = _project(cam, poses[v], behind)[0]
    tri = triangulate_matches(kq_b, kr_b, valid, [cam] * 2, poses)
    assert not (tri.ok & (np.einsum("vnj,j->vn", tri.pts3d, [0, 0, 1.0]) < 0)).any()
    # padding views may not carry matches; padded matches never become points
    with pytest.raises(ValueError, match="no camera"):
        triangulate_matches(kq, kr, valid, [cam], poses[:1])
    valid[:, ::2] = False
    tri = triangulate_matches(kq, kr, valid, [cam] * 2, poses)
    assert not tri.ok[:, ::2].any() and tri.ok[:, 1::2].mean() > 0.95


def test_triangulation_drops_the_worst_view():
    """A wrong match in one of three references: that view is dropped, the point survives from
    the other two. With only two references the same error (across the epipolar lines; two
    views cannot see an error along them) rejects the point."""
    from deviloc_jax.triangulation import triangulate_matches

    poses, cam, q_T = _three_references()
    X = _facade()
    kq, kr, valid = _stack(cam, poses, q_T[0], X)
    kr[2, :, 1] += 6.0                             # view 2 wrong everywhere by 6 px
    tri = triangulate_matches(kq, kr, valid, [cam] * 3, poses)
    # every anchor, view 2's own included, keeps the two good views
    assert tri.ok.mean() > 0.95 and np.all(tri.n_views[tri.ok] == 2)
    rel = np.linalg.norm(tri.pts3d[tri.ok] - np.broadcast_to(X, tri.pts3d.shape)[tri.ok], axis=1) / 8
    assert rel.max() < 1e-4
    kr[1, :, 1] += 6.0                             # views 0 and 1: a horizontal baseline
    two = triangulate_matches(kq[:2], kr[:2], valid[:2], [cam] * 2, poses[:2])
    assert not two.ok.any()
    # not even without an angle bound: two views are never cut to one
    from deviloc_jax.triangulation import TriangulationConfig

    assert not triangulate_matches(kq[:2], kr[:2], valid[:2], [cam] * 2, poses[:2],
                                   TriangulationConfig(min_angle_deg=0.0)).ok.any()


# ------------------------------------------------------------ lift_query, method by method
def _query_scene():
    """Two references of 12 facade points: view 0 observes points 0-2 in the map and matches all
    12; view 1 (no map points) matches points 0-5. So in view 0: 3 observed, 3 triangulated,
    6 left to PIN; in view 1: 6 triangulated, 6 padding."""
    poses, cam = _rig([(-1.0, 0, 0), (1.0, 0, 0)], [6, -6])
    q_T, _ = _rig([(0.0, 0.0, 0.5)], [0])
    X = _facade(12, seed=3)
    kq, kr, valid = _stack(cam, poses, q_T[0], X)
    valid[1, 6:] = False
    o2d = np.zeros((2, 4, 2), np.float32)
    o3d = np.zeros((2, 4, 3), np.float32)
    o2d[0, :3], o3d[0, :3] = kr[0, :3], X[:3]
    ovalid = np.array([[True] * 3 + [False], [False] * 4])
    return dict(kq=kq, kr=kr, valid=valid, obs_pts2d=o2d, obs_pts3d=o3d, obs_valid=ovalid, cameras=[cam] * 2,
                poses=poses), X


def _fake_pin(calls):
    """PIN stand-in: point (100 + v, n, 0) with confidence n / 10 for keypoint n of view v."""
    def pin(mask):
        calls.append(np.array(mask))
        v, n = np.meshgrid(np.arange(2), np.arange(12), indexing="ij")
        return np.stack([100.0 + v, n, 0 * n], -1).astype(np.float32), (n / 10).astype(np.float32)
    return pin


def test_lift_query_methods_by_hand():
    from deviloc_jax.cpa import aggregate
    from deviloc_jax.lifting import INFERRED, METHODS, OBSERVED, TRIANGULATED, lift_query
    from deviloc_jax.triangulation import TriangulationConfig, triangulate_matches

    s, X = _query_scene()
    kq, valid = s["kq"].astype(np.float32), s["valid"]
    O, T, I = OBSERVED, TRIANGULATED, INFERRED
    n = np.broadcast_to(np.arange(12), (2, 12))
    pin3d = np.stack([100.0 + np.arange(2)[:, None] + 0 * n, n, 0 * n], -1).astype(np.float32)
    pin_conf = (n / 10).astype(np.float32)
    tri = triangulate_matches(s["kq"], s["kr"], valid, s["cameras"], s["poses"])
    np.testing.assert_array_equal(tri.ok, [[True] * 6 + [False] * 6, [True] * 6 + [False] * 6])
    obs = np.zeros((2, 12, 3), np.float32)
    obs[0, :3] = X[:3]

    def run(method, timings=None, **kw):
        calls = []
        out = lift_query(method, pin=_fake_pin(calls), qt_size=2.0, conf_thr=0.25, timings=timings, **{**s, **kw})
        return out, calls

    def check(out, kind, keep):
        """out holds exactly the matches `keep` of kinds `kind`, pooled by CPA."""
        pts3d = np.where((kind == O)[..., None], obs, np.where((kind == T)[..., None], tri.pts3d, pin3d))
        conf = np.where(kind == I, pin_conf, 1.0).astype(np.float32)
        m = out.matches
        np.testing.assert_array_equal(m.kind, kind[keep])
        np.testing.assert_array_equal(m.kq, kq[keep])
        np.testing.assert_allclose(m.pts3d, pts3d[keep], rtol=1e-6)
        np.testing.assert_allclose(m.conf, conf[keep], rtol=1e-6)
        want = valid_cells(aggregate(kq[keep], pts3d[keep].astype(np.float32), conf[keep], np.ones(keep.sum(), bool),
                                     qt_size=2.0, conf_thr=0.25, max_cells=int(keep.sum())))
        for got, w in zip(out[:3], want):
            np.testing.assert_allclose(got, w, rtol=1e-6)

    # baseline: the observed points as they are, confidence 1, no PIN, no triangulation, no CPA
    timings = {}
    out, calls = run("baseline", timings)
    np.testing.assert_array_equal(out.pts2d, kq[0, :3])
    np.testing.assert_allclose(out.pts3d, X[:3], rtol=1e-6)
    assert out.conf.tolist() == [1, 1, 1] and out.conf.dtype == np.float32 and out.matches.kind.tolist() == [O] * 3
    assert calls == [] and list(timings) == ["observed"]
    # pin-only: PIN for everything not observed; confidences of 0.25 and below dropped; no CPA
    kind = np.where(valid, np.where(obs.any(-1), O, I), 0)
    out, calls = run("pin-only")
    np.testing.assert_array_equal(calls[0], valid & (kind == I))
    keep = valid & ((kind == O) | (pin_conf > 0.25))
    assert keep.sum() == 15
    np.testing.assert_array_equal(out.matches.kind, kind[keep])
    np.testing.assert_array_equal(out.pts2d, kq[keep])
    np.testing.assert_allclose(out.conf, np.where(kind == O, 1.0, pin_conf)[keep], rtol=1e-6)
    np.testing.assert_array_equal(out.pts3d[3:], pin3d[keep & (kind == I)])
    # pin-cpa: the same points, every valid one pooled (CPA applies the threshold)
    out, calls = run("pin-cpa")
    np.testing.assert_array_equal(calls[0], valid & (kind == I))
    check(out, kind, valid)
    # triangulation: the triangulated points alone (observed ones included), pooled
    timings = {"cpa": 100.0}
    out, calls = run("triangulation", timings)
    assert calls == [] and sorted(timings) == ["cpa", "observed", "triangulate"] and timings["cpa"] > 100
    assert timings["observed"] < 1 and timings["triangulate"] < 1
    check(out, np.where(tri.ok, T, 0), tri.ok)
    # deviloc: triangulated, else observed, else PIN (in cells without either)
    kind = np.where(valid, np.where(tri.ok, T, np.where(obs.any(-1), O, I)), 0)
    out, calls = run("deviloc")
    assert len(calls) == 1
    np.testing.assert_array_equal(calls[0], kind == I)
    check(out, kind, valid)
    # pin_below: PIN runs while observed + triangulated matches (12) number fewer
    out, calls = run("deviloc", pin_below=13)
    assert len(calls) == 1
    check(out, kind, valid)
    out, calls = run("deviloc", pin_below=12)
    assert calls == []
    check(out, kind, valid & (kind != I))
    with pytest.raises(ValueError) as e:
        run("pin")
    assert str(e.value) == ("lifting method must be one of ('deviloc', 'pin-cpa', 'pin-only', 'triangulation', "
                            "'baseline', 'sparse'), got 'pin'")
    # dtypes as documented; 0/1 integer masks work as booleans
    for method in METHODS:
        out, _ = run(method)
        m = out.matches
        assert (m.kq.dtype, m.pts3d.dtype, m.conf.dtype, m.kind.dtype) == (np.float32,) * 3 + (np.int8,), method
        out_int, _ = run(method, valid=valid.astype(np.int64))
        for a, b in zip(out_int.matches, m):
            np.testing.assert_array_equal(a, b)
    # the triangulation settings are the ones given; PIN's confidence exactly at conf_thr is dropped
    out, _ = run("triangulation", triangulation=TriangulationConfig(min_angle_deg=60.0))
    assert len(out.matches.kind) == 0
    out = lift_query("pin-only", pin=_fake_pin([]), qt_size=2.0, conf_thr=0.3, **s)
    assert out.matches.conf.min() == pytest.approx(0.4)


def test_deviloc_keeps_pin_points_only_in_cells_without_geometry():
    from deviloc_jax.lifting import INFERRED, TRIANGULATED, lift_query

    s, X = _query_scene()
    s["kq"] = s["kq"].copy()
    s["kq"][0, 6] = np.round(s["kq"][0, 3] / 2) * 2 + 0.3   # PIN's keypoint 6 in the cell of triangulated 3
    calls = []
    out = lift_query("deviloc", pin=_fake_pin(calls), qt_size=2.0, conf_thr=0.25, **s)
    m = out.matches
    assert calls[0][0, 6] and not (m.kind == INFERRED)[np.all(m.kq == s["kq"][0, 6].astype(np.float32), -1)].any()
    assert (m.kind == INFERRED).sum() == 5 and (m.kind == TRIANGULATED).sum() == 12   # the 3 observed too


def test_combine_and_counts_by_hand():
    from deviloc_jax.lifting import INFERRED, OBSERVED, TRIANGULATED, LiftedMatches, combine
    from deviloc_jax.triangulation import Triangulated

    valid = np.array([[True, True, True, False]])
    obs3d = np.array([[[1.0, 1, 1], [0, 0, 0], [0, 0, 0], [0, 0, 0]]])
    is_obs = np.array([[True, False, False, False]])
    tri = Triangulated(np.array([[[9.0, 9, 9], [2, 2, 2], [0, 0, 0], [7, 7, 7]]]),
                       np.array([[True, True, False, True]]), np.array([[2, 2, 0, 2]]), np.zeros((1, 4)))
    pin3d = np.full((1, 4, 3), 5.0)
    pin_conf = np.array([[0.1, 0.2, 0.3, 0.4]])
    pts3d, conf, kind = combine(valid, obs3d, is_obs, tri, pin3d, pin_conf)
    np.testing.assert_array_equal(pts3d, [[[9, 9, 9], [2, 2, 2], [5, 5, 5], [7, 7, 7]]])   # triangulated first
    np.testing.assert_array_equal(conf, np.float32([[1, 1, 0.3, 0]]))
    np.testing.assert_array_equal(kind, [[TRIANGULATED, TRIANGULATED, INFERRED, 0]])
    assert pts3d.dtype == conf.dtype == np.float32 and kind.dtype == np.int8
    for a, b in zip(combine(valid.astype(np.int64), obs3d, is_obs, tri, pin3d, pin_conf), (pts3d, conf, kind)):
        np.testing.assert_array_equal(a, b)
        assert a.dtype == b.dtype
    tri_off = tri._replace(ok=np.array([[False, True, False, True]]))     # not triangulated: observed
    pts3d, conf, kind = combine(valid, obs3d, is_obs, tri_off, pin3d, pin_conf)
    np.testing.assert_array_equal(pts3d, [[[1, 1, 1], [2, 2, 2], [5, 5, 5], [7, 7, 7]]])
    np.testing.assert_array_equal(kind, [[OBSERVED, TRIANGULATED, INFERRED, 0]])
    lm = LiftedMatches(np.zeros((5, 2)), np.zeros((5, 3)), np.ones(5), np.int8([1, 3, 3, 2, 3]))
    assert lm.counts() == {"observed": 1, "triangulated": 1, "inferred": 3}


@pytest.mark.parametrize("kw,message", [
    (dict(link_px=0.0), "TriangulationConfig needs link_px > 0, max_reproj_px > 0, min_angle_deg >= 0: "),
    (dict(max_reproj_px=0.0), "TriangulationConfig needs link_px > 0"),
    (dict(min_angle_deg=-1e-9), "TriangulationConfig needs link_px > 0"),
    (dict(affine_k=2), "affine_k must be >= 3 (an affine map has 6 unknowns), got 2"),
])
def test_triangulation_config_is_checked(kw, message):
    from deviloc_jax.triangulation import TriangulationConfig

    with pytest.raises(ValueError) as e:
        TriangulationConfig(**kw)
    assert str(e.value).startswith(message)
    assert TriangulationConfig(min_angle_deg=0.0, affine_k=3, link_px=0.5, max_reproj_px=0.5).affine_k == 3


# ------------------------------------------------------------ triangulation, step by step
def _noisy_rig(seed=0, sigma=0.3, n=60):
    """Three references seeing every point and a fourth seeing the first half; reference
    keypoints with `sigma` px noise, query keypoints exact (so linking moves nothing)."""
    poses, cam = _rig([(-1.2, 0, 0), (1.0, 0, 0), (0, 0.8, 0), (0.3, -0.6, 0)], [6, -6, 0, -2])
    q_T, _ = _rig([(0.2, 0.1, 0.5)], [1])
    X = _facade(n, seed)
    kq, kr, valid = _stack(cam, poses, q_T[0], X)
    kr += np.random.default_rng(seed).normal(0, sigma, kr.shape)
    valid[3, n // 2:] = False
    return kq, kr, valid, cam, poses, X


def _least_squares_point(rays, P, x0):
    """The point minimising the normalised-plane reprojection error of its rays (scipy)."""
    from scipy.optimize import least_squares

    def res(X):
        cam = P[:, :, :3] @ X + P[:, :, 3]
        return (cam[:, :2] / cam[:, 2:] - rays).ravel()

    return least_squares(res, x0, xtol=1e-15, ftol=1e-15, gtol=1e-15).x


def test_triangulation_refines_to_the_least_squares_point():
    """With noisy keypoints the DLT is only close; three Gauss-Newton steps reach the least-squares
    point (scipy) of the views used, the reported reprojection error is that point's worst, and a
    view that does not see the point plays no part."""
    from deviloc_jax.triangulation import TriangulationConfig, triangulate_matches

    kq, kr, valid, cam, poses, X = _noisy_rig()
    tri = triangulate_matches(kq, kr, valid, [cam] * 4, poses)
    dlt = triangulate_matches(kq, kr, valid, [cam] * 4, poses, TriangulationConfig(refine_iters=0))
    P = poses[:, :3, :]
    for v in range(3):
        for i in (1, 35, 50):                       # seen by 4 views (i < 30) or by 3
            used = [u for u in range(4) if valid[u, i]]
            assert tri.ok[v, i] and tri.n_views[v, i] == len(used)
            rays = np.stack([cam.cam_from_img(kr[u, i])[0] for u in used])
            ml = _least_squares_point(rays, P[used], X[i])
            assert np.abs(tri.pts3d[v, i] - ml).max() < 1e-9 * 8
            assert np.abs(dlt.pts3d[v, i] - ml).max() > 1e-5 * 8       # the steps matter
            # the linear start: unit-normalised rows of the system rows . (X, 1) = 0, least squares
            rows = np.concatenate([rays[:, :1] * P[used, 2] - P[used, 0], rays[:, 1:] * P[used, 2] - P[used, 1]])
            rows /= np.linalg.norm(rows, axis=1, keepdims=True)
            # (up to damped_solve's damping: 1e-9 of the mean eigenvalue over the least one)
            np.testing.assert_allclose(dlt.pts3d[v, i], np.linalg.lstsq(rows[:, :3], -rows[:, 3])[0], rtol=1e-6)
            cam_pts = P[used, :, :3] @ ml + P[used, :, 3]
            err = np.linalg.norm(cam_pts[:, :2] / cam_pts[:, 2:] - rays, axis=1) * 500.0
            assert tri.reproj_px[v, i] == pytest.approx(err.max(), rel=1e-6)
    assert tri.n_views.dtype == np.int64


def test_triangulation_thresholds_are_inclusive():
    """A point whose worst error is exactly max_reproj_px keeps all its views; one whose largest
    ray angle is exactly min_angle_deg is kept; a hair more is refused (angles computed here)."""
    from deviloc_jax.triangulation import TriangulationConfig, triangulate_matches

    kq, kr, valid, cam, poses, X = _noisy_rig(sigma=0.6)
    tri = triangulate_matches(kq, kr, valid, [cam] * 4, poses)
    i = int(np.argmax(np.where(tri.ok[0] & (tri.n_views[0] == 4), tri.reproj_px[0], 0)))
    at = triangulate_matches(kq, kr, valid, [cam] * 4, poses, TriangulationConfig(max_reproj_px=tri.reproj_px[0, i]))
    assert at.ok[0, i] and at.n_views[0, i] == 4 and at.reproj_px[0, i] == tri.reproj_px[0, i]
    centres = np.stack([-T[:3, :3].T @ T[:3, 3] for T in poses])
    d = tri.pts3d[0, i] - centres
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    angle = max(np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b)), a @ b)) for a in d for b in d)
    for delta, kept in ((-1e-6, True), (1e-6, False)):
        got = triangulate_matches(kq, kr, valid, [cam] * 4, poses, TriangulationConfig(min_angle_deg=angle + delta))
        assert got.ok[0, i] == kept
    from deviloc_jax.triangulation import _max_ray_angle

    exact = float(_max_ray_angle(tri.pts3d[0, i][None], centres, np.ones((1, 4), bool))[0])
    assert exact == pytest.approx(angle, abs=1e-9)
    assert triangulate_matches(kq, kr, valid, [cam] * 4, poses, TriangulationConfig(min_angle_deg=exact)).ok[0, i]


def test_triangulation_with_the_query_ray():
    """A known query pose adds its ray (counted in n_views, never dropped): one reference is then
    enough, and with a wrong query keypoint references are dropped, never the query."""
    from deviloc_jax.triangulation import TriangulationConfig, triangulate_matches

    poses, cam, q_T = _three_references()
    X = _facade(50)
    kq, kr, valid = _stack(cam, poses, q_T[0], X)
    one = triangulate_matches(kq[:1], kr[:1], valid[:1], [cam], poses[:1], query=(cam, q_T[0]))
    assert one.ok.all() and (one.n_views == 2).all()
    np.testing.assert_allclose(one.pts3d[0], X, rtol=1e-6, atol=1e-6)
    three = triangulate_matches(kq, kr, valid, [cam] * 3, poses, TriangulationConfig(min_views=4),
                                query=(cam, q_T[0]))
    assert three.ok.all() and (three.n_views == 4).all()
    kq_bad = kq.copy()
    kq_bad[:, :, 1] += 6.0                           # the query ray misses by 6 px
    bad = triangulate_matches(kq_bad, kr, valid, [cam] * 3, poses, query=(cam, q_T[0]))
    assert (bad.n_views[bad.ok] == 2).all() and (bad.reproj_px[bad.ok] <= 2).all()
    assert triangulate_matches(kq_bad, kr, valid, [cam] * 3, poses).ok.mean() > 0.95   # without it: fine


def test_triangulation_views_with_few_or_no_matches():
    from deviloc_jax.triangulation import triangulate_matches

    poses, cam, q_T = _three_references()
    X = _facade(12, seed=3)
    kq, kr, valid = _stack(cam, poses, q_T[0], X)
    # view 0 sees all; view 1 only points 0-2 (three: enough to fit its affine map); view 2 none
    v3 = valid.copy()
    v3[1, 3:], v3[2] = False, False
    tri = triangulate_matches(kq, kr, v3, [cam] * 3, poses)
    np.testing.assert_array_equal(tri.ok[0], np.arange(12) < 3)
    np.testing.assert_array_equal(tri.ok[1], np.arange(12) < 3)
    # two: view 1 builds no tree (view 0's anchors cannot link into it); its own anchors still link
    v2 = v3.copy()
    v2[1, 2] = False
    tri = triangulate_matches(kq, kr, v2, [cam] * 3, poses)
    assert not tri.ok[0].any() and tri.ok[1, :2].all()
    # views in the order: none, one match (point 0), all; the loop goes on past the empty one,
    # and the single anchor links into the last view
    v1 = v3.copy()
    v1[1, 1:] = False
    order = [2, 1, 0]
    tri = triangulate_matches(kq[order], kr[order], v1[order], [cam] * 3, poses[order])
    np.testing.assert_array_equal(tri.ok[1], np.arange(12) < 1)
    assert not tri.ok[2].any()                  # view 1's single match builds no tree to link into
    # views sharing nothing with the anchor's view do not stop the search in later views
    vs = valid.copy()
    vs[1, :6], vs[0, 6:], vs[2, 6:] = False, False, False       # view 1: points 6-11; views 0, 2: 0-5
    tri = triangulate_matches(kq, kr, vs, [cam] * 3, poses)
    np.testing.assert_array_equal(tri.ok[0], np.arange(12) < 6)
    with pytest.raises(ValueError) as e:
        triangulate_matches(kq, kr, valid, [cam], poses[:1])
    assert str(e.value) == "2 views have valid matches but no camera"


def test_triangulation_drops_a_view_for_a_single_point():
    """Only point 5 is wrong in view 2: its anchors (the one row that needs a drop) are
    re-triangulated from the two good views; every other point keeps three."""
    from deviloc_jax.triangulation import triangulate_matches

    poses, cam, q_T = _three_references()
    X = _facade(12, seed=3)
    kq, kr, valid = _stack(cam, poses, q_T[0], X)
    kr[2, 5, 1] += 6.0
    tri = triangulate_matches(kq, kr, valid, [cam] * 3, poses)
    assert tri.ok[:2].all() and (tri.n_views[:2, 5] == 2).all()
    assert (np.delete(tri.n_views[:2], 5, axis=1) == 3).all()
    np.testing.assert_allclose(tri.pts3d[0, 5], X[5], rtol=1e-6)


def test_triangulation_of_a_close_scene_links_at_the_strict_radius():
    """The same rig scaled to a 0.4 m scene (depths below 1) triangulates as well; query keypoints
    exactly link_px apart do not link (strictly closer), a hair closer they do."""
    from deviloc_jax.triangulation import triangulate_matches

    poses, cam = _rig([(-0.05, 0, 0), (0.05, 0, 0)], [6, -6])
    q_T, _ = _rig([(0.0, 0.0, 0.025)], [0])
    X = _facade(12, seed=3) / 20
    kq = np.stack([_project(cam, q_T[0], X)[0]] * 2)
    kr = np.stack([_project(cam, T, X)[0] for T in poses])
    valid = np.ones((2, 12), bool)
    assert (_project(cam, poses[0], X)[1] < 1).all()
    tri = triangulate_matches(kq, kr, valid, [cam] * 2, poses)
    assert tri.ok.all()
    np.testing.assert_allclose(tri.pts3d[0], X, rtol=1e-6)
    kq = np.round(kq)                                # integer positions: exact distances
    kq[1, 0] = kq[0, 0] + [4.0, 0.0]
    assert not triangulate_matches(kq, kr, valid, [cam] * 2, poses).ok[:, 0].any()
    kq[1, 0] = kq[0, 0] + [3.99, 0.0]
    assert triangulate_matches(kq, kr, valid, [cam] * 2, poses).ok[:, 0].all()


def test_triangulation_of_float32_keypoints_is_float64():
    from deviloc_jax.triangulation import triangulate_matches

    poses, cam = _rig([(-1.0, 0, 0), (1.0, 0, 0)], [6, -6])
    q_T, _ = _rig([(0.0, 0.0, 0.5)], [0])
    kq, kr, valid = _stack(cam, poses, q_T[0], _facade(300), q_jitter=1.5)
    kq, kr = kq.astype(np.float32), kr.astype(np.float32)
    a = triangulate_matches(kq, kr, valid, [cam] * 2, poses.astype(np.float32))
    poses32 = poses.astype(np.float32).astype(np.float64)
    b = triangulate_matches(kq.astype(np.float64), kr.astype(np.float64), valid, [cam] * 2, poses32)
    assert a.ok.mean() > 0.9
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    # the query pose as float32, too
    qa = triangulate_matches(kq[:1], kr[:1], valid[:1], [cam], poses32[:1], query=(cam, q_T[0].astype(np.float32)))
    qb = triangulate_matches(kq[:1].astype(np.float64), kr[:1].astype(np.float64), valid[:1], [cam], poses32[:1],
                             query=(cam, q_T[0].astype(np.float32).astype(np.float64)))
    assert qa.ok.mean() > 0.9
    for x, y in zip(qa, qb):
        np.testing.assert_array_equal(x, y)


class _BlindCamera:
    """A camera that cannot unproject keypoints right of x = 300 (NaN, as some distortion models
    outside their domain)."""

    def __init__(self, cam):
        self.cam = cam

    def K(self):
        return self.cam.K()

    def cam_from_img(self, xy):
        out = self.cam.cam_from_img(xy)
        out[np.asarray(xy)[:, 0] > 300] = np.nan
        return out


def test_triangulation_ignores_keypoints_its_camera_cannot_unproject():
    import warnings

    from deviloc_jax.triangulation import triangulate_matches

    poses, cam, q_T = _three_references()
    X = _facade(100)
    kq, kr, valid = _stack(cam, poses, q_T[0], X)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        tri = triangulate_matches(kq, kr, valid, [cam, cam, _BlindCamera(cam)], poses)
    blind = kr[2, :, 0] > 300
    assert 10 < blind.sum() < 90
    assert (tri.n_views[:2][:, blind] == 2).all() and (tri.n_views[:2][:, ~blind] == 3).all()
    np.testing.assert_allclose(tri.pts3d[0], X, rtol=1e-6)


def test_degenerate_triangulation_raises_no_warnings():
    """Parallel rays, points behind the cameras and a point at a camera centre give no
    floating-point warnings (they are rejected, not computed with inf / NaN noise)."""
    import warnings

    from deviloc_jax.triangulation import _max_ray_angle, _reprojection, triangulate_matches

    X = _facade(50)
    q_T, _ = _rig([(0.0, 0.0, 0.5)], [0])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        poses, cam = _rig([(0.0, 0, 0), (0.0, 0, 0)], [3, -3])
        kq, kr, valid = _stack(cam, poses, q_T[0], X)
        assert not triangulate_matches(kq, kr, valid, [cam] * 2, poses).ok.any()
        kr[1] = kr[0] + [0.0, 0.0]
        triangulate_matches(kq, kr, valid, [cam] * 2, poses)
        P = poses[:, :3]
        side = poses[0, :3, :3].T @ [1.0, 0, 0]        # in the cameras' z = 0 plane
        err, z = _reprojection(np.array([[0.0, 0, 0], [0.0, 0.0, 8.0], side]), np.zeros((3, 2, 2)), P,
                               np.full(2, 500.0))
        assert np.isinf(err[0]).all() and z[0].tolist() == [0, 0] and np.isfinite(err[1]).all()
        assert np.isinf(err[2, 0]) and z[2, 0] == 0
        centres = np.zeros((2, 3))
        assert np.isfinite(_max_ray_angle(np.zeros((1, 3)), centres, np.ones((1, 2), bool))).all()


def test_max_ray_angle_by_hand():
    """Only pairs of used views count; opposite rays are 180 deg and identical rays 0 deg (never
    NaN from a cosine rounded past +-1)."""
    from deviloc_jax.triangulation import _max_ray_angle

    centres = np.array([[0.0, 0, 0], [1.0, 0, 0], [-50.0, 0, 0], [2.0, 0, 0]])
    X = np.array([[0.0, 0, 1.0]])
    got = _max_ray_angle(X, centres, np.array([[True, True, False, False]]))
    assert got[0] == pytest.approx(45.0, abs=1e-12)
    assert _max_ray_angle(X, centres, np.array([[True, True, True, False]]))[0] > 80
    assert _max_ray_angle(np.array([[1.0, 0, 0]]), centres[[0, 3]], np.ones((1, 2), bool))[0] == pytest.approx(180.0)
    # rays whose normalised dot product rounds past +1 (identical) or -1 (opposite)
    def cosines(d):
        d = d[None] / (np.linalg.norm(d[None], axis=-1, keepdims=True) + 1e-300)
        return np.einsum("avi,awi->avw", d, d)

    rng = np.random.default_rng(0)
    x = next(x for x in rng.normal(size=(1000, 3)) if cosines(np.stack([x, x])).max() > 1)
    assert _max_ray_angle(x[None], np.zeros((2, 3)), np.ones((1, 2), bool))[0] == 0.0
    x = next(x for x in rng.normal(size=(1000, 3)) if cosines(np.stack([x, -x])).min() < -1)
    assert _max_ray_angle(np.zeros((1, 3)), np.stack([-x, x]), np.ones((1, 2), bool))[0] == 180.0


def test_local_jacobian_of_exact_affine_neighbourhoods():
    from deviloc_jax.triangulation import _local_jacobian

    rng = np.random.default_rng(0)
    J = np.array([[1.1, 0.2], [-0.3, 0.9]])
    src = rng.uniform(-2, 2, (3, 16, 2)) + [[[100, 50]], [[0, 0]], [[7, -3]]]
    dst = src @ J + [5.0, -2.0]
    np.testing.assert_allclose(_local_jacobian(src, dst), np.broadcast_to(J, (3, 2, 2)), atol=1e-6)
    line = np.stack([np.arange(16.0), np.zeros(16)], -1)[None]      # collinear: still finite
    assert np.isfinite(_local_jacobian(line, line * 2)).all()


def test_gauss_newton_on_an_exactly_singular_system_keeps_the_point():
    # Two cameras whose centres and the point lie on one line: both rays are (1, 1), the normal
    # matrix J^T J has the exact null direction (1, 1, 1) and an undamped solve raises.
    from deviloc_jax.triangulation import _gauss_newton

    e = 2.0 ** -20
    P = np.stack([np.c_[np.eye(3), np.zeros(3)], np.c_[np.eye(3), np.full(3, e)]])
    X = np.full((1, 3), e)
    rays, use = np.ones((1, 2, 2)), np.ones((1, 2), bool)
    cam = np.einsum("vij,aj->avi", P[:, :, :3], X) + P[None, :, :, 3]
    J = (P[None, :, :2, :3] - (cam[..., :2] / cam[..., 2:])[..., None] * P[None, :, 2:3, :3]) / cam[..., 2:, None]
    H = np.einsum("avki,avkj->aij", J, J)[0]
    with pytest.raises(np.linalg.LinAlgError):
        np.linalg.solve(H + 1e-12 * np.eye(3), np.ones(3))        # what the Gauss-Newton step used to do
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out = _gauss_newton(X.copy(), rays, P, use, iters=3)
    np.testing.assert_allclose(out, X, rtol=1e-9)


def test_damped_solve_never_raises():
    # Gauss-Newton's right side J^T r lies in the range of H = J^T J: no step along H's null space.
    from deviloc_jax.triangulation import damped_solve

    H = np.stack([np.zeros((3, 3)), np.diag([1.0, 1.0, 0.0]), np.diag([np.nan, 1, 1]), np.diag([2.0, 4, 8])])
    b = np.array([[0.0, 0, 0], [1, 1, 0], [1, 1, 1], [1, 1, 1]])
    x = damped_solve(H, b)
    np.testing.assert_array_equal(x[0], 0.0)
    np.testing.assert_allclose(x[1], [1, 1, 0], rtol=1e-8)
    np.testing.assert_array_equal(x[2], 0.0)                   # non-finite rows: no step
    np.testing.assert_allclose(x[3], [0.5, 0.25, 0.125], rtol=1e-8)


def test_cell_kinds_follow_cpa_cells():
    """`cell_kinds` says, in CPA's order, which kinds of match each cell holds: checked against the
    cells `cpa.aggregate` returns (each pooled keypoint lies in its members' cell)."""
    from deviloc_jax.cpa import aggregate, valid_cells
    from deviloc_jax.lifting import INFERRED, OBSERVED, TRIANGULATED, cell_kinds

    rng = np.random.default_rng(7)
    n, qt = 600, 4.0
    kq = rng.integers(0, 60, (n, 2)).astype(np.float32) + rng.uniform(-0.4, 0.4, (n, 2)).astype(np.float32)
    kind = rng.choice(np.array([OBSERVED, TRIANGULATED, INFERRED], np.int8), n, p=[0.2, 0.2, 0.6])
    conf = np.where(kind == INFERRED, rng.uniform(0, 1, n), 1.0).astype(np.float32)
    pts3d = rng.normal(size=(n, 3)).astype(np.float32)
    m2d, _, _ = valid_cells(aggregate(kq, pts3d, conf, np.ones(n, bool), qt_size=qt, conf_thr=0.1, max_cells=n))
    holds = cell_kinds(kq, conf, kind, qt, 0.1)
    geometric, observed = holds[:, OBSERVED] | holds[:, TRIANGULATED], holds[:, OBSERVED]
    assert len(holds) == len(m2d)
    assert 0 < observed.sum() < geometric.sum() < len(m2d)
    cell_of = np.round(kq / qt).astype(int)
    for j, c in enumerate(np.round(m2d / qt).astype(int)):
        members = (cell_of == c).all(1) & (conf > 0.1)
        assert members.any() and geometric[j] == (kind[members] != INFERRED).any()
        assert observed[j] == (kind[members] == OBSERVED).any()
        assert holds[j, INFERRED] == (kind[members] == INFERRED).any()


def test_snapped_query_keypoints_follow_the_local_affine_map():
    """Where the pair's map is affine (kq = kr A + b), a query keypoint whose reference keypoint snapped
    onto an observation o moves exactly to o A + b; keypoints that snap onto nothing stay."""
    from deviloc_jax.lifting import observed_points, snapped_query_keypoints

    rng = np.random.default_rng(3)
    A, b = np.array([[1.1, 0.05], [-0.1, 0.9]]), np.array([12.0, -7.0])
    kr = rng.uniform(0, 500, (2, 300, 2))
    kq = kr @ A + b
    valid = np.ones((2, 300), bool)
    valid[1, 250:] = False                                         # padding stays as it is
    o2d = np.concatenate([kr[:, :100] + rng.uniform(-2.5, 2.5, (2, 100, 2)), rng.uniform(0, 500, (2, 20, 2)) + 1e4], 1)
    ovalid = np.ones((2, 120), bool)
    _, is_obs, obs_xy = observed_points(kr, valid, o2d, np.zeros(o2d.shape[:2] + (3,)), ovalid, 4.0, return_xy=True)
    out = snapped_query_keypoints(kq, kr, valid, obs_xy, is_obs)
    d = np.linalg.norm(kr[:, :, None] - o2d[:, None], axis=-1)                # [2, 300, 120]
    near = np.take_along_axis(o2d, d.argmin(-1)[..., None], 1)               # each keypoint's nearest observation
    snaps = (d.min(-1) < 4.0) & valid
    assert snaps[:, :100].all() and snaps[:, 100:].mean() < 0.1
    np.testing.assert_allclose(out[snaps], (near @ A + b)[snaps], atol=1e-3)
    np.testing.assert_array_equal(out[~snaps], kq[~snaps].astype(np.float32))
