"""The fused C++ CPU attention kernel against XLA's attention: values, masks, NaN, gradients, vmap, PIN.

Every test that runs the kernel runs once per instruction set of `fused_attention.ISAS` that
this CPU has (DEVILOC_FUSED_ATTENTION picks it); the others skip and say which flags are missing."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from deviloc_jax.models import fused_attention
from deviloc_jax.models.attention import multihead_attention
from deviloc_jax.models.pin import PIN, PINConfig, init_params


@pytest.fixture(scope="module", params=list(fused_attention.ISAS))
def kernel(request):
    """The kernel built for one instruction set, chosen through DEVILOC_FUSED_ATTENTION. Skips where
    the CPU lacks it or there is no compiler; a build failure fails."""
    isa = request.param
    if isa not in fused_attention.cpu_isas():
        pytest.skip(f"this CPU cannot run the {isa} kernel (needs {', '.join(fused_attention.ISAS[isa][1])})")
    if fused_attention._compiler() is None:
        pytest.skip("no C++ compiler")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("DEVILOC_FUSED_ATTENTION", isa)
        fused_attention.unavailable_reason.cache_clear()
        assert fused_attention.chosen_isa() == isa and fused_attention.unavailable_reason() is None
        yield isa
    fused_attention.unavailable_reason.cache_clear()


def _inputs(rng, nq, nk, nhead, d, masked=0.2):
    qv = rng.normal(size=(nq, nhead * d)).astype(np.float32)
    kvv = rng.normal(size=(nk, 2 * nhead * d)).astype(np.float32)
    kv_valid = rng.random(nk) >= masked
    return qv, kvv, kv_valid


def _both(qv, kvv, kv_valid, nhead):
    out = {impl: jax.jit(lambda q, kv, m, impl=impl: multihead_attention(q, kv, m, nhead, softmax_shift="max",
                                                                         impl=impl))(qv, kvv, kv_valid)
           for impl in ("xla", "fused")}
    return np.asarray(out["xla"]), np.asarray(out["fused"])


@pytest.mark.parametrize("d", [32, 64])
@pytest.mark.parametrize("nq,nk", [(1, 1), (37, 5), (48, 32), (130, 97), (500, 300)])
def test_kernel_equals_xla_attention(kernel, d, nq, nk):
    """Tiles of 48 queries and keys padded to 32: every remainder, one key, masked keys."""
    rng = np.random.default_rng(nq * 1000 + nk + d)
    qv, kvv, kv_valid = _inputs(rng, nq, nk, 2, d, masked=0.0 if nk == 1 else 0.2)
    ref, out = _both(qv, kvv, kv_valid, 2)
    assert out.shape == ref.shape == (nq, 2 * d)
    np.testing.assert_allclose(out, ref, atol=2e-6, rtol=1e-5)


def test_kernel_follows_masks_and_sharp_softmax(kernel):
    """Masked keys get no weight even with huge logits; all-masked rows average every key, as XLA."""
    rng = np.random.default_rng(3)
    qv, kvv, kv_valid = _inputs(rng, 60, 70, 4, 64)
    kvv[~kv_valid, :256] *= 50.0                 # masked keys with logits far above the valid ones
    qv *= 4.0                                    # sharp softmax: exp arguments down to ~-1000
    ref, out = _both(qv, kvv, kv_valid, 4)
    np.testing.assert_allclose(out, ref, atol=2e-5, rtol=1e-5)
    none_valid = np.zeros_like(kv_valid)
    ref, out = _both(qv, kvv, none_valid, 4)
    np.testing.assert_allclose(out, np.broadcast_to(kvv[:, 256:].mean(0), out.shape), atol=1e-5)
    np.testing.assert_allclose(out, ref, atol=1e-5)


def test_kernel_propagates_nan(kernel):
    rng = np.random.default_rng(4)
    qv, kvv, kv_valid = _inputs(rng, 50, 40, 2, 32, masked=0.0)
    kvv[7, 3] = np.nan                           # a key of head 0
    ref, out = _both(qv, kvv, kv_valid, 2)
    assert np.isnan(ref[:, :32]).all() and np.isnan(out[:, :32]).all()
    np.testing.assert_allclose(out[:, 32:], ref[:, 32:], atol=2e-6, rtol=1e-5)


def test_kernel_gradients_and_vmap(kernel):
    rng = np.random.default_rng(5)
    qv, kvv, kv_valid = _inputs(rng, 3 * 50, 3 * 40, 2, 64)
    qv, kvv, kv_valid = qv.reshape(3, 50, -1), kvv.reshape(3, 40, -1), kv_valid.reshape(3, 40)
    w = rng.normal(size=(50, 128)).astype(np.float32)

    def loss(impl, q, kv, m):
        return jnp.sum(multihead_attention(q, kv, m, 2, softmax_shift="max", impl=impl) * w)

    grads = {impl: jax.jit(jax.grad(lambda q, kv, impl=impl: loss(impl, q, kv, kv_valid[0]), argnums=(0, 1)))(
        qv[0], kvv[0]) for impl in ("xla", "fused")}
    for g_x, g_f in zip(grads["xla"], grads["fused"]):
        assert np.abs(g_x).max() > 1e-2
        np.testing.assert_allclose(g_f, g_x, atol=1e-5, rtol=1e-5)
    batched = jax.jit(jax.vmap(lambda q, kv, m: multihead_attention(q, kv, m, 2, impl="fused")))(qv, kvv, kv_valid)
    for i in range(3):
        np.testing.assert_allclose(batched[i], _both(qv[i], kvv[i], kv_valid[i], 2)[0], atol=2e-6, rtol=1e-5)


def test_pin_runs_the_kernel_on_cpu_and_matches_xla(kernel):
    """The upstream sizes (head widths 32 and 64) take the kernel under "auto"; results equal XLA's."""
    cfg = PINConfig(n_infer_layers=1, dim_feat=16)
    params = init_params(cfg, jax.random.PRNGKey(2))
    rng = np.random.default_rng(6)
    no, nk = 70, 130
    obs = rng.uniform([-2, -2, 3], [2, 2, 9], size=(no, 3)).astype(np.float32)
    args = (obs, rng.normal(size=(no, 16)).astype(np.float32), rng.random(no) > 0.2,
            rng.uniform(0, 320, (nk, 2)).astype(np.float32), rng.normal(size=(nk, 16)).astype(np.float32),
            np.ones(nk, bool), np.array([[400.0, 0, 160], [0, 420, 120], [0, 0, 1]], np.float32),
            np.eye(4, dtype=np.float32))
    fns = {impl: jax.jit(lambda p, *a, impl=impl: PIN(cfg, attention_impl=impl).apply({"params": p}, *a))
           for impl in ("auto", "xla")}
    hlo = {impl: f.lower(params, *args).as_text() for impl, f in fns.items()}
    assert f"deviloc_attention_{kernel}_d32" in hlo["auto"] and f"deviloc_attention_{kernel}_d64" in hlo["auto"]
    assert "deviloc_attention" not in hlo["xla"]
    (p_auto, c_auto), (p_xla, c_xla) = fns["auto"](params, *args), fns["xla"](params, *args)
    np.testing.assert_allclose(p_auto, p_xla, atol=1e-4, rtol=1e-5)
    np.testing.assert_allclose(c_auto, c_xla, atol=1e-5)


def test_unavailable_kernel_falls_back_or_names_the_reason(monkeypatch, tmp_path):
    qv, kvv, kv_valid = _inputs(np.random.default_rng(7), 10, 12, 2, 32)
    builds_here = fused_attention.unavailable_reason() is None
    monkeypatch.setenv("DEVILOC_CACHE", str(tmp_path))
    monkeypatch.setenv("CXX", "false")           # a "compiler" that always fails
    fused_attention.unavailable_reason.cache_clear()
    try:
        if builds_here:
            with pytest.warns(UserWarning, match="fused CPU attention unavailable.*could not build.*false"):
                reason = fused_attention.unavailable_reason()
            assert reason.startswith("could not build")
        assert fused_attention.unavailable_reason() is not None
        hlo = jax.jit(lambda q, kv, m: multihead_attention(q, kv, m, 2)).lower(qv, kvv, kv_valid).as_text()
        assert "deviloc_attention" not in hlo
        with pytest.raises(RuntimeError, match="fused attention unavailable"):
            multihead_attention(qv, kvv, kv_valid, 2, impl="fused")
        monkeypatch.setenv("DEVILOC_FUSED_ATTENTION", "0")
        fused_attention.unavailable_reason.cache_clear()
        assert fused_attention.unavailable_reason() == "disabled by DEVILOC_FUSED_ATTENTION=0"
    finally:
        fused_attention.unavailable_reason.cache_clear()
    with pytest.raises(ValueError, match="head width"):
        multihead_attention(qv[:, :16], kvv[:, :32], kv_valid, 2, impl="fused")
    with pytest.raises(ValueError, match="impl"):
        multihead_attention(qv, kvv, kv_valid, 2, impl="triton")


def test_the_best_instruction_set_runs_unless_one_is_named(monkeypatch):
    """AVX-512 before AVX2 by the CPU's flags; DEVILOC_FUSED_ATTENTION names one, turns the kernel off,
    or is refused; a named set the CPU lacks is reported, not built."""
    monkeypatch.setattr(fused_attention.platform, "system", lambda: "Linux")
    monkeypatch.setattr(fused_attention.platform, "machine", lambda: "x86_64")
    cases = [({"avx512f", "avx512dq", "avx2", "fma"}, "1", ["avx512", "avx2"], "avx512"),
             ({"avx512f", "avx512dq", "avx2", "fma"}, "avx2", ["avx512", "avx2"], "avx2"),
             ({"avx2", "fma"}, "1", ["avx2"], "avx2"),
             ({"avx2", "fma"}, "avx512", ["avx2"], "avx512"),
             ({"avx2", "fma", "avx512f"}, "1", ["avx2"], "avx2"),        # AVX-512 without DQ
             ({"avx2"}, "1", [], None),                                  # AVX2 without FMA
             ({"avx512f", "avx512dq", "avx2", "fma"}, "0", ["avx512", "avx2"], None)]
    try:
        for flags, setting, runnable, chosen in cases:
            monkeypatch.setattr(fused_attention, "_cpu_flags", lambda flags=flags: flags)
            monkeypatch.setenv("DEVILOC_FUSED_ATTENTION", setting)
            fused_attention.unavailable_reason.cache_clear()
            assert (fused_attention.cpu_isas(), fused_attention.chosen_isa()) == (runnable, chosen), (flags, setting)
            if chosen == "avx512" and "avx512" not in runnable:
                assert fused_attention.unavailable_reason() == "this CPU lacks avx512f, avx512dq (avx512)"
            elif chosen is None:
                assert fused_attention.unavailable_reason() == (
                    "disabled by DEVILOC_FUSED_ATTENTION=0" if setting == "0" else
                    "this CPU has none of avx512 (avx512f, avx512dq, fma); avx2 (avx2, fma)")
        monkeypatch.setenv("DEVILOC_FUSED_ATTENTION", "avx3")
        with pytest.raises(ValueError, match="DEVILOC_FUSED_ATTENTION='avx3'.*avx512, avx2"):
            fused_attention.chosen_isa()
        monkeypatch.setattr(fused_attention.platform, "machine", lambda: "aarch64")
        monkeypatch.setenv("DEVILOC_FUSED_ATTENTION", "1")
        fused_attention.unavailable_reason.cache_clear()
        assert fused_attention.cpu_isas() == []
        assert fused_attention.unavailable_reason() == "needs x86-64 Linux, this is Linux aarch64"
    finally:
        fused_attention.unavailable_reason.cache_clear()


def test_build_compiles_once_and_leaves_no_temporary_files(kernel, tmp_path):
    cxx = fused_attention._compiler()
    lib = fused_attention.build(tmp_path / "kernels", cxx, kernel)
    mtime = lib.stat().st_mtime_ns
    assert fused_attention.build(tmp_path / "kernels", cxx, kernel) == lib and lib.stat().st_mtime_ns == mtime
    assert [p.name for p in (tmp_path / "kernels").iterdir()] == [lib.name] and kernel in lib.name
