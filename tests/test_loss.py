"""DevilocLoss: golden value and gradients, padding, masking rules."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from deviloc_jax.crosscheck.core import check_loss
from deviloc_jax.loss import deviloc_loss, query_loss_terms

_vg = jax.jit(jax.value_and_grad(deviloc_loss, argnums=(1, 2)))
_terms = jax.jit(jax.vmap(query_loss_terms))
_loss = jax.jit(deviloc_loss)


def test_matches_pytorch_reference(reference):
    checks = check_loss(reference)
    assert [c.quantity for c in checks] == ["loss", "grad_pts3d", "grad_conf"]
    bad = [c for c in checks if not c.passed]
    assert not bad, bad


def _load(reference):
    d = np.load(reference / "loss.npz")
    b, n = d["pts2d"].shape[:2]
    return dict(pts2d=d["pts2d"], pts3d=d["pts3d"], conf=d["conf"][..., 0], valid=np.ones((b, n), bool),
                depth=d["depth"][:, 0], K=d["K"], T=d["T"])


ORDER = ("pts2d", "pts3d", "conf", "valid", "depth", "K", "T")


def test_padding_does_not_change_loss_or_grads(reference):
    x = _load(reference)
    loss, (g3, gc) = _vg(*(x[k] for k in ORDER))
    rng = np.random.default_rng(0)
    b, n = x["valid"].shape
    p = 40
    pad = dict(x)
    pad["pts2d"] = np.concatenate([x["pts2d"], rng.uniform(0, 100, (b, p, 2)).astype(np.float32)], 1)
    pad["pts3d"] = np.concatenate([x["pts3d"], rng.normal(size=(b, p, 3)).astype(np.float32)], 1)
    pad["conf"] = np.concatenate([x["conf"], np.ones((b, p), np.float32)], 1)   # conf 1: log(1 - c) = -inf
    pad["valid"] = np.arange(n + p)[None].repeat(b, 0) < n
    lp, (g3p, gcp) = _vg(*(pad[k] for k in ORDER))
    np.testing.assert_allclose(lp, loss, rtol=1e-6)
    np.testing.assert_allclose(g3p[:, :n], g3, rtol=1e-5, atol=1e-12)
    np.testing.assert_allclose(gcp[:, :n], gc, rtol=1e-5, atol=1e-12)
    assert np.all(np.asarray(g3p[:, n:]) == 0) and np.all(np.asarray(gcp[:, n:]) == 0)


def test_observed_points_and_missing_depth_are_not_supervised(reference):
    x = _load(reference)
    _, _, n_sup = _terms(*(x[k] for k in ORDER))
    n_sup = n_sup[0]
    d = x["depth"][0]
    px = np.round(x["pts2d"][0]).astype(int)
    inside = (px[:, 0] >= 0) & (px[:, 0] < d.shape[1]) & (px[:, 1] >= 0) & (px[:, 1] < d.shape[0])
    has_depth = np.zeros(len(px), bool)
    has_depth[inside] = d[px[inside, 1], px[inside, 0]] > 0
    want = int(np.sum(has_depth & (x["conf"][0] < 1 - 1e-3)))
    assert int(n_sup) == want and want < len(px)


def test_few_points_drop_the_point_term(reference):
    x = _load(reference)
    valid = np.zeros_like(x["valid"])
    valid[:, 20:60] = True     # 40 supervised candidates <= 50: point term off, BCE still on
    point, bce, n = _terms(*(x[k] if k != "valid" else valid for k in ORDER))
    assert np.all(np.asarray(n) <= 40) and np.all(np.asarray(point) == 0) and np.all(np.asarray(bce) > 0)
    empty = np.zeros_like(x["valid"])
    loss, (g3, gc) = _vg(*(x[k] if k != "valid" else empty for k in ORDER))
    assert float(loss) == 0 and np.all(np.asarray(g3) == 0) and np.all(np.asarray(gc) == 0)


def test_weight_loss_scales():
    rng = np.random.default_rng(1)
    b, n, h, w = 1, 80, 12, 16
    K = np.array([[[10.0, 0, 8], [0, 10, 6], [0, 0, 1]]], np.float32)
    T = np.eye(4, dtype=np.float32)[None]
    depth = rng.uniform(1, 3, (b, h, w)).astype(np.float32)
    pts2d = rng.uniform(0, 11, (b, n, 2)).astype(np.float32)
    pts3d = rng.normal(size=(b, n, 3)).astype(np.float32) + np.float32(2)
    conf = rng.uniform(0.1, 0.9, (b, n)).astype(np.float32)
    args = (jnp.asarray(pts2d), jnp.asarray(pts3d), jnp.asarray(conf), jnp.ones((b, n), bool), jnp.asarray(depth),
            jnp.asarray(K), jnp.asarray(T))
    one = _loss(*args)
    np.testing.assert_allclose(_loss(*args, weight_loss=2.5), 2.5 * one, rtol=1e-6)
    assert float(one) > 0


def _numpy_terms(pts2d, pts3d, conf, valid, depth, K, T):
    """DevilocLoss of one query in float64 numpy, written from its definition."""
    px = np.round(pts2d).astype(int)
    H, W = depth.shape
    inside = (px[:, 0] >= 0) & (px[:, 0] < W) & (px[:, 1] >= 0) & (px[:, 1] < H)
    d = np.zeros(len(px))
    d[inside] = depth[px[inside, 1], px[inside, 0]]
    m = valid & (d > 0) & (conf < 1 - 1e-3)
    gt = np.c_[pts2d, np.ones(len(pts2d))] @ np.linalg.inv(K).T * d[:, None]
    scale = max(np.std(gt[m, 2]), 1e-6)                          # population std (ddof 0)
    cam = pts3d @ T[:3, :3].T + T[:3, 3]
    point = np.mean(np.linalg.norm(cam[m] / scale - gt[m] / scale, axis=1)) if m.sum() > 50 else 0.0
    proj = cam[:, :2] / cam[:, 2:] @ K[:2, :2].T + K[:2, 2]
    label = (np.linalg.norm(pts2d - proj, axis=1) < 8).astype(float)
    c = conf[m]
    bce = -np.mean(label[m] * np.log(c) + (1 - label[m]) * np.log1p(-c)) if m.any() else 0.0
    return point, bce, int(m.sum())


def _query(n, seed=0, px_err=None):
    rng = np.random.default_rng(seed)
    h, w = 40, 50
    K = np.array([[60.0, 0, 25], [0, 61, 20], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3] = np.array([[np.cos(0.2), 0, np.sin(0.2)], [0, 1, 0], [-np.sin(0.2), 0, np.cos(0.2)]])
    T[:3, 3] = [0.3, -0.1, 0.5]
    depth = rng.uniform(2, 5, (h, w))
    pts2d = np.c_[rng.integers(0, w, n), rng.integers(0, h, n)].astype(float) + rng.uniform(-0.3, 0.3, (n, 2))
    d = depth[np.round(pts2d[:, 1]).astype(int).clip(0, h - 1), np.round(pts2d[:, 0]).astype(int).clip(0, w - 1)]
    d = d * rng.uniform(0.9, 1.1, n)
    if px_err is not None:                # move the first keypoints' points by exactly px_err pixels
        pts_proj = pts2d.copy()
        pts_proj[: len(px_err), 0] += px_err
    else:
        pts_proj = pts2d + rng.normal(0, 6, (n, 2))
    cam = np.c_[pts_proj, np.ones(n)] @ np.linalg.inv(K).T * d[:, None]
    pts3d = (cam - T[:3, 3]) @ T[:3, :3]
    conf = rng.uniform(0.05, 0.95, n)
    return pts2d, pts3d, conf, np.ones(n, bool), depth, K, T


def test_loss_terms_equal_an_independent_numpy_reference():
    for n in (50, 51, 120):                     # the point term needs more than 50 supervised points
        q = _query(n, seed=n)
        want = _numpy_terms(*q)
        point, bce, m = _terms(*(np.asarray(a, np.float32)[None] for a in q))
        assert int(m[0]) == want[2] == n and m.dtype == jnp.int32
        np.testing.assert_allclose([float(point[0]), float(bce[0])], want[:2], rtol=2e-5, atol=1e-7)
        assert (float(point[0]) > 0) == (n > 50)


def test_confidence_label_is_strictly_under_8px():
    """Keypoints exactly 8 px (in float32) from their point's projection are labelled wrong
    (label 0), those 1 ulp closer right: the BCE of one supervised match tells which."""
    from deviloc_jax.geometry import project

    rng = np.random.default_rng(5)
    n, h, w = 60, 48, 64
    K = np.array([[50.0, 0, 32], [0, 50, 24], [0, 0, 1]], np.float32)
    T = np.eye(4, dtype=np.float32)
    pts3d = np.c_[rng.uniform(-0.4, 0.4, (n, 2)), rng.uniform(2, 3, n)].astype(np.float32)
    P = np.asarray(jax.jit(project)(K, T, pts3d)[0])                 # float32 projections, as the loss sees them
    pts2d = P.copy()
    pts2d[:, 0] = P[:, 0] - np.float32(8)                            # exactly 8 px in float32 (exact subtraction)
    pts2d[1::2, 0] = np.nextafter(pts2d[1::2, 0], P[1::2, 0])        # one ulp under 8 px
    assert np.all((P[:, 0] - pts2d[:, 0])[::2] == 8) and np.all((P[:, 0] - pts2d[:, 0])[1::2] < 8)
    conf = np.full(n, 0.3, np.float32)
    for i in range(2):                                               # one supervised match at a time
        m = np.zeros((h, w), np.float32)
        x, y = np.round(pts2d[i]).astype(int)
        m[y, x] = 2.5
        valid = np.zeros(n, bool)
        valid[i] = True
        _, bce, sup = _terms(pts2d[None], pts3d[None], conf[None], valid[None], m[None], K[None], T[None])
        assert int(sup[0]) == 1
        want = -np.log(1 - 0.3) if i % 2 == 0 else -np.log(0.3)      # 8 px: wrong; under: right
        np.testing.assert_allclose(float(bce[0]), want, rtol=1e-6)


def test_bce_clamps_its_logs_at_minus_100_as_torch():
    from deviloc_jax.loss import _bce

    p = jnp.array([0.0, 1.0, 0.0, 1.0])
    y = jnp.array([1.0, 0.0, 0.0, 1.0])
    # log(0) is clamped to -100 on either side; the other side's weight is 0
    np.testing.assert_array_equal(np.asarray(_bce(p, y)), [100.0, 100.0, 0.0, 0.0])


def test_depths_below_one_are_supervised():
    """Any positive depth counts (a scene in metres, or normalised depths), only 0 is missing."""
    q = list(_query(60, seed=3))
    q[4] = np.where(q[4] > 0, 0.5, 0.0).astype(np.float32)          # every measured depth 0.5
    _, _, m = _terms(*(np.asarray(a, np.float32)[None] for a in q))
    assert int(m[0]) == 60


def test_confidence_exactly_at_the_observed_threshold_is_not_supervised():
    """Observed points carry conf 1; the mask keeps conf < 1 - 1e-3 strictly (float32 rounding of
    the threshold included), so a match at exactly that value is not supervised, one ulp under is."""
    q = list(_query(60, seed=4))
    thr = np.float32(1 - 1e-3)
    q[2] = np.full(60, 0.5, np.float32)
    q[2][:3] = thr
    q[2][3:5] = np.nextafter(thr, np.float32(0))
    _, _, m = _terms(*(np.asarray(a, np.float32)[None] for a in q))
    assert int(m[0]) == 57


def test_confidence_label_radius():
    """Points projecting 3 px from their keypoints: label 1 for radii 8 (upstream) and 3.5 px, 0 for
    2.5 and 2 px; the BCE term is then -log(c) or -log(1 - c)."""
    K = np.array([[100.0, 0, 32], [0, 100, 32], [0, 0, 1]], np.float32)
    uv = np.stack(np.meshgrid(np.arange(8, 56, 6.0), np.arange(8, 56, 6.0)), -1).reshape(-1, 2).astype(np.float32)
    z = 2.0
    pts3d = np.concatenate([(uv + [3.0, 0.0] - 32) / 100 * z, np.full((len(uv), 1), z)], 1).astype(np.float32)
    conf = np.full(len(uv), 0.3, np.float32)
    args = (uv, pts3d, conf, np.ones(len(uv), bool), np.full((64, 64), z, np.float32), K, np.eye(4, dtype=np.float32))
    terms = jax.jit(query_loss_terms, static_argnames="label_px")
    bce = {r: float(terms(*args, label_px=r)[1]) for r in (8.0, 3.5, 2.5, 2.0)}
    assert bce[8.0] == pytest.approx(-np.log(0.3), rel=1e-5) and bce[3.5] == pytest.approx(-np.log(0.3), rel=1e-5)
    assert bce[2.5] == pytest.approx(-np.log(0.7), rel=1e-5) and bce[2.0] == pytest.approx(-np.log(0.7), rel=1e-5)
    assert float(jax.jit(query_loss_terms)(*args)[1]) == pytest.approx(bce[8.0])        # default: upstream's 8 px
    batched = [a[None] for a in args]
    point = float(query_loss_terms(*args)[0])
    assert float(_loss(*batched, 1.0, 2.0)) == pytest.approx(0.5 * bce[2.0] + point, rel=1e-5)
    # 40 points (no point term below 51): the batched loss is the BCE of the radius it is given
    few = [a[:40] for a in args[:4]] + list(args[4:])
    for r in (2.0, 8.0):
        assert float(_loss(*(a[None] for a in few), 1.0, r)) == pytest.approx(0.5 * bce[r], rel=1e-5)
