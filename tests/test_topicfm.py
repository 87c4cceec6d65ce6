"""TopicFM port: weights, golden fixtures, static-shape selection, padding masks, no retracing."""
from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from deviloc_jax.checkpoint import CheckpointError, load_torch_checkpoint
from deviloc_jax.models import topicfm as tf
from deviloc_jax.models.topicfm import TopicFM, TopicFMConfig

GRID = (32, 32)  # coarse grid of the synthetic tests: 1024 cells -> fine buckets 128, 512, 1024


@pytest.fixture(scope="module")
def ckpt(reference):
    return load_torch_checkpoint(reference / "deviloc_random.ckpt")


@pytest.fixture(scope="module")
def params(ckpt):
    return tf.params_from_checkpoint(ckpt)[0]


@pytest.fixture(scope="module")
def stages():
    """Jitted `match_stages` per config (shared compiled functions)."""
    cache = {}

    def get(cfg):
        if cfg not in cache:
            model = TopicFM(cfg)
            cache[cfg] = jax.jit(lambda p, *a: model.apply({"params": p}, *a, method=TopicFM.match_stages),
                                 static_argnums=(3, 4))
        return cache[cfg]
    return get


# --------------------------------------------------------------------------- weights

def test_conversion_layouts_and_transposes(ckpt, params):
    sd = ckpt["state_dict"]
    w = sd["model.matcher.backbone.layer0.conv.weight"]                    # [128, 1, 7, 7]
    np.testing.assert_array_equal(params["backbone"]["layer0"]["conv"]["kernel"][2, 5, 0, 7], w[7, 0, 2, 5])
    q = sd["model.matcher.coarse_net.layers.3.q_proj.weight"]              # [out, in]
    np.testing.assert_array_equal(params["coarse_net"]["layers_3"]["q_proj"]["kernel"], q.T)
    np.testing.assert_array_equal(params["backbone"]["layer2_1"]["norm"]["var"],
                                  sd["model.matcher.backbone.layer2.1.norm.running_var"])
    matcher = {k[len("model."):]: v for k, v in sd.items() if k.startswith("model.matcher.")}
    bare = {k[len("matcher."):]: v for k, v in matcher.items()}
    for obj in ({"state_dict": matcher}, {"state_dict": bare}, bare):
        other = tf.params_from_checkpoint(obj)[0]
        jax.tree_util.tree_map(np.testing.assert_array_equal, other, params)


def test_conversion_is_strict(ckpt):
    sd = dict(ckpt["state_dict"])
    del sd["model.matcher.fine_net.detector.1.bias"]
    sd["model.matcher.extra.weight"] = np.zeros(3, np.float32)
    sd["model.matcher.coarse_net.seed_tokens"] = np.zeros((99, 256), np.float32)
    with pytest.raises(CheckpointError) as e:
        tf.params_from_checkpoint({"state_dict": sd})
    msg = str(e.value)
    assert "fine_net.detector.1.bias" in msg and "extra.weight" in msg and "seed_tokens" in msg
    with pytest.raises(CheckpointError, match="no key starts with"):
        tf.params_from_checkpoint({"state_dict": {"pts3d_infer.x": np.zeros(2, np.float32)}})


def test_config_from_reference_json(reference):
    import json

    cfg = TopicFMConfig.from_dict(json.loads((reference / "configs.json").read_text())["topicfm_config"])
    assert (cfg.match_thr, cfg.border_rm, cfg.n_topics, cfg.attention) == (1e-4, 0, 100, "full")
    assert TopicFMConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="attention"):
        TopicFMConfig(attention="sparse")


# --------------------------------------------------------------------------- golden fixtures

@pytest.mark.parametrize("checker", ["check_pair", "check_matching", "check_deviloc_forward"])
def test_crosscheck_fixture(reference, checker):
    from deviloc_jax.crosscheck import topicfm as cc

    checks = getattr(cc, checker)(reference)
    failed = [c for c in checks if not c.passed]
    assert not failed, failed
    assert len(checks) >= 7


BORDER_FIXTURE = Path(__file__).parent / "data" / "topicfm_border.npz"


def test_border_fixture(reference):
    """tests/data/topicfm_border.npz, written by the original (`deviloc-jax crosscheck --topicfm DIR
    --ckpt deviloc_random.ckpt --write-border-fixture FILE`): a texture and itself shifted, so that
    matches sit in the first row or column of cells, whose fine windows (5x5 at stride 2, padded)
    reach past the image in both images. The port matches it like topicfm_pair.npz."""
    from deviloc_jax.crosscheck import topicfm as cc

    d = np.load(BORDER_FIXTURE)
    past = [int(np.sum(d[k].min(1) == 0)) for k in ("mkpts0_c", "mkpts1_c")]
    assert min(past) >= 10, past
    checks = cc.check_pair(reference, BORDER_FIXTURE)
    failed = [c for c in checks if not c.passed]
    assert not failed, failed
    assert {"mkpts0_f", "mkpts1_f", "mconf"} <= {c.quantity for c in checks}


# --------------------------------------------------------------------------- static shapes

def synthetic(seed, n_matching, shift=(2, 3)):
    """Coarse features on GRID where n_matching cells of image0 have a shifted twin in image1,
    plus random fine maps. Returns (feat_c0, feat_c1 [1, L, 256], fine0, fine1 [1, 128, 128, 128])."""
    rng = np.random.default_rng(seed)
    h, w = GRID
    f0 = rng.standard_normal((h, w, 256)).astype(np.float32)
    f1 = rng.standard_normal((h, w, 256)).astype(np.float32)
    twin = np.roll(f0, shift, axis=(0, 1)) + 0.3 * rng.standard_normal((h, w, 256)).astype(np.float32)
    keep = np.zeros(h * w, bool)
    keep[rng.choice(h * w, n_matching, replace=False)] = True
    f1 = np.where(np.roll(keep.reshape(h, w), shift, axis=(0, 1))[..., None], twin, f1)
    fine = rng.standard_normal((2, 1, 4 * h, 4 * w, 128)).astype(np.float32)
    return f0.reshape(1, -1, 256), f1.reshape(1, -1, 256), fine[0], fine[1]


def original_list(feat0, feat1, hw0, hw1, thr, border, mask0=None, mask1=None):
    """The original's coarse match list, computed the original's way (full mask matrix, nonzero,
    sort): (i_ids, j_ids, conf) of batch 0, conf descending."""
    f0, f1 = np.asarray(feat0[0], np.float64), np.asarray(feat1[0], np.float64)
    sim = f0 @ f1.T / 16.0
    if mask0 is not None:
        sim = np.where(mask0.reshape(-1)[:, None] & mask1.reshape(-1)[None, :], sim, -1e9)
    e0, e1 = np.exp(sim - sim.max(0)), np.exp(sim - sim.max(1, keepdims=True))
    conf = e0 / e0.sum(0) * (e1 / e1.sum(1, keepdims=True))
    m = (conf > thr).reshape(*hw0, *hw1)
    if border > 0:
        m[:border], m[:, :border], m[:, :, :border], m[:, :, :, :border] = False, False, False, False
        if mask0 is None:
            m[-border:], m[:, -border:], m[:, :, -border:], m[:, :, :, -border:] = False, False, False, False
        else:
            h0, w0 = mask0.sum(0).max(), mask0.sum(1).max()
            h1, w1 = mask1.sum(0).max(), mask1.sum(1).max()
            m[h0 - border:], m[:, w0 - border:] = False, False
            m[:, :, h1 - border:], m[:, :, :, w1 - border:] = False, False
    m = m.reshape(conf.shape) & (conf == conf.max(1, keepdims=True)) & (conf == conf.max(0, keepdims=True))
    i, j = np.nonzero(m)
    order = np.argsort(-conf[i, j], kind="stable")
    return i[order], j[order], conf[i, j][order]


def original_topk(params, cfg, feat0, feat1, fine0, fine1, scale, n):
    """Variable-length list through the fine stage, then top-n by mconf (DeViLoc's argsort)."""
    i, j, conf = original_list(feat0, feat1, GRID, GRID, cfg.match_thr, cfg.border_rm)
    xy = lambda c: np.stack([c % GRID[1], c // GRID[1]], -1).astype(np.float32) * 8 * scale  # noqa: E731
    mk0, mk1, conf_f = TopicFM(cfg).apply(
        {"params": params}, jnp.asarray(i)[None], jnp.asarray(j)[None], fine0, fine1, GRID, GRID,
        jnp.asarray(xy(i))[None], jnp.asarray(xy(j))[None], jnp.asarray(scale)[None], jnp.asarray(scale)[None],
        method=TopicFM._fine_stage)
    mconf = conf * np.asarray(conf_f[0])
    top = np.argsort(-mconf, kind="stable")[:n]
    return np.asarray(mk0[0])[top], np.asarray(mk1[0])[top], mconf[top]


@pytest.mark.parametrize("n_matching,n_matches", [(900, 2048), (300, 2048), (900, 100)])
def test_static_topk_equals_variable_list(params, stages, n_matching, n_matches):
    cfg = tf.CONFIGS["topicfm_fast"]  # the stages do not depend on n_matches: one compile for all cases
    f0, f1, g0, g1 = synthetic(0, n_matching)
    scale = np.array([1.5, 1.25], np.float32)
    s = jnp.asarray(scale)[None]
    out = stages(cfg)(params, f0, f1, GRID, GRID, g0, g1, s, s)
    n_valid = int(out["valid"].sum())
    assert (n_valid > 512) == (n_matching == 900) and n_valid > 100  # both fine buckets are used
    ms = tf.select_matches(out, n_matches)
    kq, kr, conf = original_topk(params, cfg, f0, f1, g0, g1, scale, n_matches)
    n = len(conf)
    assert n == min(n_valid, n_matches) and int(ms.valid[0].sum()) == n
    np.testing.assert_allclose(ms.conf[0, :n], conf, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(ms.kq[0, :n], kq, atol=1e-3)
    np.testing.assert_allclose(ms.kr[0, :n], kr, atol=1e-3)
    assert ms.kq.shape == (1, n_matches, 2)
    assert not np.any(ms.valid[0, n:]) and np.all(ms.conf[0, n:] == 0) and np.all(ms.kq[0, n:] == 0)


# --------------------------------------------------------------------------- padding masks

def test_coarse_masks_follow_original_and_ignore_padding():
    """Border removal with padding masks as the original; padded cells' features never matter."""
    f0, f1, _, _ = synthetic(1, 900, shift=(1, 1))
    h, w = GRID
    mask0 = np.zeros(GRID, bool)
    mask0[:24, :28] = True
    mask1 = np.zeros(GRID, bool)
    mask1[:30, :20] = True
    m0, m1 = jnp.asarray(mask0.reshape(1, -1)), jnp.asarray(mask1.reshape(1, -1))
    out = tf.coarse_matching(jnp.asarray(f0), jnp.asarray(f1), GRID, GRID, 0.2, 2, m0, m1)
    i, j, conf = original_list(f0, f1, GRID, GRID, 0.2, 2, mask0, mask1)
    assert len(i) > 50
    ours = np.nonzero(np.asarray(out["valid"][0]))[0]
    np.testing.assert_array_equal(np.sort(ours), np.sort(i))
    np.testing.assert_array_equal(np.asarray(out["j_ids"][0])[i], j)
    # garbage in padded cells changes nothing
    rng = np.random.default_rng(5)
    g0 = np.where(mask0.reshape(1, -1, 1), f0, 100 * rng.standard_normal(f0.shape).astype(np.float32))
    g1 = np.where(mask1.reshape(1, -1, 1), f1, 100 * rng.standard_normal(f1.shape).astype(np.float32))
    out2 = tf.coarse_matching(jnp.asarray(g0), jnp.asarray(g1), GRID, GRID, 0.2, 2, m0, m1)
    np.testing.assert_array_equal(out2["valid"], out["valid"])
    np.testing.assert_allclose(np.asarray(out2["conf"])[out["valid"]], np.asarray(out["conf"])[out["valid"]],
                               rtol=1e-5)


def test_batched_pairs_with_masks_equal_single_pairs(params):
    """A batch of 2 pairs of 128x128 images, one padded: each pair as if matched alone, and the
    padded region's content (features and TopicFormer input) does not change valid matches."""
    cfg = TopicFMConfig(match_thr=1e-3, border_rm=1)
    model = TopicFM(cfg)
    run = jax.jit(lambda p, *a: model.apply({"params": p}, *a))
    rng = np.random.default_rng(2)
    imgs = rng.uniform(size=(2, 2, 128, 128, 1)).astype(np.float32)
    imgs[1, 1] = np.roll(imgs[1, 0], (8, 8), axis=(0, 1))
    pixel_mask = np.ones((2, 128, 128), bool)
    pixel_mask[1, :, 96:] = False
    mask = pixel_mask[:, ::8, ::8]                 # the coarse mask: nearest, as DeViLoc
    assert mask.shape == (2, 16, 16) and mask[1, :, :12].all() and not mask[1, :, 12:].any()
    imgs[1, :, :, 96:] = 0.0
    s = jnp.ones((2, 2))
    both = run(params, imgs[:, 0], imgs[:, 1], s, s, mask, mask)
    for b in range(2):
        one = run(params, imgs[b:b + 1, 0], imgs[b:b + 1, 1], s[:1], s[:1], mask[b:b + 1], mask[b:b + 1])
        np.testing.assert_array_equal(one["valid"][0], both["valid"][b])
        np.testing.assert_allclose(one["mconf"][0][one["valid"][0]], both["mconf"][b][both["valid"][b]],
                                   rtol=1e-4, atol=1e-6)
    v = np.asarray(both["valid"][1]).reshape(16, 16)
    assert v.any() and not v[:, 11:].any()  # no match in the padding nor its 1-cell border
    # content of the padded coarse cells is irrelevant to the valid matches
    extract = jax.jit(lambda p, x: model.apply({"params": p}, x, method=TopicFM.extract))
    match = jax.jit(lambda p, *a: model.apply({"params": p}, *a, method=TopicFM.match))
    (c0, f0), (c1, f1) = extract(params, imgs[1:, 0]), extract(params, imgs[1:, 1])
    noise = jnp.asarray(rng.standard_normal(c0.shape).astype(np.float32))
    m = jnp.asarray(mask[1:, ..., None])
    a = match(params, c0, c1, f0, f1, s[:1], s[:1], mask[1:], mask[1:])
    b = match(params, jnp.where(m, c0, noise), jnp.where(m, c1, -noise), f0, f1, s[:1], s[:1], mask[1:], mask[1:])
    np.testing.assert_array_equal(a["valid"], b["valid"])
    np.testing.assert_allclose(a["mkpts1_f"][a["valid"]], b["mkpts1_f"][b["valid"]], atol=1e-3)


# --------------------------------------------------------------------------- the Matcher

def test_resize_rule():
    assert tf.resized_size(1296, 968, 640) == (640, 464)   # round(968 * 640/1296) = 478 -> 464
    assert tf.resized_size(640, 480, 640) == (640, 480)
    assert tf.resized_size(500, 300, 640) == (496, 288)    # never enlarged, floored to 16
    with pytest.raises(ValueError, match="RGB uint8"):
        tf.preprocess(np.zeros((20, 20, 3), np.float32), 640)


def test_matcher_interface_and_no_retrace(params):
    m = tf.TopicFMMatcher(params, TopicFMConfig(n_matches=64, match_thr=1e-3, border_rm=0, image_size=160))
    rng = np.random.default_rng(3)
    img = rng.integers(0, 255, (200, 300, 3), np.uint8)
    fq, fr = m.extract(img), m.extract(img[::-1].copy())
    assert fq["coarse"].shape == (12, 20, 256) and fq["fine"].shape == (48, 80, 128)
    np.testing.assert_allclose(fq["scale"], [300 / 160, 200 / 96])
    ms = m.match(fq, fr)
    assert ms.kq.shape == (64, 2) and ms.conf.shape == (64,) and ms.valid.dtype == bool
    assert np.all(np.diff(np.asarray(ms.conf)[np.asarray(ms.valid)]) <= 0)
    xy = jnp.asarray([[0.0, 0.0], [299.0, 199.0], [37.5, 81.2]])
    got = m.sample(fr, xy)
    want = tf.sample_fine(fr["fine"], fr["scale"], xy)
    np.testing.assert_allclose(got, want, rtol=1e-6)
    np.testing.assert_allclose(got[0], fr["fine"][0, 0], rtol=1e-6)
    assert got.shape == (3, m.dim_feat)
    for _ in range(2):
        m.match(m.extract(img), fr)
        m.sample(fr, xy + 1.0)
    assert m.trace_counts == {"extract": 1, "match": 1, "sample": 1}
    other = m.extract(rng.integers(0, 255, (120, 300, 3), np.uint8))   # another size: one more trace
    assert m.trace_counts["extract"] == 2 and other["coarse"].shape == (8, 20, 256)
    ms2 = m.match(fq, other)                                              # pair of different sizes
    assert m.trace_counts["match"] == 2 and ms2.kq.shape == (64, 2)
    kr = np.asarray(ms2.kr)[np.asarray(ms2.valid)]
    assert len(kr) and np.all(kr >= -8) and np.all(kr <= np.array([300, 120]) + 8)


def test_topic_sampling_equals_per_topic_gathering(params):
    """n_samples > 0 (static shapes, masked) equals the original's gather-run-scatter per topic."""
    cn = params["coarse_net"]
    n_samples, c = 3, 256
    former = tf.TopicFormer(c, 2, ("seed",) * 5, "full", 100, n_samples, 1)
    rng = np.random.default_rng(4)
    feat0 = rng.standard_normal((1, 64, c)).astype(np.float32)
    feat1 = (feat0[:, ::-1] + 0.5 * rng.standard_normal((1, 64, c))).astype(np.float32)
    got0, got1 = jax.jit(lambda p, a, b: former.apply({"params": p}, a, b))(cn, feat0, feat1)

    layer = lambda name, *a: tf.EncoderLayer(c, 2, "full").apply({"params": cn[name]}, *a)  # noqa: E731
    feat = np.concatenate([feat0, feat1], axis=1)
    seeds = cn["seed_tokens"][None]
    for i in range(5):
        seeds = layer(f"layers_{i}", seeds, feat)
    dm = np.einsum("nmd,nkd->nmk", feat, np.asarray(seeds) / c ** 0.5)[0]
    prob = np.exp(dm - dm.max(1, keepdims=True))
    prob /= prob.sum(1, keepdims=True)
    topic = dm.argmax(1)
    l1 = lambda x: x / np.abs(x).sum()  # noqa: E731
    theta = l1(l1(prob[:64].sum(0)) * l1(prob[64:].sum(0)))
    sampled = np.argsort(-theta, kind="stable")[:n_samples]
    t0, t1 = topic[:64], topic[64:]
    want0, want1 = feat0[0] * ~np.isin(t0, sampled)[:, None], feat1[0] * ~np.isin(t1, sampled)[:, None]
    ran = 0
    for k in sampled:
        s0, s1 = np.nonzero(t0 == k)[0], np.nonzero(t1 == k)[0]
        if len(s0) == 0 or len(s1) == 0:
            continue
        ran += 1
        a, b = feat0[:, s0], feat1[:, s1]
        a, b = layer("feat_aug_0", a, a), layer("feat_aug_0", b, b)
        a = layer("feat_aug_1", a, b)
        b = layer("feat_aug_1", b, a)
        want0[s0], want1[s1] = a[0], b[0]
    assert ran >= 1
    np.testing.assert_allclose(got0[0], want0, atol=1e-4, rtol=1e-4)
    np.testing.assert_allclose(got1[0], want1, atol=1e-4, rtol=1e-4)
    assert not np.allclose(got0[0], feat0[0], atol=1e-2)  # the sampled topics' tokens did change


def test_attention_kernels_follow_the_original_formulas():
    rng = np.random.default_rng(6)
    q, k, v = (rng.standard_normal((2, n, 2, 8)).astype(np.float32) for n in (5, 7, 7))
    qm = np.array([[1, 1, 1, 0, 1], [1, 1, 1, 1, 1]], bool)
    km = np.array([[1, 0, 1, 1, 1, 1, 0], [1, 1, 1, 1, 1, 1, 1]], bool)
    # linear: elu+1 maps, masked Q/K/V zeroed, normalised by Q . sum K (+1e-6)
    elu1 = lambda x: np.where(x > 0, x + 1, np.exp(x))  # noqa: E731
    Q, K, V = elu1(q) * qm[..., None, None], elu1(k) * km[..., None, None], v * km[..., None, None]
    kv = np.einsum("nshd,nshv->nhdv", K, V)
    z = 1 / (np.einsum("nlhd,nhd->nlh", Q, K.sum(1)) + 1e-6)
    want = np.einsum("nlhd,nhdv,nlh->nlhv", Q, kv, z)
    np.testing.assert_allclose(tf.linear_attention(q, k, v, qm, km), want, rtol=1e-5, atol=1e-6)
    # full: scores /sqrt(D), masked to -1e9 (a masked query row attends uniformly)
    s = np.einsum("nlhd,nshd->nlsh", q / np.sqrt(8), k)
    s = np.where(qm[:, :, None, None] & km[:, None, :, None], s, -1e9)
    a = np.exp(s - s.max(2, keepdims=True))
    a /= a.sum(2, keepdims=True)
    want = np.einsum("nlsh,nshd->nlhd", a, v)
    np.testing.assert_allclose(tf.full_attention(q, k, v, qm, km), want, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(tf.full_attention(q, k, v, qm, km))[0, 3], v[0].mean(0), rtol=1e-5)


@pytest.mark.parametrize("masked", [False, True])
def test_few_query_attention_equals_projecting_the_source(masked):
    """(q wk^T) source^T and (a source) wv == attention on source @ wk, source @ wv; and
    EncoderLayer gives the same rows through either path (queries are independent rows)."""
    rng = np.random.default_rng(7)
    b, l, s_len, h, c = 2, 3, 40, 2, 16
    q = rng.standard_normal((b, l, h, c // h)).astype(np.float32)
    src = rng.standard_normal((b, s_len, c)).astype(np.float32)
    wk, wv = (rng.standard_normal((c, c)).astype(np.float32) / 4 for _ in range(2))
    km = rng.random((b, s_len)) > 0.3 if masked else None
    proj = lambda w: (src @ w).reshape(b, s_len, h, c // h)  # noqa: E731
    want = tf.full_attention(q, proj(wk), proj(wv), None, km)
    np.testing.assert_allclose(tf.few_query_attention(q, src, wk, wv, km), want, rtol=1e-5, atol=1e-5)

    layer = tf.EncoderLayer(c, h)
    x = rng.standard_normal((b, 20, c)).astype(np.float32)   # 20 (h - 1) >= c: projections path
    p = layer.init(jax.random.PRNGKey(0), x, src)["params"]
    full = layer.apply({"params": p}, x, src, None, km)
    few = layer.apply({"params": p}, x[:, :l], src, None, km)   # l (h - 1) < c: few-query path
    np.testing.assert_allclose(few, full[:, :l], rtol=1e-5, atol=1e-5)

    def projects_source(xx):   # does the layer multiply every source token by a kernel?
        eqns = jax.make_jaxpr(lambda y: layer.apply({"params": p}, y, src, None, km))(xx).eqns
        return any(e.primitive.name == "dot_general" and e.outvars[0].aval.shape == src.shape for e in eqns)
    assert projects_source(x) and not projects_source(x[:, :l])


@pytest.mark.parametrize("n0,block,masked", [(60, 16, False), (61, 16, True), (48, 96, True)])
def test_dual_softmax_maxima_equals_the_materialised_softmax(n0, block, masked):
    """Blocked log-domain maxima == softmax(S, 0) * softmax(S, 1) maxima, with masks and with
    a block that does not divide L (padding rows)."""
    rng = np.random.default_rng(n0)
    f0 = rng.normal(size=(n0, 16)).astype(np.float32) / 2
    f1 = np.concatenate([f0[rng.permutation(n0)[:40]], rng.normal(size=(13, 16))]).astype(np.float32)
    f1 += 0.1 * rng.normal(size=f1.shape).astype(np.float32)
    m0 = rng.random(n0) > 0.2 if masked else None
    m1 = rng.random(len(f1)) > 0.2 if masked else None
    s = f0.astype(np.float64) @ f1.T.astype(np.float64)
    if masked:
        s = np.where(m0[:, None] & m1[None, :], s, -tf.INF)
    e0, e1 = np.exp(s - s.max(0)), np.exp(s - s.max(1, keepdims=True))
    conf = e0 / e0.sum(0) * e1 / e1.sum(1, keepdims=True)
    args = (f0, f1) + ((m0, m1) if masked else ())
    row_max, j, col_max, mutual = jax.jit(lambda *a: tf.dual_softmax_maxima(*a, block=block))(*args)
    real0 = np.ones(n0, bool) if m0 is None else m0     # padding rows / columns: maxima 0 here,
    real1 = np.ones(len(f1), bool) if m1 is None else m1  # 1 / (L * S) in the original
    np.testing.assert_allclose(row_max, np.where(real0, conf.max(1), 0), rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(col_max, np.where(real1, conf.max(0), 0), rtol=1e-5, atol=1e-7)
    np.testing.assert_array_equal(np.asarray(j)[real0], conf.argmax(1)[real0])
    want_mutual = (conf.argmax(0)[conf.argmax(1)] == np.arange(n0)) & real0 & real1[conf.argmax(1)]
    np.testing.assert_array_equal(mutual, want_mutual)
    assert 10 < int(np.sum(want_mutual & (conf.max(1) > 1e-3))) < n0   # mutual matches and non-matches


def _layer_norm64(x, scale, bias, eps):
    mu = x.mean(-1, keepdims=True)
    return (x - mu) / np.sqrt(((x - mu) ** 2).mean(-1, keepdims=True) + eps) * scale + bias


def test_encoder_and_mixer_layer_norms_use_torchs_eps():
    """The LoFTR encoder and MLP-mixer LayerNorms are torch.nn.LayerNorm(d) (eps 1e-5); with
    inputs of variance ~1e-5 a wrong eps (flax's 1e-6) moves the output by tens of percent."""
    rng = np.random.default_rng(0)
    c, h = 8, 2
    layer = tf.EncoderLayer(c, h, "linear")
    x = rng.normal(size=(1, 5, c)).astype(np.float32)
    src = rng.normal(size=(1, 7, c)).astype(np.float32)
    p = jax.tree_util.tree_map(np.asarray, layer.init(jax.random.PRNGKey(0), x, src)["params"])
    p["merge"]["kernel"] = p["merge"]["kernel"] * 3e-3         # message variance ~1e-5: eps matters
    p["mlp_2"]["kernel"] = p["mlp_2"]["kernel"] * 3e-3
    got = np.asarray(layer.apply({"params": p}, x, src), np.float64)

    f64 = lambda a: np.asarray(a, np.float64)  # noqa: E731
    q = (x @ f64(p["q_proj"]["kernel"])).reshape(1, 5, h, c // h)
    k = (src @ f64(p["k_proj"]["kernel"])).reshape(1, 7, h, c // h)
    v = (src @ f64(p["v_proj"]["kernel"])).reshape(1, 7, h, c // h)
    q, k = (np.where(a > 0, a + 1, np.exp(a)) for a in (q, k))              # elu + 1
    msg = np.einsum("blhd,bhdv,blh->blhv", q, np.einsum("bshd,bshv->bhdv", k, v),
                    1 / (np.einsum("blhd,bhd->blh", q, k.sum(1)) + 1e-6)).reshape(1, 5, c)
    ln = lambda a, n: _layer_norm64(a, f64(p[n]["scale"]), f64(p[n]["bias"]), 1e-5)  # noqa: E731
    msg = ln(msg @ f64(p["merge"]["kernel"]), "norm1")
    hid = np.concatenate([x, msg], -1) @ f64(p["mlp_0"]["kernel"])
    hid = 0.5 * hid * (1 + np.vectorize(__import__("math").erf)(hid / np.sqrt(2)))
    want = x + ln(hid @ f64(p["mlp_2"]["kernel"]), "norm2")
    np.testing.assert_allclose(got, want, rtol=2e-4, atol=2e-4)

    erf = np.vectorize(__import__("math").erf)
    gelu = lambda a: 0.5 * a * (1 + erf(a / np.sqrt(2)))  # noqa: E731
    mixer = tf.MixerLayer(n_tokens=6, dim=c)
    t = rng.normal(size=(2, 6, c)).astype(np.float32)
    pm = jax.tree_util.tree_map(np.asarray, mixer.init(jax.random.PRNGKey(1), t)["params"])
    for n in ("mlp1_2", "mlp2_2"):
        pm[n]["kernel"] = pm[n]["kernel"] * 3e-3
        pm[n]["bias"] = pm[n]["bias"] * 3e-3
    got = np.asarray(mixer.apply({"params": pm}, t), np.float64)
    dense = lambda a, n: a @ f64(pm[n]["kernel"]) + f64(pm[n]["bias"])  # noqa: E731
    lnm = lambda a, n: _layer_norm64(a, f64(pm[n]["scale"]), f64(pm[n]["bias"]), 1e-5)  # noqa: E731
    y = t + lnm(np.swapaxes(dense(gelu(dense(np.swapaxes(f64(t), 1, 2), "mlp1_0")), "mlp1_2"), 1, 2), "norm1")
    want = y + lnm(dense(gelu(dense(y, "mlp2_0")), "mlp2_2"), "norm2")
    np.testing.assert_allclose(got, want, rtol=2e-4, atol=2e-4)
