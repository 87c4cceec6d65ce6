"""Lucas-Kanade refinement of query keypoints (deviloc_jax/subpixel.py)."""
import jax
import numpy as np
import pytest

from deviloc_jax.matching import MatchSet
from deviloc_jax.subpixel import (SubpixelConfig, SubpixelRefiner, grey, local_affine, lucas_kanade, neighbours,
                                  reference_texture, refine_chunk)


def _texture(h, w, seed=0):
    """A smooth random texture (sum of sinusoids), float32 in [0, 1], exactly evaluable anywhere."""
    rng = np.random.default_rng(seed)
    f = rng.uniform(0.05, 0.35, (12, 2)) * rng.choice([-1, 1], (12, 2))
    ph = rng.uniform(0, 2 * np.pi, 12)

    def at(x, y):
        return 0.5 + 0.04 * np.sum(np.sin(f[:, 0] * x[..., None] + f[:, 1] * y[..., None] + ph), -1)

    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    return at, at(xs, ys).astype(np.float32)


def _pair(shift, A=np.eye(2), n=64, seed=1):
    """Reference texture and a query image with query(p) = ref(A^-1 (p - shift) - c + c) about c:
    the reference keypoint r matches the query point c + (r - c) @ A + shift exactly."""
    at, ir = _texture(120, 160)
    c = np.array([80.0, 60.0])
    ys, xs = np.mgrid[0:120, 0:160].astype(np.float64)
    src = (np.stack([xs, ys], -1) - shift - c) @ np.linalg.inv(A) + c
    iq = at(src[..., 0], src[..., 1]).astype(np.float32)
    rng = np.random.default_rng(seed)
    kr = rng.uniform([20, 20], [140, 100], (n, 2))
    true_q = (kr - c) @ A + c + shift
    return iq, ir, kr, true_q


@pytest.mark.parametrize("A", [np.eye(2), np.array([[1.1, 0.05], [-0.08, 0.95]])])
def test_lucas_kanade_recovers_sub_pixel_offsets(A):
    iq, ir, kr, true_q = _pair(np.array([0.37, -0.61]), A)
    rng = np.random.default_rng(2)
    kq = true_q + rng.uniform(-0.8, 0.8, true_q.shape)              # the matcher's error
    nb = neighbours(kr, 16).T
    J = np.asarray(jax.jit(local_affine)(kr[nb].astype(np.float32), kq[nb].astype(np.float32)))
    np.testing.assert_allclose(J, np.broadcast_to(A, J.shape), atol=0.05)                   # A up to the keypoints' noise
    shift, zncc, inside = (np.asarray(x) for x in lucas_kanade(
        iq, reference_texture(ir), kq.astype(np.float32), kr.astype(np.float32), np.broadcast_to(A, J.shape).astype(np.float32),
        np.ones(len(kq), bool), half=4, iters=8))
    assert inside.all() and (zncc > 0.99).all()
    err_before = np.linalg.norm(kq - true_q, axis=1)
    err_after = np.linalg.norm(kq + shift - true_q, axis=1)
    # what is left is bilinear interpolation's bias on this texture (~0.01 px)
    assert np.median(err_before) > 0.6 and np.median(err_after) < 0.03 and err_after.max() < 0.2


def test_local_affine_leaves_out_neighbours_off_the_map():
    from deviloc_jax.subpixel import _median0

    rng = np.random.default_rng(4)
    A = np.array([[1.05, 0.1], [-0.2, 0.9]])
    src = rng.uniform(-10, 10, (16, 50, 2)) + rng.uniform(0, 1500, (1, 50, 2))   # [k, M, 2] about each match
    dst = src @ A + 7.0
    dst[[3, 9]] += 5.0                                                           # two wrong neighbours
    J = np.asarray(jax.jit(local_affine)(src.astype(np.float32), dst.astype(np.float32)))
    np.testing.assert_allclose(J, np.broadcast_to(A, J.shape), atol=1e-3)
    x = rng.integers(0, 4, (16, 200)).astype(np.float32)                         # ties
    for k in (16, 15, 3):
        np.testing.assert_allclose(np.asarray(_median0(x[:k])), np.median(x[:k], axis=0))


def test_refiner_keeps_good_matches_first_and_drops_bad_ones():
    iq, ir, kr, true_q = _pair(np.array([0.2, 0.3]), n=60)
    kq = true_q.copy()
    kq[:50] += 0.5
    kq[50:] = np.random.default_rng(3).uniform([20, 20], [140, 100], (10, 2))   # wrong matches
    N = 80                                                                     # padded MatchSet
    m = MatchSet(np.zeros((N, 2), np.float32), np.zeros((N, 2), np.float32), np.zeros(N, np.float32),
                 np.zeros(N, bool))
    m.kq[:60], m.kr[:60], m.conf[:60], m.valid[:60] = kq, kr, np.linspace(0.5, 1, 60), True
    # min_kept 0: the check alone (a 60-match pair is below the default's 100, and keeps every match)
    out = SubpixelRefiner(SubpixelConfig(neighbours=8, min_kept=0), None)((iq, np.ones(2, np.float32)),
                                                                          (ir, np.ones(2, np.float32)), m)
    k = int(out.valid.sum())
    assert out.valid[:k].all() and not out.valid[k:].any() and out.kq.shape == m.kq.shape
    assert 35 <= k <= 50                           # the wrong ones are dropped (ZNCC), most good ones kept
    kept = np.array([np.flatnonzero((m.kr[:60] == r).all(1))[0] for r in out.kr[:k]])
    assert (kept < 50).all()
    np.testing.assert_array_equal(out.conf[:k], m.conf[kept])
    err = np.linalg.norm(out.kq[:k] - true_q[kept], axis=1)      # 0.71 px before
    assert np.median(err) < 0.03 and np.mean(err < 0.1) > 0.75    # a few slide along an edge (aperture)


def test_a_hard_pair_keeps_its_rejected_matches_as_matched():
    """Where the check keeps fewer than min_kept of a pair's matches, the rejected ones follow the refined
    ones unchanged; with min_kept 0 they are dropped, as on an easy pair."""
    iq, ir, kr, true_q = _pair(np.array([0.2, 0.3]), n=60)
    kq = true_q + 0.5
    kq[20:] = np.random.default_rng(5).uniform([20, 20], [140, 100], (40, 2))   # two thirds wrong
    m = MatchSet(kq.astype(np.float32), kr.astype(np.float32), np.linspace(0.5, 1, 60).astype(np.float32),
                 np.ones(60, bool))
    one = (np.ones(2, np.float32),)
    strict = SubpixelRefiner(SubpixelConfig(neighbours=8, min_kept=0), None)((iq, *one), (ir, *one), m)
    k = int(strict.valid.sum())
    assert k < 30
    kept = SubpixelRefiner(SubpixelConfig(neighbours=8, min_kept=30), None)((iq, *one), (ir, *one), m)
    assert SubpixelRefiner(SubpixelConfig(neighbours=8, min_kept=k), None)((iq, *one), (ir, *one), m).valid.sum() == k
    assert kept.valid.all()
    np.testing.assert_array_equal(kept.kq[:k], strict.kq[:k])                # the refined ones first, as before
    rest = [i for i in range(60) if not any((m.kr[i] == r).all() for r in strict.kr[:k])]
    np.testing.assert_array_equal(kept.kr[k:], m.kr[rest])
    np.testing.assert_array_equal(kept.kq[k:], m.kq[rest])                   # not moved
    with pytest.raises(ValueError):
        SubpixelConfig(min_kept=-1)


def test_refinement_at_half_resolution_maps_keypoints_back():
    at, _ = _texture(1, 1)
    ys, xs = np.mgrid[0:240, 0:320].astype(np.float64)
    full_r = at(xs / 2, ys / 2)              # a texture that is smooth at half resolution
    full_q = at((xs - 0.8) / 2, (ys + 0.6) / 2)
    to8 = lambda a: np.clip(np.round(a * 255), 0, 255).astype(np.uint8)
    gq, gr = grey(np.repeat(to8(full_q)[..., None], 3, -1), 160), grey(to8(full_r), 160)
    assert gq[0].shape == (120, 160) and np.allclose(gq[1], [2, 2])
    rng = np.random.default_rng(4)
    kr = rng.uniform(40, 200, (40, 2))
    true_q = kr + [0.8, -0.6]
    m = MatchSet((true_q + 0.7).astype(np.float32), kr.astype(np.float32), np.ones(40, np.float32), np.ones(40, bool))
    out = SubpixelRefiner(SubpixelConfig(), 160)(gq, gr, m)
    k = int(out.valid.sum())
    assert k >= 35
    idx = [np.flatnonzero((m.kr == r).all(1))[0] for r in out.kr[:k]]
    d = out.kq[:k] - true_q[idx]
    # no offset from the resolution change (a wrong pixel-centre convention would leave 0.5 px);
    # 8-bit grey levels cost some precision
    assert np.median(np.linalg.norm(d, axis=1)) < 0.1 and np.abs(np.median(d, 0)).max() < 0.05


def test_padding_changes_nothing_and_shapes_compile_once():
    iq, ir, kr, true_q = _pair(np.array([0.1, 0.2]), n=40)
    kq = (true_q + 0.3).astype(np.float32)
    J = np.broadcast_to(np.eye(2), (40, 2, 2)).astype(np.float32)
    args = lambda n, fill: [np.concatenate([a, np.full((n - 40,) + a.shape[1:], fill, a.dtype)])
                            for a in (kq, kr.astype(np.float32), J)]
    lucas_kanade._clear_cache()
    a = lucas_kanade(iq, reference_texture(ir), *args(64, 0), np.arange(64) < 40, half=4, iters=5)
    b = lucas_kanade(iq, reference_texture(ir), *args(64, 1e6), np.arange(64) < 40, half=4, iters=5)   # garbage padding
    for x, y in zip(a, b):
        np.testing.assert_array_equal(np.asarray(x)[:40], np.asarray(y)[:40])
    assert not np.asarray(b[2])[40:].any() and lucas_kanade._cache_size() == 1


def test_refiner_chunks_change_nothing_and_compile_once(monkeypatch):
    import deviloc_jax.subpixel as sp

    iq, ir, kr, true_q = _pair(np.array([0.2, 0.3]), n=1500)
    kq = true_q + np.random.default_rng(5).uniform(-0.5, 0.5, true_q.shape)
    g = lambda im: (im, np.ones(2, np.float32))
    N = 2048
    outs = {}
    refine_chunk._clear_cache()
    for chunk in (512, 4096):                  # 3 chunks, the last padded / one call
        monkeypatch.setattr(sp, "CHUNK", chunk)
        for k in (300, 1500):
            m = MatchSet(np.zeros((N, 2), np.float32), np.zeros((N, 2), np.float32), np.ones(N, np.float32),
                         np.arange(N) < k)
            m.kq[:k], m.kr[:k] = kq[:k], kr[:k]
            outs[chunk, k] = SubpixelRefiner(SubpixelConfig(), None)(g(iq), g(ir), m)
            assert outs[chunk, k].valid.sum() > 0.8 * k
    for k in (300, 1500):
        a, b = outs[512, k], outs[4096, k]
        for x, y in zip(a[1:], b[1:]):                  # the same matches kept, in the same order
            np.testing.assert_array_equal(x, y)
        # other shapes compile to other summation orders: float32 rounding only
        np.testing.assert_allclose(a.kq, b.kq, rtol=0, atol=1e-4)
    assert refine_chunk._cache_size() == 2           # one shape per chunk size, whatever the match count


def test_few_matches_come_back_unchanged_and_config_checks():
    m = MatchSet(np.ones((8, 2), np.float32), np.ones((8, 2), np.float32), np.ones(8, np.float32), np.ones(8, bool))
    img = (np.zeros((10, 10), np.float32), np.ones(2, np.float32))
    assert SubpixelRefiner(SubpixelConfig(), None)(img, img, m) is m
    with pytest.raises(ValueError, match="SubpixelConfig needs half >= 1"):
        SubpixelConfig(neighbours=2)
    with pytest.raises(ValueError, match="min_zncc < 1"):
        SubpixelConfig(min_zncc=1.0)


def test_localizer_refines_and_caches_its_matches(tmp_path):
    import cv2

    from deviloc_jax.cameras import Camera
    from deviloc_jax.query import Query
    from deviloc_jax.localize import LocalizeConfig, Localizer
    from deviloc_jax.maps import SceneMap

    iq, ir, kr, true_q = _pair(np.array([0.4, -0.3]), n=100)
    kr, true_q = kr.astype(np.float32), true_q.astype(np.float32)
    for name, img in (("q.png", iq), ("r.png", ir)):
        cv2.imwrite(str(tmp_path / name), np.round(img * 255).astype(np.uint8))

    class Stub:
        name, dim_feat, n_matches, config, weights_digest = "stub", 8, 128, ("stub",), "none"
        calls = 0

        def extract(self, image):
            return image

        def match(self, fq, fr):
            Stub.calls += 1
            m = MatchSet(np.zeros((128, 2), np.float32), np.zeros((128, 2), np.float32), np.ones(128, np.float32),
                         np.arange(128) < 100)
            m.kq[:100], m.kr[:100] = true_q + 0.5, kr
            return m

    cam = Camera("PINHOLE", 160, 120, (100.0, 100.0, 80.0, 60.0))
    smap = SceneMap(["r.png"], {"r.png": cam}, {"r.png": np.eye(4)}, np.zeros((1, 3)), {"r.png": np.zeros((1, 2))},
                    {"r.png": np.zeros(1, np.int64)}, tmp_path)
    q = Query("q.png", tmp_path / "q.png", cam, ["r.png"])
    loc = Localizer(smap, Stub(), LocalizeConfig(method="triangulation"), cache_dir=tmp_path / "cache")
    timings = {}
    m = loc.match(q, "r.png", timings)
    assert {"read", "extract", "match", "subpixel"} <= set(timings) and Stub.calls == 1
    k = int(m.valid.sum())
    idx = [np.flatnonzero((kr == r).all(1))[0] for r in m.kr[:k]]
    assert k > 60 and np.median(np.linalg.norm(m.kq[:k] - true_q[idx], axis=1)) < 0.05
    assert len(list(loc.subpixel_dir.glob("*.npz"))) == 1 and loc.subpixel_dir.parent == loc.cache_dir
    again = Localizer(smap, Stub(), LocalizeConfig(method="triangulation"), cache_dir=tmp_path / "cache")
    timings = {}
    for a, b in zip(again.match(q, "r.png", timings), m):
        np.testing.assert_array_equal(a, b)
    assert timings == {} and Stub.calls == 1                      # from the refined cache
    off = Localizer(smap, Stub(), LocalizeConfig(method="triangulation", subpixel=None), cache_dir=tmp_path / "cache")
    raw = off.match(q, "r.png", {})
    assert raw.valid.sum() == 100 and Stub.calls == 1 and np.allclose(raw.kq[:100], true_q + 0.5)
