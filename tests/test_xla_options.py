"""XLA:CPU compiler options: they take effect, change results only by rounding, and nest."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from deviloc_jax import xla_options as xo


def _layer_norm_mlp(x, w):
    x = (x - x.mean(-1, keepdims=True)) / jnp.sqrt(x.var(-1, keepdims=True) + 1e-5)
    return jax.nn.relu(x @ w).sum(-1)


@pytest.fixture
def args():
    rng = np.random.default_rng(0)
    return (jnp.asarray(rng.normal(size=(256, 64)).astype(np.float32)),
            jnp.asarray(rng.normal(size=(64, 32)).astype(np.float32)))


@pytest.mark.parametrize("preset", sorted(xo.COMPILER_OPTIONS))
def test_preset_compiles_with_its_options_and_matches_plain_jit(preset, args):
    fn = xo.jit(_layer_norm_mlp, options=preset)
    np.testing.assert_allclose(fn(*args), jax.jit(_layer_norm_mlp)(*args), rtol=1e-5, atol=1e-5)
    if not xo._known(xo.YNN_FUSION):  # an older jaxlib: plain jax.jit
        assert xo.compiler_options(preset) == {}
        return
    assert xo.compiler_options(preset) == xo.COMPILER_OPTIONS[preset]
    hlo = fn.lower(*args).compile().as_text()
    if preset == "conv":
        assert "__ynn_fusion" not in hlo        # the option reached the compiler (jaxlib 0.10's
                                                # default hands these reductions to YNNPACK)
    assert fn._cache_size() == 1


def test_nested_inside_another_jit_uses_the_outer_options(args):
    inner = xo.jit(_layer_norm_mlp, options="conv")
    outer = jax.jit(lambda x, w: inner(x, w) * 2)
    np.testing.assert_allclose(outer(*args), 2 * jax.jit(_layer_norm_mlp)(*args), rtol=1e-5, atol=1e-5)


def test_unknown_preset_and_opt_out(monkeypatch):
    with pytest.raises(ValueError, match="unknown XLA options preset 'fast'"):
        xo.jit(_layer_norm_mlp, options="fast")
    monkeypatch.setenv("DEVILOC_XLA_DEFAULTS", "1")
    assert xo.compiler_options("conv") == {}


def test_importing_and_probing_wrapped_functions_initialises_no_backend():
    """pytest's collection (and inspect) probe module attributes: a wrapped function answers
    them without creating its jit, so no backend exists before the first call (forking after a
    backend is up is unsafe: mutmut's fork server relies on this)."""
    import subprocess
    import sys

    code = ("from jax._src import xla_bridge as xb\n"
            "from deviloc_jax.lifting import infer_2d3d\n"
            "assert getattr(infer_2d3d, '_pytestfixturefunction', None) is None\n"
            "assert not hasattr(infer_2d3d, 'pytestmark') and infer_2d3d.__name__ == 'infer_2d3d'\n"
            "assert not xb.backends_are_initialized()\n"
            "assert infer_2d3d._cache_size() == 0 and xb.backends_are_initialized()\n")
    subprocess.run([sys.executable, "-c", code], check=True)
