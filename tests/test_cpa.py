"""CPA: golden outputs, cell order, overflow reporting, padding, gradients, retracing."""
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from deviloc_jax.cpa import CPAOverflowError, aggregate, check_dropped, cpa, valid_cells
from deviloc_jax.crosscheck.core import check_cpa


def test_matches_pytorch_reference(reference):
    checks = check_cpa(reference)
    assert len(checks) == 4 * 5
    bad = [c for c in checks if not c.passed]
    assert not bad, bad


def _toy():
    # cells with qt 2: (0,0) x2, (2,0), (0,2) -> sorted order (0,0), (0,2), (2,0); conf 0.05 dropped in eval
    pts2d = np.array([[0.4, 0.2], [2.2, 0.0], [0.0, 2.4], [-0.6, 0.9], [7.0, 7.0]], np.float32)
    pts3d = np.arange(15, dtype=np.float32).reshape(5, 3)
    conf = np.array([0.5, 0.8, 0.6, 0.25, 0.05], np.float32)
    return pts2d, pts3d, conf


def test_known_cells_order_and_weighting():
    pts2d, pts3d, conf = _toy()
    res = cpa(pts2d, pts3d, conf, np.ones(5, bool), qt_size=2.0, conf_thr=0.1, max_cells=8)
    assert int(res.n_cells) == 3 and int(res.n_dropped) == 0
    p2, p3, c = valid_cells(res)
    mc = (0.5 + 0.25) / 2
    np.testing.assert_allclose(c, [mc, 0.6, 0.8], rtol=1e-6)
    want0 = (0.5 * pts3d[0] + 0.25 * pts3d[3]) / 2 / (mc + 1e-6)
    np.testing.assert_allclose(p3, [want0, pts3d[2] * 0.6 / (0.6 + 1e-6), pts3d[1] * 0.8 / (0.8 + 1e-6)],
                               rtol=1e-6)
    np.testing.assert_allclose(p2[1], pts2d[2] * 0.6 / (0.6 + 1e-6), rtol=1e-6)
    assert not np.asarray(res.valid)[3:].any()
    train = cpa(pts2d, pts3d, conf, np.ones(5, bool), qt_size=2.0, conf_thr=None, max_cells=8)
    assert int(train.n_cells) == 4  # the low-confidence (8, 8) cell is kept in training


def test_round_half_to_even():
    # 1.0/2 = 0.5 -> 0 and 3.0/2 = 1.5 -> 2 (torch.round), so x=1 and x=-1 share cell 0, x=3 is alone
    pts2d = np.array([[1.0, 0], [-1.0, 0], [3.0, 0]], np.float32)
    res = cpa(pts2d, np.zeros((3, 3), np.float32), np.ones(3, np.float32), np.ones(3, bool), qt_size=2.0,
              conf_thr=None, max_cells=4)
    assert int(res.n_cells) == 2


def test_overflow_is_reported_never_silent():
    pts2d, pts3d, conf = _toy()
    res = cpa(pts2d, pts3d, conf, np.ones(5, bool), qt_size=2.0, conf_thr=None, max_cells=2)
    assert int(res.n_cells) == 4 and int(res.n_dropped) == 2
    with pytest.raises(CPAOverflowError, match="max_cells=2"):
        aggregate(pts2d, pts3d, conf, np.ones(5, bool), qt_size=2.0, conf_thr=None, max_cells=2)
    with pytest.warns(RuntimeWarning, match="2 cells dropped"):
        aggregate(pts2d, pts3d, conf, np.ones(5, bool), qt_size=2.0, conf_thr=None, max_cells=2, on_overflow="warn")
    with pytest.raises(CPAOverflowError, match="4 cells but max_cells=2"):
        valid_cells(res)
    with pytest.warns(RuntimeWarning, match="2 cells dropped"):                  # valid_cells passes it on
        rows = valid_cells(res, on_overflow="warn")
    assert len(rows[0]) == 2
    with pytest.raises(CPAOverflowError):
        check_dropped(res)                                                        # raising is the default
    with pytest.raises(ValueError, match="on_overflow"):
        check_dropped(res, "ignore")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        aggregate(pts2d, pts3d, conf, np.ones(5, bool), qt_size=2.0, conf_thr=None, max_cells=4)


def test_padding_is_ignored():
    rng = np.random.default_rng(0)
    n, pad = 300, 50
    pts2d = rng.uniform(0, 40, (n + pad, 2)).astype(np.float32)
    pts3d = rng.normal(size=(n + pad, 3)).astype(np.float32)
    conf = rng.uniform(0, 1, n + pad).astype(np.float32)
    valid = np.arange(n + pad) < n
    a = cpa(pts2d, pts3d, conf, valid, qt_size=2.0, conf_thr=0.1, max_cells=n + pad)
    b = cpa(pts2d[:n], pts3d[:n], conf[:n], np.ones(n, bool), qt_size=2.0, conf_thr=0.1, max_cells=n + pad)
    assert int(a.n_cells) == int(b.n_cells) < n
    for x, y in zip(valid_cells(a), valid_cells(b)):
        np.testing.assert_array_equal(x, y)
    # permuting the valid inputs only changes float summation order
    perm = rng.permutation(n)
    c = cpa(pts2d[perm], pts3d[perm], conf[perm], np.ones(n, bool), qt_size=2.0, conf_thr=0.1, max_cells=n + pad)
    for x, y in zip(valid_cells(a), valid_cells(c)):
        np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6)


def test_gradients_in_pts3d_and_conf():
    pts2d, pts3d, conf = _toy()

    def f(p3, c):
        r = cpa(pts2d, p3, c, np.ones(5, bool), qt_size=2.0, conf_thr=None, max_cells=8)
        return jnp.sum(r.pts3d[:, 0] * (jnp.arange(8.0) + 1)) + jnp.sum(r.conf)

    g3, gc = jax.jit(jax.grad(f, argnums=(0, 1)))(pts3d, conf)
    # cells in order: (0,0) <- rows 0, 3; (0,1) <- row 2; (1,0) <- row 1; (4,4) <- row 4
    s0 = 0.75 / 2 + 1e-6
    np.testing.assert_allclose(g3[:, 0], [0.5 / 2 / s0, 3 * 0.8 / (0.8 + 1e-6), 2 * 0.6 / (0.6 + 1e-6),
                                          0.25 / 2 / s0, 4 * 0.05 / (0.05 + 1e-6)], rtol=1e-5)
    assert np.all(np.asarray(g3[:, 1:]) == 0)
    # d/dc0 of the cell-0 weighted mean of x (0 and 9, weights 0.5 and 0.25) plus d mean-conf / dc0
    p0, p3 = pts3d[0, 0], pts3d[3, 0]
    want_gc0 = (p0 / 2 * s0 - (0.5 * p0 + 0.25 * p3) / 2 * 0.5) / s0 ** 2 + 0.5
    np.testing.assert_allclose(gc[0], want_gc0, rtol=1e-4)


def test_no_retrace_on_new_values():
    pts2d, pts3d, conf = _toy()
    args = dict(qt_size=2.0, conf_thr=0.1, max_cells=8)
    cpa(pts2d, pts3d, conf, np.ones(5, bool), **args)
    size = cpa._cache_size()
    cpa(pts2d + 1, pts3d * 2, conf * 0.5, np.ones(5, bool), **args)
    assert cpa._cache_size() == size


def test_confidence_exactly_at_the_threshold_is_dropped():
    """Upstream keeps conf > conf_thr: a match at exactly the threshold goes, one just above stays."""
    thr = np.float32(0.25)
    pts2d = np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0]], np.float32)
    conf = np.array([thr, np.nextafter(thr, np.float32(1)), np.nextafter(thr, np.float32(0))], np.float32)
    res = cpa(pts2d, np.ones((3, 3), np.float32), conf, np.ones(3, bool), qt_size=2.0, conf_thr=float(thr),
              max_cells=4)
    p2, _, c = valid_cells(res)
    np.testing.assert_array_equal(p2[:, 0] > 5, [True])        # only the row at 10 px
    assert c.tolist() == [conf[1]]


def test_aggregate_applies_the_threshold():
    pts2d, pts3d, conf = _toy()
    kept = aggregate(pts2d, pts3d, conf, np.ones(5, bool), qt_size=2.0, conf_thr=0.1, max_cells=8)
    every = aggregate(pts2d, pts3d, conf, np.ones(5, bool), qt_size=2.0, conf_thr=None, max_cells=8)
    assert int(kept.n_cells) == 3 and int(every.n_cells) == 4
