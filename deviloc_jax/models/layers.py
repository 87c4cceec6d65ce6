"""Building blocks shared by the Flax models."""
from __future__ import annotations

import math

import jax


def gelu(x):
    """Exact (erf) GELU as torch.nn.GELU() computes it: 0.5 x (1 + erf(x / sqrt 2)). x [...] -> [...].

    jax.nn.gelu(approximate=False) goes through erfc, which XLA:CPU expands into a costlier
    polynomial: this form made PIN 4-11% faster on the 2-core benchmark machine
    (docs/benchmarks.md) and is the original's formula.
    """
    return 0.5 * x * (1 + jax.lax.erf(x * (1 / math.sqrt(2))))
