"""XLA:CPU compiler options the models are jitted with.

Recent XLA:CPU hands some convolutions, dots and reductions to its YNNPACK library by
default (`xla_cpu_experimental_ynn_fusion_type`). Measured on the 2-core benchmark machine
(docs/benchmarks.md, "Compiler options"), that default is slower for this project's models:

    "conv"      no YNNPACK fusions: XFeat's CNN ~25% and TopicFM's backbone ~8% faster (their
                YNNPACK convolutions and full-image reductions are slower than XLA's own
                kernels).
    "attention" YNNPACK for reductions only: PIN and TopicFM's matching 5-10% faster
                (LayerNorm/softmax reductions and what XLA fuses with them, e.g. PIN's
                attention blocks, run in YNNPACK; other dots in XLA's own matmul).

`jit(fun, options=..., **jit_kwargs)` is `jax.jit` with the named compiler options where this
jaxlib knows them (older ones do not: plain `jax.jit` then), on every backend (other backends
ignore CPU options). DEVILOC_XLA_DEFAULTS=1 turns them off (XLA's defaults).
Results agree with XLA's defaults to float32 rounding (~1e-5).
"""
from __future__ import annotations

import functools
import os

import jax

YNN_FUSION = "xla_cpu_experimental_ynn_fusion_type"

# name -> compiler options
COMPILER_OPTIONS: dict[str, dict[str, str]] = {
    "conv": {YNN_FUSION: ""},
    "attention": {YNN_FUSION: "LIBRARY_FUSION_TYPE_REDUCE"},
}


@functools.cache
def _known(option: str) -> bool:
    try:
        jax.jit(lambda x: x + 1, compiler_options={option: ""}).lower(1.0).compile()
    except jax.errors.JaxRuntimeError:
        return False
    return True


def _check(name: str) -> None:
    if name not in COMPILER_OPTIONS:
        raise ValueError(f"unknown XLA options preset {name!r}; known: {sorted(COMPILER_OPTIONS)}")


def compiler_options(name: str) -> dict[str, str]:
    """The compiler options `name` ("conv" or "attention") that this jaxlib accepts ({} when disabled)."""
    _check(name)
    if os.environ.get("DEVILOC_XLA_DEFAULTS") == "1":
        return {}
    return {k: v for k, v in COMPILER_OPTIONS[name].items() if _known(k)}


# what a lazily jitted function forwards to its jit (everything else is an AttributeError)
_JIT_ATTRIBUTES = frozenset({"lower", "trace", "eval_shape", "clear_cache", "_cache_size"})


class _LazyJit:
    """jax.jit of `fun` with the compiler options `options` names, created at first use (importing a module that
    wraps functions does not initialise a backend); attributes pass through to it."""

    def __init__(self, fun, options: str, jit_kwargs: dict):
        _check(options)
        self._fun, self._options, self._kwargs = fun, options, jit_kwargs
        self._jitted = self._nested = None
        functools.update_wrapper(self, fun)

    def _get(self):
        if self._jitted is None:
            self._jitted = jax.jit(self._fun, compiler_options=compiler_options(self._options) or None,
                                   **self._kwargs)
        return self._jitted

    def __call__(self, *args, **kwargs):
        if any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves((args, kwargs))):
            # inside another jit: options belong to the outermost one only
            if self._nested is None:
                self._nested = jax.jit(self._fun, **self._kwargs)
            return self._nested(*args, **kwargs)
        return self._get()(*args, **kwargs)

    def __getattr__(self, name):
        # only the jitted function's own API: tools that probe attributes (pytest collecting a
        # module, inspect) must not initialise a backend, which makes a later fork unsafe
        if name not in _JIT_ATTRIBUTES:
            raise AttributeError(name)
        return getattr(self._get(), name)


def jit(fun=None, *, options: str, **jit_kwargs):
    """`jax.jit(fun, **jit_kwargs)` compiled with `compiler_options(options)` (a name of
    COMPILER_OPTIONS); also a decorator (`@jit(options="attention", static_argnames=...)`)."""
    if fun is None:
        return lambda f: _LazyJit(f, options, jit_kwargs)
    return _LazyJit(fun, options, jit_kwargs)
