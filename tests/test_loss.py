"""DevilocLoss: golden value and gradients, padding, masking rules."""
import jax
import jax.numpy as jnp
import numpy as np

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
