"""Multi-head softmax attention for PIN: XLA's blocked attention, the fused C++ CPU kernel
(`models.fused_attention`), and the dispatch between them (`multihead_attention`).

Both give the same results to float32 rounding; the kernel is faster on x86-64 CPUs with
AVX-512 or AVX2 + FMA and is taken by default there (docs/benchmarks.md).
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from deviloc_jax.models import fused_attention

_NEG = -1e30    # attention logit of a masked key (finite: an all-masked row stays NaN-free)
_SHIFT_MARGIN = 40.0                  # "bound": exp arguments stay <= 40, so they cannot overflow
_MIN_ROW_SUM = float(np.exp(-40.0))   # a smaller row sum: the bound was > 80 above the row maximum
_BOUND_MIN_BLOCK_BYTES = 1 << 23      # "auto": "bound" from logit blocks of 8 MiB (CPU break-even)
_SHIFTS = ("auto", "bound", "max")


def _weighted(e, vh1, ones: bool):
    """e [..., n, Nk] exponentials; vh1 [..., Nk, D + 1] (values, then ones) if `ones`, else
    [..., Nk, D] -> [..., n, D] e vh over the row sums (from the ones column, or a reduction)."""
    out = jnp.einsum("...qk,...kd->...qd", e, vh1)
    return (out[..., :-1], out[..., -1:]) if ones else (out, jnp.sum(e, axis=-1, keepdims=True))


def _block_max(qh, kh, vh1, bias, ones: bool = True):
    """qh [..., n, D]; kh [..., Nk, D]; vh1 [..., Nk, D + 1] (values, then ones; `ones` False:
    values only, [..., Nk, D]); bias [Nk]. Returns [..., n, D]: softmax(qh kh^T + bias) vh,
    shifted by each row's maximum (as torch)."""
    logits = jnp.einsum("...qd,...kd->...qk", qh, kh) + bias.reshape((1,) * (qh.ndim - 1) + (-1,))
    out, total = _weighted(jnp.exp(logits - jnp.max(logits, axis=-1, keepdims=True)), vh1, ones)
    return out / total


def _block_bound(qh, kh, vh1, bias, shift, ones: bool = True):
    """`_block_max` for 2D blocks with a given shift instead of a pass over the logits for the max.

    qh [n, D]; kh [Nk, D]; vh1 [Nk, D + 1] (or [Nk, D], `ones`: as `_block_max`); bias [Nk];
    shift [n]: an upper bound of each row's maximum logit minus _SHIFT_MARGIN. Each row sum is
    then >= exp(max - bound + margin); when one is below _MIN_ROW_SUM (or anything is not finite)
    the block is recomputed by `_block_max`, else terms the shift pushes below float32's range
    weigh < 1e-11 of the row. Returns [n, D].
    """
    out, total = _weighted(jnp.exp(qh @ kh.T + (bias[None, :] - shift[:, None])), vh1, ones)
    ok = jnp.all(jnp.isfinite(out)) & jnp.all(jnp.isfinite(total)) & (jnp.min(total) >= _MIN_ROW_SUM)
    return jax.lax.cond(ok, lambda: out / total, lambda: _block_max(qh, kh, vh1, bias, ones))


def attention(qh, kh, vh, kv_valid, block_bytes: int | None = 1 << 24, softmax_shift: str = "auto",
              row_sums: str = "ones"):
    """Softmax attention, one head and one block of queries at a time.

    qh: [H, Nq, D] scaled queries; kh, vh: [H, Nk, D]; kv_valid: [Nk] bool (False = masked key).
    block_bytes: target size of one block of logits [rows, Nk]: Nq in the fewest blocks of at
      most a power of two (>= 16) rows that fit, evened out to a multiple of 8 rows (LighterGlue's
      3584 queries: 4 x 896, not 4 x 1024 with 512 padded); None = all heads and queries at once,
      shifted by the row maximum
      (XLA's cost analysis then counts every FLOP, see bench/core.py).
    softmax_shift: what the logits are shifted by before exp (the result is the same to float32
      rounding). "max": each row's maximum, as torch. "bound": the Cauchy-Schwarz bound
      |q| max|k| over valid keys minus 40, which saves the max pass over the logits, with an
      exact recompute of a block whose row sums show the bound was too loose (`_block_bound`).
      "auto": "bound" for blocks of >= 8 MiB of logits, where it is faster on CPU (PIN 4096/2000
      ~10%), else "max" (its extra checks cost more on small blocks). Under `vmap` the
      recompute's `lax.cond` runs both branches: use "max" there.
    row_sums: the softmax denominators. "ones": from a ones column appended to the values (no
      separate pass over the logits; best at head widths 32 and 64, PIN). "reduce": a reduction
      of the exponentials (at width 96, LighterGlue, the 97-column product costs more: 2048 x
      2048 keys ~30% slower, docs/benchmarks.md).
    Returns [H, Nq, D].
    Each block is a pair of plain 2D matmuls (lax.map over head x query block), which XLA:CPU
    runs faster than head-batched blocks; the row sums come from a ones column appended to the
    values, so no separate reduction pass over the logits (docs/benchmarks.md).
    """
    if softmax_shift not in _SHIFTS:
        raise ValueError(f"softmax_shift must be one of {_SHIFTS}, got {softmax_shift!r}")
    h, nq, d = qh.shape
    nk = kh.shape[1]
    kv_valid = kv_valid.astype(bool)
    bias = jnp.where(kv_valid, 0.0, _NEG).astype(qh.dtype)
    if row_sums not in ("ones", "reduce"):
        raise ValueError(f"row_sums must be 'ones' or 'reduce', got {row_sums!r}")
    ones = row_sums == "ones"
    vh1 = jnp.concatenate([vh, jnp.ones((h, nk, 1), vh.dtype)], axis=-1) if ones else vh   # [H, Nk, D (+ 1)]
    if block_bytes is None:
        return _block_max(qh, kh, vh1, bias, ones)
    rows = min(nq, max(16, 1 << int(np.log2(max(1, block_bytes // (4 * nk))))))
    nb = -(-nq // rows)
    rows = min(rows, -(-nq // (8 * nb)) * 8)        # the fewest blocks, evened out: little padding
    blocks = jnp.pad(qh, ((0, 0), (0, nb * rows - nq), (0, 0))).reshape(h * nb, rows, d)
    head = jnp.arange(h * nb) // nb
    if softmax_shift == "auto":
        softmax_shift = "bound" if rows * nk * qh.dtype.itemsize >= _BOUND_MIN_BLOCK_BYTES else "max"
    if softmax_shift == "max":
        out = jax.lax.map(lambda x: _block_max(x[0], kh[x[1]], vh1[x[1]], bias, ones), (blocks, head))
    else:
        k2max = jnp.max(jnp.where(kv_valid[None, :], jnp.sum(kh * kh, axis=-1), 0.0), axis=-1)   # [H]
        shift = jax.lax.stop_gradient(
            jnp.sqrt(jnp.sum(blocks * blocks, axis=-1) * k2max[head][:, None]) - _SHIFT_MARGIN)  # [H*nb, rows]
        out = jax.lax.map(lambda x: _block_bound(x[0], kh[x[1]], vh1[x[1]], bias, x[2], ones),
                          (blocks, head, shift))
    return out.reshape(h, nb * rows, d)[:, :nq]


_IMPLS = ("auto", "xla", "fused")


def _xla_multihead(qv, kvv, kv_valid, nhead: int, block_bytes: int | None, softmax_shift: str):
    """`multihead_attention` through `attention` (XLA's matmuls and softmax)."""
    nq, c = qv.shape
    d = c // nhead
    qh = (qv.reshape(nq, nhead, d) * (d ** -0.5)).transpose(1, 0, 2)           # [H, Nq, d]
    kh = kvv[:, :c].reshape(-1, nhead, d).transpose(1, 0, 2)                    # [H, Nk, d]
    vh = kvv[:, c:].reshape(-1, nhead, d).transpose(1, 0, 2)
    x = attention(qh, kh, vh, kv_valid, block_bytes, softmax_shift)              # [H, Nq, d]
    return x.transpose(1, 0, 2).reshape(nq, c)


@functools.partial(jax.custom_vjp, nondiff_argnums=(3, 4, 5))
def _fused_multihead(qv, kvv, kv_valid, nhead: int, block_bytes: int | None, softmax_shift: str):
    """`multihead_attention` through the CPU kernel. Differentiated, it runs XLA's attention instead
    (forward and backward: the kernel keeps no residuals), so training costs what it did."""
    bias = jnp.where(kv_valid, 0.0, _NEG).astype(qv.dtype)
    return fused_attention.attention(qv, kvv, bias, qv.shape[1] // nhead)


def _fused_fwd(qv, kvv, kv_valid, nhead, block_bytes, softmax_shift):
    return jax.vjp(lambda q, kv: _xla_multihead(q, kv, kv_valid, nhead, block_bytes, softmax_shift), qv, kvv)


def _fused_bwd(nhead, block_bytes, softmax_shift, vjp, g):
    return (*vjp(g), None)


_fused_multihead.defvjp(_fused_fwd, _fused_bwd)


def multihead_attention(qv, kvv, kv_valid, nhead: int, block_bytes: int | None = 1 << 24,
                        softmax_shift: str = "auto", impl: str = "auto"):
    """Multi-head softmax attention on projected inputs (the layout of upstream's q / kv layers).

    qv: [Nq, C] queries before the 1/sqrt(C / nhead) scaling; head h in columns h*C/H:(h+1)*C/H.
    kvv: [Nk, 2C] keys (first C columns), then values, same head order.
    kv_valid: [Nk] bool (False = masked key).
    impl: "xla": `attention` (blocked, with block_bytes and softmax_shift). "fused": the C++ CPU
      kernel (`models.fused_attention`, row-max softmax); its derivatives come from XLA's attention
      (under `jax.grad` the forward runs there too); raises where it cannot run. "auto": "fused"
      on the CPU backend where the kernel is available for this head width and float32 inputs,
      else "xla" (`fused_attention.unavailable_reason` says why, and warns when a build failed).
    Returns [Nq, C].
    """
    if impl not in _IMPLS:
        raise ValueError(f"attention impl must be one of {_IMPLS}, got {impl!r}")
    d = qv.shape[1] // nhead
    usable = fused_attention.supports(d, kvv.shape[0]) and qv.dtype == kvv.dtype == jnp.float32

    def xla(qv, kvv, kv_valid):
        return _xla_multihead(qv, kvv, kv_valid, nhead, block_bytes, softmax_shift)

    def fused(qv, kvv, kv_valid):
        return _fused_multihead(qv, kvv, kv_valid, nhead, block_bytes, softmax_shift)

    if impl == "fused":
        if not usable:
            raise ValueError(f"fused attention needs head width in {fused_attention.HEAD_DIMS}, >= 1 key and "
                             f"float32; got head width {d}, {kvv.shape[0]} keys, {qv.dtype}/{kvv.dtype}")
        reason = fused_attention.unavailable_reason()
        if reason is not None:
            raise RuntimeError(f"fused attention unavailable: {reason}")
        return fused(qv, kvv, kv_valid)
    if impl == "auto" and usable and fused_attention.runs_by_default():
        return jax.lax.platform_dependent(qv, kvv, kv_valid, cpu=fused, default=xla)
    return xla(qv, kvv, kv_valid)
