"""Building blocks shared by the Flax models."""
from __future__ import annotations

import math

import flax.linen as nn
import jax

TORCH_LN_EPS = 1e-5  # torch.nn.LayerNorm's default eps (flax's is 1e-6)


def gelu(x):
    """Exact (erf) GELU as torch.nn.GELU() computes it: 0.5 x (1 + erf(x / sqrt 2)). x [...] -> [...].

    jax.nn.gelu(approximate=False) goes through erfc, which XLA:CPU expands into a costlier
    polynomial: this form made PIN 4-11% faster on the 2-core benchmark machine
    (docs/benchmarks.md) and is the original's formula.
    """
    return 0.5 * x * (1 + jax.lax.erf(x * (1 / math.sqrt(2))))


class FrozenBatchNorm(nn.Module):
    """BatchNorm in inference mode, running statistics as parameters: (x - mean) / sqrt(var + eps),
    then * scale + bias when affine (torch's order of operations). x [..., C] -> [..., C].

    eps: torch's default 1e-5 (TopicFM's blocks use 1e-6); affine: False for torch's
    BatchNorm(affine=False) (XFeat), which has no scale and bias parameters.
    """

    eps: float = 1e-5
    affine: bool = True

    @nn.compact
    def __call__(self, x):
        c = x.shape[-1]
        shape = (1,) * (x.ndim - 1) + (c,)
        mean = self.param("mean", nn.initializers.zeros, (c,))
        var = self.param("var", nn.initializers.ones, (c,))
        y = (x - mean.astype(x.dtype).reshape(shape)) * jax.lax.rsqrt(var + self.eps).astype(x.dtype).reshape(shape)
        if not self.affine:
            return y
        scale = self.param("scale", nn.initializers.ones, (c,))
        bias = self.param("bias", nn.initializers.zeros, (c,))
        return y * scale.astype(x.dtype).reshape(shape) + bias.astype(x.dtype).reshape(shape)
