"""TopicFM ("fast" variant) in Flax: FPN backbone, TopicFormer, coarse and fine matching.

A port of TopicFM (Giang et al., AAAI 2023) as DeViLoc uses it, in inference mode,
with static shapes: every coarse cell of image0 has at most one mutual-nearest
match, so the coarse and fine stages are evaluated for *all* cells of image0
under a validity mask, and `select_matches` keeps the `n_matches` best by final
confidence. The result equals the original's variable-length match list
re-sorted by confidence and cut to `n_matches`.

Layout: images NHWC ([B, H, W, 1], grey in [0, 1]); coarse grid at 1/8 and fine
maps at 1/2 of the image; cell index i = y * Wc + x (row-major, as the original).
Keypoints are in original-image pixels as the original gives them: a coarse cell
(x, y) is at (x, y) * 8 * scale, fine offsets are added in units of 2 * scale.
"""
from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from typing import Any, Mapping

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from deviloc_jax.checkpoint import (ModelNotInCheckpoint, conv_kernel, convert_state_dict, identity,
                                    linear_kernel, state_dict_from_checkpoint)
from deviloc_jax.images import read_grey
from deviloc_jax.matching import MatchSet, params_digest, row_block
from deviloc_jax.models.layers import TORCH_LN_EPS, FrozenBatchNorm, gelu
from deviloc_jax.pixels import long_side_size, resize
from deviloc_jax.xla_options import jit as xla_jit

INF = 1e9  # the original's masking constant


# --------------------------------------------------------------------------- config

@dataclass(frozen=True)
class TopicFMConfig:
    """TopicFM hyper-parameters (names follow the original's lower-cased yacs config). The defaults
    are TopicFM-fast as DeViLoc ships it (`CONFIGS["topicfm_fast"]`).

    resolution: (coarse, fine) strides of the backbone outputs w.r.t. the image.
    fine_window_size: side of the fine window around each coarse match (odd).
    initial_dim, block_dims: FPN widths.
    d_model, nhead, layer_names, attention, n_topics, n_samples, n_topic_transformers:
      TopicFormer (coarse) settings; attention "full" | "linear".
    match_thr, border_rm: coarse matching threshold on the dual-softmax and border width
      (in coarse cells) where no match is taken.
    fine_d_model, n_mlp_mixer_blocks: fine network.
    fine_temperature: DynamicFineMatching's softmax temperature at inference.
    n_matches: static number of matches kept per pair (DeViLoc's matcher.n_matches).
    image_size: long side the matcher resizes images to (DeViLoc's dataset img_size);
      images are only shrunk, never enlarged, then cut down to multiples of 16.
    """

    resolution: tuple[int, int] = (8, 2)
    fine_window_size: int = 5
    initial_dim: int = 128
    block_dims: tuple[int, ...] = (128, 192, 256, 384)
    d_model: int = 256
    nhead: int = 2
    layer_names: tuple[str, ...] = ("seed",) * 5
    attention: str = "full"
    n_topics: int = 100
    n_samples: int = 0
    n_topic_transformers: int = 1
    match_thr: float = 0.2
    border_rm: int = 2
    fine_d_model: int = 128
    n_mlp_mixer_blocks: int = 2
    fine_temperature: float = 0.1
    n_matches: int = 2048
    image_size: int = 640

    def __post_init__(self):
        if self.attention not in ("full", "linear"):
            raise ValueError(f"attention must be 'full' or 'linear', got {self.attention!r}")
        if any(n not in ("seed", "feat") for n in self.layer_names):
            raise ValueError(f"layer_names must be 'seed'/'feat', got {self.layer_names}")
        if self.fine_window_size % 2 != 1:
            raise ValueError(f"fine_window_size must be odd, got {self.fine_window_size}")
        if tuple(self.resolution) != (8, 2):
            raise ValueError(f"only the FPN's resolution (8, 2) exists, got {self.resolution}")
        if self.n_samples > self.n_topics:
            raise ValueError(f"n_samples {self.n_samples} > n_topics {self.n_topics}")

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], **overrides) -> "TopicFMConfig":
        """From the original's nested lower-case config (e.g. configs.json's topicfm_config)
        or from a flat dict written by `to_dict`."""
        if "coarse" in d:
            c, mc, f = d["coarse"], d["match_coarse"], d["fine"]
            kw = dict(resolution=tuple(d["resolution"]), fine_window_size=d["fine_window_size"],
                      initial_dim=d["fpn"]["initial_dim"], block_dims=tuple(d["fpn"]["block_dims"]),
                      d_model=c["d_model"], nhead=c["nhead"], layer_names=tuple(c["layer_names"]),
                      attention=c["attention"], n_topics=c["n_topics"], n_samples=c["n_samples"],
                      n_topic_transformers=c["n_topic_transformers"], match_thr=float(mc["thr"]),
                      border_rm=int(mc["border_rm"]), fine_d_model=f["d_model"],
                      n_mlp_mixer_blocks=f["n_mlp_mixer_blocks"])
            if d.get("backbone_type", "fpn") != "fpn" or d.get("fine_concat_coarse_feat", False):
                raise ValueError("only backbone_type 'fpn' without fine_concat_coarse_feat is ported")
        else:
            names = {f.name for f in dataclasses.fields(cls)}
            unknown = sorted(set(d) - names)
            if unknown:
                raise ValueError(f"unknown TopicFMConfig fields {unknown}")
            kw = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
        kw.update(overrides)
        return cls(**kw)

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}


# named configs: TopicFM-fast as DeViLoc ships it (topicfm_fast.ckpt; upstream default thresholds)
CONFIGS: dict[str, TopicFMConfig] = {"topicfm_fast": TopicFMConfig()}


# --------------------------------------------------------------------------- backbone

def _conv(features, kernel, stride=1, name=None, dtype=None):
    p = kernel // 2
    return nn.Conv(features, (kernel, kernel), strides=(stride, stride), padding=((p, p), (p, p)),
                   use_bias=False, name=name, dtype=dtype)


class ConvBlock(nn.Module):
    """Conv (no bias) -> BatchNorm (eps 1e-6) -> GELU. x [B, H, W, Cin] -> [B, H/stride, W/stride, C]."""

    features: int
    kernel: int = 3
    stride: int = 1
    dtype: Any = None

    @nn.compact
    def __call__(self, x):
        x = _conv(self.features, self.kernel, self.stride, name="conv", dtype=self.dtype)(x)
        return gelu(FrozenBatchNorm(eps=1e-6, name="norm")(x))


def _upsample2x_axis(x, axis: int):
    """Doubles one axis by linear interpolation with align_corners=True (torch's formula:
    src = i * (n-1)/(2n-1), out = (1-l) * x[floor] + l * x[floor+1])."""
    n = x.shape[axis]
    scale = np.float32((n - 1) / (2 * n - 1)) if n > 1 else np.float32(0)
    src = np.arange(2 * n, dtype=np.float32) * scale
    i0 = np.minimum(np.floor(src).astype(np.int32), n - 1)
    i1 = np.minimum(i0 + 1, n - 1)
    shape = [1] * x.ndim
    shape[axis] = 2 * n
    lam = jnp.asarray((src - i0).astype(np.float32), x.dtype).reshape(shape)
    return jnp.take(x, i0, axis=axis) * (1 - lam) + jnp.take(x, i1, axis=axis) * lam


def upsample2x(x):
    """x [B, H, W, C] -> [B, 2H, 2W, C], bilinear with align_corners=True."""
    return _upsample2x_axis(_upsample2x_axis(x, 1), 2)


class FPN(nn.Module):
    """TopicFM's FPN. image [B, H, W, 1] (H, W multiples of 16) ->
    (coarse [B, H/8, W/8, block_dims[2]], fine [B, H/2, W/2, block_dims[0]]), both layer-normed."""

    initial_dim: int = 128
    block_dims: tuple[int, ...] = (128, 192, 256, 384)
    dtype: Any = None

    @nn.compact
    def __call__(self, x):
        d, dt = self.block_dims, self.dtype
        if x.shape[1] % 16 or x.shape[2] % 16:
            raise ValueError(f"TopicFM needs image sides divisible by 16, got {x.shape[1]}x{x.shape[2]}")
        x0 = ConvBlock(self.initial_dim, 7, 2, dt, name="layer0")(x)
        feats, h = [], x0
        for li, (dim, stride) in enumerate(zip(d, (1, 2, 2, 2)), start=1):
            h = ConvBlock(dim, 3, stride, dt, name=f"layer{li}_0")(h)
            h = ConvBlock(dim, 3, 1, dt, name=f"layer{li}_1")(h)
            feats.append(h)
        x1, x2, x3, x4 = feats

        x3_out = _conv(d[3], 1, name="layer3_outconv", dtype=dt)(x3) + upsample2x(x4)
        x3_out = ConvBlock(d[2], dtype=dt, name="layer3_outconv2_0")(x3_out)
        x3_out = _conv(d[2], 3, name="layer3_outconv2_1", dtype=dt)(x3_out)

        x2_out = _conv(d[2], 1, name="layer2_outconv", dtype=dt)(x2) + upsample2x(x3_out)
        x2_out = ConvBlock(d[1], dtype=dt, name="layer2_outconv2_0")(x2_out)
        x2_out = _conv(d[1], 3, name="layer2_outconv2_1", dtype=dt)(x2_out)

        x1_out = _conv(d[1], 1, name="layer1_outconv", dtype=dt)(x1) + upsample2x(x2_out)
        x1_out = ConvBlock(d[0], dtype=dt, name="layer1_outconv2_0")(x1_out)
        x1_out = _conv(d[0], 3, name="layer1_outconv2_1", dtype=dt)(x1_out)

        ln = dict(epsilon=1e-6, use_fast_variance=False)
        coarse = nn.LayerNorm(name="norm_outlayer3", **ln)(x3_out.astype(jnp.float32))
        fine = nn.LayerNorm(name="norm_outlayer1", **ln)(x1_out.astype(jnp.float32))
        return coarse, fine


# --------------------------------------------------------------------------- attention

def full_attention(q, k, v, q_mask=None, kv_mask=None):
    """Scaled dot-product attention. q [B, L, H, D], k/v [B, S, H, D], masks [B, L] / [B, S]
    bool (True = real). Masked scores are set to -1e9 like the original's masked_fill
    (a masked query row attends uniformly). Returns [B, L, H, D]."""
    s = jnp.einsum("blhd,bshd->bhls", q / q.shape[-1] ** 0.5, k)
    if q_mask is not None:
        s = jnp.where(q_mask[:, None, :, None], s, -INF)
    if kv_mask is not None:
        s = jnp.where(kv_mask[:, None, None, :], s, -INF)
    a = jax.nn.softmax(s, axis=-1)
    return jnp.einsum("bhls,bshd->blhd", a, v)


def linear_attention(q, k, v, q_mask=None, kv_mask=None, eps=1e-6):
    """Linear attention with the elu+1 feature map (Katharopoulos et al.). Shapes as full_attention."""
    q = jax.nn.elu(q) + 1
    k = jax.nn.elu(k) + 1
    if q_mask is not None:
        q = q * q_mask[:, :, None, None]
    if kv_mask is not None:
        k = k * kv_mask[:, :, None, None]
        v = v * kv_mask[:, :, None, None]
    n = v.shape[1]
    v = v / n
    kv = jnp.einsum("bshd,bshv->bhdv", k, v)
    z = 1 / (jnp.einsum("blhd,bhd->blh", q, k.sum(axis=1)) + eps)
    return jnp.einsum("blhd,bhdv,blh->blhv", q, kv, z) * n


class _Kernel(nn.Module):
    """The kernel of a bias-free nn.Dense (same name, shape and init), for products taken in
    another order than x @ kernel."""

    features: int

    @nn.compact
    def __call__(self, in_features: int):
        return self.param("kernel", nn.initializers.lecun_normal(), (in_features, self.features))


def few_query_attention(q, source, wk, wv, kv_mask=None):
    """full_attention of q on source's key/value projections, multiplied in the other order:
    logits (q wk_h^T) source^T, message (a source) wv_h. Fewer FLOPs than projecting every
    source token when L (H - 1) < C (TopicFormer's seed layers: 100 seeds, 9600 tokens).

    q [B, L, H, D] queries; source [B, S, C]; wk, wv [C, H * D] projection kernels;
    kv_mask [B, S] bool or None. Returns [B, L, H, D] (full_attention's, up to float32 rounding).
    """
    b, l, h, d = q.shape
    c = source.shape[-1]
    qk = jnp.einsum("blhd,chd->bhlc", q / d ** 0.5, wk.reshape(c, h, d))   # [B, H, L, C]
    s = jnp.einsum("bhlc,bsc->bhls", qk, source)
    if kv_mask is not None:
        s = jnp.where(kv_mask[:, None, None, :], s, -INF)
    a_src = jnp.einsum("bhls,bsc->bhlc", jax.nn.softmax(s, axis=-1), source)
    return jnp.einsum("bhlc,chd->blhd", a_src, wv.reshape(c, h, d))


# the encoder and mixer layers are torch.nn.LayerNorm(d): torch's eps, two-pass variance
_TORCH_LN = dict(epsilon=TORCH_LN_EPS, use_fast_variance=False)


class EncoderLayer(nn.Module):
    """LoFTR encoder layer: attention message, LayerNorm, MLP on [x, message], LayerNorm, residual.

    x [B, L, C], source [B, S, C], x_mask [B, L], source_mask [B, S] (bool or None) -> [B, L, C].
    Full attention with few queries (L (nhead - 1) < C, no x_mask) runs as `few_query_attention`.
    """

    d_model: int
    nhead: int
    attention: str = "full"

    @nn.compact
    def __call__(self, x, source, x_mask=None, source_mask=None):
        b, c, h = x.shape[0], self.d_model, self.nhead
        dense = lambda n, name: nn.Dense(n, use_bias=False, name=name)  # noqa: E731
        q = dense(c, "q_proj")(x).reshape(b, -1, h, c // h)
        if self.attention == "full" and x_mask is None and x.shape[1] * (h - 1) < c:
            wk, wv = (_Kernel(c, name=n)(source.shape[-1]) for n in ("k_proj", "v_proj"))
            msg = few_query_attention(q, source, wk, wv, source_mask)
        else:
            k = dense(c, "k_proj")(source).reshape(b, -1, h, c // h)
            v = dense(c, "v_proj")(source).reshape(b, -1, h, c // h)
            attn = full_attention if self.attention == "full" else linear_attention
            msg = attn(q, k, v, x_mask, source_mask)
        msg = nn.LayerNorm(name="norm1", **_TORCH_LN)(dense(c, "merge")(msg.reshape(b, -1, c)))
        msg = dense(2 * c, "mlp_0")(jnp.concatenate([x, msg], axis=-1))
        msg = dense(c, "mlp_2")(gelu(msg))
        return x + nn.LayerNorm(name="norm2", **_TORCH_LN)(msg)


class TopicFormer(nn.Module):
    """Topic-guided coarse transformer (inference mode: no topic dropout, top-k topic sampling).

    feat0 [B, L, C], feat1 [B, S, C], mask0 [B, L], mask1 [B, S] (bool or None) ->
    (feat0 [B, L, C], feat1 [B, S, C]).
    n_samples = 0: the features attend to the seed (topic) tokens (feat_aug layers).
    n_samples > 0: per sampled topic, self/cross attention among the tokens assigned to
    it, with static shapes (all tokens, non-members masked and zeroed) instead of the
    original's per-topic gathering; members of unsampled topics keep their features.
    """

    d_model: int
    nhead: int
    layer_names: tuple[str, ...]
    attention: str
    n_topics: int
    n_samples: int
    n_topic_transformers: int

    @nn.compact
    def __call__(self, feat0, feat1, mask0=None, mask1=None):
        n, l, c = feat0.shape
        if c != self.d_model:
            raise ValueError(f"feature width {c} != d_model {self.d_model}")
        layer = lambda name: EncoderLayer(self.d_model, self.nhead, self.attention, name=name)  # noqa: E731
        layers = [layer(f"layers_{i}") for i in range(len(self.layer_names))]
        feat_aug = [layer(f"feat_aug_{i}") for i in range(2 * self.n_topic_transformers)]
        seed_tokens = self.param("seed_tokens", nn.initializers.normal(1.0), (self.n_topics, c))
        seeds = jnp.broadcast_to(seed_tokens[None], (n,) + seed_tokens.shape)

        feat = jnp.concatenate([feat0, feat1], axis=1)
        mask = None if mask0 is None else jnp.concatenate([mask0, mask1], axis=-1)
        for lay, name in zip(layers, self.layer_names):
            if name == "seed":
                seeds = lay(seeds, feat, None, mask)
            else:
                feat0 = lay(feat0, seeds, mask0, None)
                feat1 = lay(feat1, seeds, mask1, None)

        if self.n_samples == 0:
            # both images attend to the same seeds: one call on the concatenated tokens
            both = jnp.concatenate([feat0, feat1], axis=1)
            for aug in feat_aug:
                both = aug(both, seeds, mask, None)
            return both[:, :l], both[:, l:]
        return self._topic_sampling(feat, seeds, feat0, feat1, mask, feat_aug)

    def _topic_sampling(self, feat, seeds, feat0, feat1, mask, feat_aug):
        n, l, c = feat0.shape
        dmatrix = jnp.einsum("nmd,nkd->nmk", feat, seeds / c ** 0.5)
        prob = jax.nn.softmax(dmatrix, axis=-1)
        onehot = jax.nn.one_hot(jnp.argmax(dmatrix, axis=-1), self.n_topics, dtype=feat.dtype)
        if mask is not None:
            onehot = onehot * mask[..., None]
            prob = prob * mask[..., None]

        def l1(x):
            return x / jnp.maximum(jnp.abs(x).sum(-1, keepdims=True), 1e-12)

        theta = l1(l1(prob[:, :l].sum(1)) * l1(prob[:, l:].sum(1)))   # [N, K]
        _, topics = jax.lax.top_k(theta, self.n_samples)              # [N, n_samples]
        sel0 = jnp.take_along_axis(onehot[:, :l], topics[:, None, :], axis=-1)  # [N, L, ns]
        sel1 = jnp.take_along_axis(onehot[:, l:], topics[:, None, :], axis=-1)
        upd0, upd1 = jnp.zeros_like(feat0), jnp.zeros_like(feat1)
        for s in range(self.n_samples):
            m0, m1 = sel0[..., s] > 0, sel1[..., s] > 0
            f0, f1 = feat0 * m0[..., None], feat1 * m1[..., None]
            for it in range(self.n_topic_transformers):
                f0 = feat_aug[2 * it](f0, f0, m0, m0)
                f1 = feat_aug[2 * it](f1, f1, m1, m1)
                f0 = feat_aug[2 * it + 1](f0, f1, m0, m1)
                f1 = feat_aug[2 * it + 1](f1, f0, m1, m0)
            run = (m0.any(-1) & m1.any(-1))[:, None, None]  # the original skips empty topics
            upd0 = upd0 + jnp.where(run & m0[..., None], f0, 0.0)
            upd1 = upd1 + jnp.where(run & m1[..., None], f1, 0.0)
        keep0 = 1 - sel0.sum(-1, keepdims=True)
        keep1 = 1 - sel1.sum(-1, keepdims=True)
        # tokens of a skipped (empty-in-one-image) topic are zeroed, as in the original
        return keep0 * feat0 + upd0, keep1 * feat1 + upd1


# --------------------------------------------------------------------------- fine network

class MixerLayer(nn.Module):
    """MLP-mixer block: token-mixing MLP (+ LayerNorm) then channel MLP (+ LayerNorm), residuals.
    x [M, T, C] -> [M, T, C]."""

    n_tokens: int
    dim: int

    @nn.compact
    def __call__(self, x):
        t = jnp.swapaxes(x, 1, 2)                                  # [M, C, T]
        t = nn.Dense(self.n_tokens, name="mlp1_2")(gelu(nn.Dense(self.n_tokens, name="mlp1_0")(t)))
        x = x + nn.LayerNorm(name="norm1", **_TORCH_LN)(jnp.swapaxes(t, 1, 2))
        m = nn.Dense(self.dim, name="mlp2_2")(gelu(nn.Dense(self.dim, name="mlp2_0")(x)))
        return x + nn.LayerNorm(name="norm2", **_TORCH_LN)(m)


class FineNetwork(nn.Module):
    """MLP-mixer over the two windows plus a keypoint detector head on window 0.

    feat0, feat1 [M, WW, C] -> (feat0 [M, WW, C], feat1 [M, WW, C], score_map0 [M, WW])."""

    d_model: int
    n_feats: int
    n_mlp_mixer_blocks: int

    @nn.compact
    def __call__(self, feat0, feat1):
        ww = feat0.shape[1]
        feat = jnp.concatenate([feat0, feat1], axis=1)
        for i in range(self.n_mlp_mixer_blocks):
            feat = MixerLayer(2 * self.n_feats, self.d_model, name=f"encoder_layers_{i}")(feat)
        feat0, feat1 = feat[:, :ww], feat[:, ww:]
        score = MixerLayer(self.n_feats, self.d_model, name="detector_0")(feat0)
        score = nn.Dense(1, name="detector_1")(score)[..., 0]
        return feat0, feat1, score


# --------------------------------------------------------------------------- matching stages

def cell_xy(n_cells: int, width: int):
    """Cell index [n] -> (x, y) [n, 2] float, row-major grid of `width` columns."""
    i = jnp.arange(n_cells)
    return jnp.stack([i % width, i // width], axis=-1).astype(jnp.float32)


def _border_ok(hw, border, mask):
    """[B, H*W] bool: cell is outside the removed border (of the padded-mask extent if given)."""
    h, w = hw
    y = jnp.arange(h * w) // w
    x = jnp.arange(h * w) % w
    if border <= 0:
        return None
    ok = (y >= border) & (x >= border)
    if mask is None:
        return (ok & (y < h - border) & (x < w - border))[None]
    m = mask.reshape(-1, h, w)
    h_valid = m.sum(1).max(-1)   # tallest column of valid cells
    w_valid = m.sum(2).max(-1)   # widest row
    return ok[None] & (y[None] < (h_valid - border)[:, None]) & (x[None] < (w_valid - border)[:, None])


def dual_softmax_maxima(f0, f1, m0=None, m1=None, block: int = 96):
    """Row/column maxima of the dual softmax softmax(S, 0) * softmax(S, 1), S = f0 f1^T, one pair.

    f0 [L, C] (already scaled by 1/sqrt(C)), f1 [S, C]; m0 [L], m1 [S] bool masks or None
    (masked entries of S are -INF, as the original). Works in the log domain,
    log conf = 2 S - lse_rows - lse_cols: S is one matmul, then two passes over blocks of
    `block` rows (a divisor of L when one lies above block / 2): the first accumulates both
    log-sum-exps (the column one online), the second takes the maxima, so no [L, S] softmax
    is materialised (~25% faster on CPU, equal to float32 rounding). Masked entries get
    confidence 0: the original's are exp(-1e9)-small, or 1 / (L * S) where a whole row and
    column are padding, far below any threshold (here 0, and such rows are never mutual).
    Returns (row_max [L], j_ids [L] first argmax per row, col_max [S], mutual [L]: the row
    maximum is also its column's maximum).
    """
    n0, n1 = f0.shape[0], f1.shape[0]
    rows = row_block(n0, block)
    nb = -(-n0 // rows)
    pad = nb * rows - n0
    real = (jnp.arange(nb * rows) < n0).reshape(nb, rows)
    m0b = jnp.pad(m0, (0, pad)).reshape(nb, rows) if m0 is not None else real
    # one [L, S] matmul: faster than one per block, and a scan's stacked output would be
    # zero-filled first
    sims = (jnp.pad(f0, ((0, pad), (0, 0))) @ f1.T).reshape(nb, rows, n1)
    masked = m0 is not None or m1 is not None

    def unmasked(mb):  # [rows, S] (or [rows, 1]) entries both of whose cells are real
        return mb[:, None] & (True if m1 is None else m1[None, :])

    def sim_block(s, mb, ok):  # [rows, S] block of S, masked
        if masked:
            s = jnp.where(unmasked(mb), s, -INF)
        return jnp.where(ok[:, None], s, -jnp.inf) if pad else s           # padding rows: no mass

    def stats(carry, xs):
        cmax, csum = carry
        s = sim_block(*xs)
        rmax = jnp.max(s, axis=1)
        lse_row = rmax + jnp.log(jnp.sum(jnp.exp(s - rmax[:, None]), axis=1))
        new_max = jnp.maximum(cmax, jnp.max(s, axis=0))
        csum = csum * jnp.exp(cmax - new_max) + jnp.sum(jnp.exp(s - new_max[None, :]), axis=0)
        return (new_max, csum), lse_row

    init = (jnp.full((n1,), -jnp.inf, f0.dtype), jnp.zeros((n1,), f0.dtype))
    (cmax, csum), lse_rows = jax.lax.scan(stats, init, (sims, m0b, real))
    lse_col = cmax + jnp.log(csum)
    cols = jnp.arange(n1)

    def maxima(col_best, xs):
        s, lse_row, mb, ok = xs
        logc = (2 * s - lse_col[None, :]) - lse_row[:, None]
        if masked:   # masked entries: conf 0 (the original: ~0, see above)
            logc = jnp.where(unmasked(mb), logc, -jnp.inf)
        if pad:
            logc = jnp.where(ok[:, None], logc, -jnp.inf)
        best = jnp.max(logc, axis=1)
        arg = jnp.min(jnp.where(logc == best[:, None], cols[None, :], n1), axis=1)
        return jnp.maximum(col_best, jnp.max(logc, axis=0)), (best, arg)

    col_best, (row_best, j) = jax.lax.scan(maxima, jnp.full((n1,), -jnp.inf, f0.dtype),
                                           (sims, lse_rows, m0b, real))
    row_best, j = row_best.reshape(-1)[:n0], jnp.minimum(j.reshape(-1)[:n0], n1 - 1)
    return jnp.exp(row_best), j, jnp.exp(col_best), (row_best == col_best[j]) & (row_best > -jnp.inf)


def coarse_matching(feat0, feat1, hw0, hw1, thr, border_rm, mask0=None, mask1=None):
    """Dual-softmax mutual-nearest-neighbour matching, one candidate per image0 cell.

    feat0 [B, L, C], feat1 [B, S, C]: TopicFormer outputs; hw0 = (H0c, W0c), hw1 = (H1c, W1c);
    thr: confidence threshold; border_rm: border width in cells; mask0 [B, L], mask1 [B, S]
    bool padding masks (True = real) or None.
    Returns dict: j_ids [B, L] (best image1 cell per image0 cell), conf [B, L] (its dual-softmax
    confidence), valid [B, L] (a match of the original), row_max [B, L], col_max [B, S].
    """
    c = feat0.shape[-1]
    # scaling the smaller operand is cheaper than the L x S product, and exact for C = 4^k (256)
    f0 = feat0 / c ** 0.5
    if mask0 is None:
        row_max, j_ids, col_max, mutual = jax.vmap(dual_softmax_maxima)(f0, feat1)
    else:
        row_max, j_ids, col_max, mutual = jax.vmap(dual_softmax_maxima)(f0, feat1, mask0, mask1)
    valid = (row_max > thr) & mutual
    ok0, ok1 = _border_ok(hw0, border_rm, mask0), _border_ok(hw1, border_rm, mask1)
    if ok0 is not None:
        ok1 = jnp.broadcast_to(ok1, col_max.shape)
        valid = valid & ok0 & jnp.take_along_axis(ok1, j_ids, axis=1)
    return dict(j_ids=j_ids.astype(jnp.int32), conf=row_max, valid=valid, row_max=row_max,
                col_max=col_max)


MIN_FINE_BUCKET = 128


def fine_buckets(n_cells: int) -> list[int]:
    """Static sizes the fine stage may run at on a grid of n_cells: 128, 512, 2048, ... (x4, each at
    most half the grid), then n_cells. Few sizes keep the compile time small."""
    sizes, k = [], MIN_FINE_BUCKET
    while 2 * k <= n_cells:
        sizes.append(k)
        k *= 4
    return sizes + [n_cells]


def gather_windows(fmap, cells, n_cells_hw, window):
    """Fine windows centred on given coarse cells (torch F.unfold with zero padding, then indexing).

    fmap [B, Hf, Wf, C]; cells [B, K] int cell ids of the (Hc, Wc) = n_cells_hw grid ->
    [B, K, window**2, C], window pixels row-major.
    """
    b, hf, wf, c = fmap.shape
    hc, wc = n_cells_hw
    stride, p = hf // hc, window // 2
    if (hf + 2 * p - window) // stride + 1 != hc or (wf + 2 * p - window) // stride + 1 != wc:
        raise ValueError(f"fine map {hf}x{wf} does not fit the coarse grid {hc}x{wc}")
    x = jnp.pad(fmap, ((0, 0), (p, p), (p, p), (0, 0))).reshape(b, -1, c)
    k = jnp.arange(window)
    rows = (cells // wc * stride)[..., None, None] + k[None, None, :, None]   # [B, K, W, 1]
    cols = (cells % wc * stride)[..., None, None] + k[None, None, None, :]    # [B, K, 1, W]
    flat = (rows * (wf + 2 * p) + cols).reshape(b, -1)
    return jnp.take_along_axis(x, flat[..., None], axis=1).reshape(b, cells.shape[1], window * window, c)


def spatial_expectation(heatmap, window):
    """heatmap [M, W*W] (sums to 1) -> expected (x, y) [M, 2] in [-1, 1] (kornia dsnt, normalized)."""
    g = jnp.linspace(-1.0, 1.0, window, dtype=heatmap.dtype)
    h = heatmap.reshape(-1, window, window)
    return jnp.stack([(h * g[None, None, :]).sum((1, 2)), (h * g[None, :, None]).sum((1, 2))], axis=-1)


def dynamic_fine_matching(feat0, feat1, score0, window, temperature):
    """Sub-pixel refinement of both keypoints of each window pair.

    feat0, feat1 [M, WW, C] fine-network windows; score0 [M, WW] detector logits.
    Returns (offset0 [M, 2], offset1 [M, 2] in [-1, 1] window units, conf [M] = max of heatmap1).
    """
    heat0 = jax.nn.softmax(score0 / temperature, axis=-1)
    f0 = (feat0 * heat0[..., None]).sum(axis=1)
    sim = jnp.einsum("mc,mrc->mr", f0, feat1) / feat0.shape[-1] ** 0.5
    heat1 = jax.nn.softmax(sim, axis=-1)
    return spatial_expectation(heat0, window), spatial_expectation(heat1, window), heat1.max(axis=-1)


# --------------------------------------------------------------------------- the model

class TopicFM(nn.Module):
    """TopicFM (inference). Methods:

    extract(image [B, H, W, 1]) -> (coarse [B, H/8, W/8, 256], fine [B, H/2, W/2, 128]).
    match(coarse0, coarse1, fine0, fine1, scale0 [B, 2], scale1 [B, 2], mask0, mask1) -> dict of
      per-image0-cell outputs (see `match`); masks [B, Hc, Wc] bool at the coarse resolution.
    __call__(image0, image1, scale0, scale1, mask0=None, mask1=None) -> extract + match.
    """

    cfg: TopicFMConfig
    dtype: Any = None  # compute dtype of the backbone convolutions (None = float32)

    def setup(self):
        cfg = self.cfg
        self.backbone = FPN(cfg.initial_dim, tuple(cfg.block_dims), self.dtype)
        self.coarse_net = TopicFormer(cfg.d_model, cfg.nhead, tuple(cfg.layer_names), cfg.attention,
                                      cfg.n_topics, cfg.n_samples, cfg.n_topic_transformers)
        self.fine_net = FineNetwork(cfg.fine_d_model, cfg.fine_window_size ** 2, cfg.n_mlp_mixer_blocks)

    def extract(self, image):
        return self.backbone(image)

    def match(self, coarse0, coarse1, fine0, fine1, scale0, scale1, mask0=None, mask1=None):
        """Coarse + fine matching of pre-extracted backbone features, for every cell of image0.

        coarse0 [B, H0c, W0c, C], coarse1 [B, H1c, W1c, C], fine0 [B, H0f, W0f, Cf], fine1 likewise;
        scale0/scale1 [B, 2] original/resized size (x, y); mask0/mask1 [B, Hc, Wc] bool or None.
        Returns `match_stages`' dict plus feat_c0 [B, L, C], feat_c1 [B, S, C] (TopicFormer outputs).
        """
        if (mask0 is None) != (mask1 is None):
            raise ValueError("give both padding masks or neither")
        b, h0, w0, c = coarse0.shape
        h1, w1 = coarse1.shape[1:3]
        m0 = None if mask0 is None else mask0.reshape(b, -1).astype(bool)
        m1 = None if mask1 is None else mask1.reshape(b, -1).astype(bool)
        f0, f1 = self.coarse_net(coarse0.reshape(b, h0 * w0, c), coarse1.reshape(b, h1 * w1, c), m0, m1)
        out = self.match_stages(f0, f1, (h0, w0), (h1, w1), fine0, fine1, scale0, scale1, m0, m1)
        out.update(feat_c0=f0, feat_c1=f1)
        return out

    def match_stages(self, feat_c0, feat_c1, hw0, hw1, fine0, fine1, scale0, scale1, m0=None, m1=None):
        """Coarse matching, fine preprocessing, fine network and DynamicFineMatching.

        feat_c0 [B, L, C], feat_c1 [B, S, C]: transformed coarse features; hw0 = (H0c, W0c),
        hw1 = (H1c, W1c); fine0/fine1 [B, Hf, Wf, Cf]; scale0/scale1 [B, 2]; m0 [B, L], m1 [B, S]
        bool padding masks or None. Returns dict, one entry per image0 cell (L = H0c*W0c):
          row_max [B, L], col_max [B, S]: max of the dual-softmax matrix per row / column;
          j_ids [B, L] (row argmax), conf_c [B, L] (= row_max), valid [B, L]: coarse matches;
          mkpts0_c, mkpts1_c [B, L, 2]: coarse keypoints (original pixels);
          mkpts0_f, mkpts1_f [B, L, 2], conf_f [B, L], mconf [B, L] = conf_c * conf_f: fine stage,
            computed for every valid cell (entries of invalid cells are unspecified).
        """
        cfg = self.cfg
        (h0, w0), (h1, w1) = hw0, hw1
        b = feat_c0.shape[0]
        out = coarse_matching(feat_c0, feat_c1, hw0, hw1, cfg.match_thr, cfg.border_rm, m0, m1)
        j = out["j_ids"]

        res_c = cfg.resolution[0]
        xy0 = cell_xy(h0 * w0, w0)[None]
        xy1 = jnp.take_along_axis(cell_xy(h1 * w1, w1)[None], j[..., None], axis=1)
        mk0_c = xy0 * (res_c * scale0)[:, None, :]
        mk1_c = xy1 * (res_c * scale1)[:, None, :]

        n_cells = h0 * w0
        cells_all = jnp.broadcast_to(jnp.arange(n_cells)[None], (b, n_cells))

        def fine(cells):  # [B, K] image0 cells -> fine outputs [B, K, ...]
            return self._fine_stage(cells, jnp.take_along_axis(j, cells, axis=1), fine0, fine1, hw0, hw1,
                                    jnp.take_along_axis(mk0_c, cells[..., None], axis=1),
                                    jnp.take_along_axis(mk1_c, cells[..., None], axis=1), scale0, scale1)

        def scatter(cells, vals):  # [B, K, ...] -> [B, L, ...], zeros elsewhere
            put = lambda c, v: jnp.zeros((n_cells,) + v.shape[1:], v.dtype).at[c].set(v)  # noqa: E731
            return jax.vmap(put)(cells, vals)

        # The fine stage runs on the smallest bucket of cells (`fine_buckets`) that holds every
        # valid match of every pair: the best coarse matches come first.
        buckets = fine_buckets(n_cells)
        if len(buckets) == 1:
            fine_out = fine(cells_all)
        else:
            order = jnp.argsort(-jnp.where(out["valid"], out["conf"], -1.0), axis=1, stable=True)
            n_valid = out["valid"].sum(axis=1).max()
            branch = jnp.searchsorted(jnp.asarray(buckets), n_valid)
            fine_out = jax.lax.switch(branch, [
                (lambda k=k: tuple(scatter(order[:, :k], v) for v in fine(order[:, :k])))
                for k in buckets])
        mk0_f, mk1_f, conf_f = fine_out
        out.update(conf_c=out.pop("conf"), mkpts0_c=mk0_c, mkpts1_c=mk1_c, mkpts0_f=mk0_f,
                   mkpts1_f=mk1_f, conf_f=conf_f, mconf=out["row_max"] * conf_f)
        return out

    def _fine_stage(self, cells0, cells1, fine0, fine1, hw0, hw1, mk0_c, mk1_c, scale0, scale1):
        """Fine refinement of K coarse matches per pair: cells0/cells1 [B, K] cell ids in image0 /
        image1, mk0_c/mk1_c [B, K, 2] their coarse keypoints -> (mkpts0_f, mkpts1_f [B, K, 2],
        conf_f [B, K])."""
        cfg = self.cfg
        w, res_f = cfg.fine_window_size, cfg.resolution[1]
        b, k = cells0.shape
        win0 = gather_windows(fine0, cells0, hw0, w)
        win1 = gather_windows(fine1, cells1, hw1, w)
        ww, cf = w * w, win0.shape[-1]
        g0, g1, score = self.fine_net(win0.reshape(-1, ww, cf), win1.reshape(-1, ww, cf))
        off0, off1, conf_f = dynamic_fine_matching(g0, g1, score, w, cfg.fine_temperature)
        half = w // 2
        mk0_f = mk0_c + off0.reshape(b, k, 2) * half * (res_f * scale0)[:, None, :]
        mk1_f = mk1_c + off1.reshape(b, k, 2) * half * (res_f * scale1)[:, None, :]
        return mk0_f, mk1_f, conf_f.reshape(b, k)

    def __call__(self, image0, image1, scale0, scale1, mask0=None, mask1=None):
        c0, f0 = self.extract(image0)
        c1, f1 = self.extract(image1)
        return self.match(c0, c1, f0, f1, scale0, scale1, mask0, mask1)


def select_matches(out: Mapping[str, Any], n_matches: int) -> MatchSet:
    """The n_matches best valid matches by final confidence, per pair, padded.

    out: `TopicFM.match` output (mkpts0_f, mkpts1_f [B, L, 2], mconf, valid [B, L]).
    Returns MatchSet of [B, n_matches, ...]: valid entries first, conf descending (ties keep
    the cell order); padding has conf 0, valid False and zero keypoints.
    """
    score = jnp.where(out["valid"], out["mconf"], -jnp.inf)
    k = min(n_matches, score.shape[1])
    top, idx = jax.lax.top_k(score, k)
    valid = jnp.isfinite(top)
    take = lambda a: jnp.take_along_axis(a, idx[..., None], axis=1)  # noqa: E731
    kq = jnp.where(valid[..., None], take(out["mkpts0_f"]), 0.0)
    kr = jnp.where(valid[..., None], take(out["mkpts1_f"]), 0.0)
    conf = jnp.where(valid, top, 0.0)
    pad = n_matches - k
    if pad:
        kq, kr = (jnp.pad(a, ((0, 0), (0, pad), (0, 0))) for a in (kq, kr))
        conf, valid = jnp.pad(conf, ((0, 0), (0, pad))), jnp.pad(valid, ((0, 0), (0, pad)))
    return MatchSet(kq, kr, conf, valid)


# --------------------------------------------------------------------------- weights

def key_map(cfg: TopicFMConfig) -> dict:
    """{torch key: (flax path, transform)} for every weight of the original TopicFM (bare keys)."""
    km: dict = {}

    def conv(t, f):
        km[f"{t}.weight"] = (f + ("kernel",), conv_kernel)

    def bn(t, f):
        for tn, fn in (("weight", "scale"), ("bias", "bias"), ("running_mean", "mean"),
                       ("running_var", "var")):
            km[f"{t}.{tn}"] = (f + (fn,), identity)

    def ln(t, f):
        km[f"{t}.weight"] = (f + ("scale",), identity)
        km[f"{t}.bias"] = (f + ("bias",), identity)

    def dense(t, f, bias=True):
        km[f"{t}.weight"] = (f + ("kernel",), linear_kernel)
        if bias:
            km[f"{t}.bias"] = (f + ("bias",), identity)

    def block(t, f):
        conv(f"{t}.conv", f + ("conv",))
        bn(f"{t}.norm", f + ("norm",))

    bb = ("backbone",)
    block("backbone.layer0", bb + ("layer0",))
    for li in range(1, 5):
        for k in range(2):
            block(f"backbone.layer{li}.{k}", bb + (f"layer{li}_{k}",))
    for li in (3, 2, 1):
        conv(f"backbone.layer{li}_outconv", bb + (f"layer{li}_outconv",))
        block(f"backbone.layer{li}_outconv2.0", bb + (f"layer{li}_outconv2_0",))
        conv(f"backbone.layer{li}_outconv2.1", bb + (f"layer{li}_outconv2_1",))
    ln("backbone.norm_outlayer3", bb + ("norm_outlayer3",))
    ln("backbone.norm_outlayer1", bb + ("norm_outlayer1",))

    cn = ("coarse_net",)
    km["coarse_net.seed_tokens"] = (cn + ("seed_tokens",), identity)
    encoders = [(f"layers.{i}", f"layers_{i}") for i in range(len(cfg.layer_names))]
    encoders += [(f"feat_aug.{i}", f"feat_aug_{i}") for i in range(2 * cfg.n_topic_transformers)]
    for t, f in encoders:
        for name in ("q_proj", "k_proj", "v_proj", "merge"):
            dense(f"coarse_net.{t}.{name}", cn + (f, name), bias=False)
        dense(f"coarse_net.{t}.mlp.0", cn + (f, "mlp_0"), bias=False)
        dense(f"coarse_net.{t}.mlp.2", cn + (f, "mlp_2"), bias=False)
        ln(f"coarse_net.{t}.norm1", cn + (f, "norm1"))
        ln(f"coarse_net.{t}.norm2", cn + (f, "norm2"))

    fn_ = ("fine_net",)
    mixers = [(f"encoder_layers.{i}", f"encoder_layers_{i}") for i in range(cfg.n_mlp_mixer_blocks)]
    for t, f in mixers + [("detector.0", "detector_0")]:
        for mlp in ("mlp1", "mlp2"):
            for k in (0, 2):
                dense(f"fine_net.{t}.{mlp}.{k}", fn_ + (f, f"{mlp}_{k}"))
        ln(f"fine_net.{t}.norm1", fn_ + (f, "norm1"))
        ln(f"fine_net.{t}.norm2", fn_ + (f, "norm2"))
    dense("fine_net.detector.1", fn_ + ("detector_1",))
    return km


def param_template(cfg: TopicFMConfig) -> dict:
    """Shapes (ShapeDtypeStructs) of the model's params, without computing anything."""
    model = TopicFM(cfg)
    img = jnp.zeros((1, 32, 32, 1), jnp.float32)
    s = jnp.ones((1, 2), jnp.float32)
    shapes = jax.eval_shape(lambda: model.init(jax.random.PRNGKey(0), img, img, s, s))
    return shapes["params"]


def init_params(cfg: TopicFMConfig, seed: int = 0) -> dict:
    """Random params (for benchmarks and shape tests; not a trained model)."""
    img = jnp.zeros((1, 32, 32, 1), jnp.float32)
    s = jnp.ones((1, 2), jnp.float32)
    return jax.jit(TopicFM(cfg).init)(jax.random.PRNGKey(seed), img, img, s, s)["params"]


def params_from_checkpoint(obj: Any, cfg: TopicFMConfig | None = None) -> tuple[dict, dict]:
    """TopicFM params from a loaded torch checkpoint: a DeViLoc checkpoint (`model.matcher.*`),
    a standalone TopicFM checkpoint (`matcher.*` or bare keys) or a bare state_dict.

    Strict: raises CheckpointError listing missing / unexpected keys and shape mismatches
    (`num_batches_tracked` counters are ignored). Returns (params, config dict).
    """
    cfg = cfg or CONFIGS["topicfm_fast"]
    sd = state_dict_from_checkpoint(obj, ("model.matcher.", "matcher.", ""))
    if not any(k.startswith("backbone.") for k in sd):
        raise ModelNotInCheckpoint("no key starts with model.matcher., matcher. or backbone.: "
                                   f"not a TopicFM / DeViLoc checkpoint (first keys: {sorted(sd)[:5]})")
    params = convert_state_dict(sd, key_map(cfg), param_template(cfg))
    return params, cfg.to_dict()


def load_topicfm_params(weights: str | os.PathLike, cfg: TopicFMConfig | None = None) -> dict:
    """TopicFM params (nested dict of float32 arrays) from its torch checkpoint file: topicfm_fast.ckpt or
    the DeViLoc .ckpt (`params_from_checkpoint`; cfg: the expected config, default TopicFM-fast)."""
    from deviloc_jax.checkpoint import load_torch_checkpoint

    return params_from_checkpoint(load_torch_checkpoint(weights), cfg)[0]


# --------------------------------------------------------------------------- the Matcher

def resized_size(w: int, h: int, long_side: int | None, df: int = 16) -> tuple[int, int]:
    """DeViLoc's read_img_gray size rule: shrink so the long side is `long_side` (never enlarge),
    rounding each side, then floor both to multiples of df. Returns (w_new, h_new)."""
    h, w = long_side_size(h, w, long_side)
    return w // df * df, h // df * df


def preprocess(image: np.ndarray, long_side: int | None) -> tuple[np.ndarray, np.ndarray]:
    """RGB uint8 [H, W, 3] (or grey [H, W]) -> (grey float32 [h, w, 1] in [0, 1], scale [2] = (W/w, H/h)).

    Grey conversion cv2 RGB2GRAY, bilinear `pixels.resize`, as DeViLoc's read_img_gray (which reads
    grey straight from the file with cv2.IMREAD_GRAYSCALE; for JPEGs that decode can differ from
    RGB2GRAY of the colour decode by about one grey level)."""
    import cv2

    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] != 3):
        raise ValueError(f"expected an RGB uint8 image [H, W, 3], got {image.dtype} {image.shape}")
    grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
    h, w = grey.shape
    w_new, h_new = resized_size(w, h, long_side)
    if w_new < 16 or h_new < 16:
        raise ValueError(f"image {w}x{h} is too small for TopicFM (needs >= 16 px per side)")
    grey, scale = resize(grey, (h_new, w_new), cv2.INTER_LINEAR)
    return (grey.astype(np.float32) / 255)[..., None], scale


class TopicFMMatcher:
    """TopicFM behind deviloc_jax.matching.Matcher.

    extract(image RGB uint8 [H, W, 3]) -> dict(coarse [Hc, Wc, 256], fine [Hf, Wf, 128], scale [2]).
    match(fq, fr) -> MatchSet of n_matches (query = image0, reference = image1).
    sample(fr, xy [M, 2] original pixels) -> [M, 128] bilinear samples of the reference's
      backbone fine map (the original's `feat_map1`) at xy / (scale * 2), align_corners=True.
    config: the TopicFMConfig; weights_digest: hash of the params (both key the match cache).
    Each jitted function compiles once per input shape (image size / size pair).
    """

    name = "topicfm"
    read_image = staticmethod(read_grey)     # grey straight from the file, as the original reads it

    def __init__(self, params: Mapping, cfg: TopicFMConfig | None = None, dtype=None):
        self.config = cfg or CONFIGS["topicfm_fast"]
        self.params = jax.tree_util.tree_map(jnp.asarray, params)
        self.dim_feat = self.config.block_dims[0]
        self.n_matches = self.config.n_matches
        model = TopicFM(self.config, dtype=dtype)
        self.model = model
        self.trace_counts = {"extract": 0, "match": 0, "sample": 0}
        self.weights_digest = params_digest(self.params)

        def _extract(p, img):
            self.trace_counts["extract"] += 1
            c, f = model.apply({"params": p}, img[None], method=TopicFM.extract)
            return c[0], f[0]

        def _match(p, fq, fr):
            self.trace_counts["match"] += 1
            out = model.apply({"params": p}, fq["coarse"][None], fr["coarse"][None], fq["fine"][None],
                              fr["fine"][None], fq["scale"][None], fr["scale"][None], method=TopicFM.match)
            return jax.tree_util.tree_map(lambda a: a[0], select_matches(out, self.n_matches))

        def _sample(fr, xy):
            self.trace_counts["sample"] += 1
            return sample_fine(fr["fine"], fr["scale"], xy, self.config.resolution[1])

        # the backbone is faster on XLA's own convolutions ("conv"), the rest with YNNPACK
        # reductions ("attention"): docs/benchmarks.md, "Compiler options"
        self._extract = xla_jit(_extract, options="conv")
        self._match, self._sample = (xla_jit(f, options="attention") for f in (_match, _sample))

    def extract(self, image: np.ndarray) -> dict:
        grey, scale = preprocess(image, self.config.image_size)
        return self.extract_grey(grey, scale)

    def extract_grey(self, grey, scale) -> dict:
        """grey [h, w, 1] float in [0, 1] (sides multiples of 16), scale [2] -> features."""
        coarse, fine = self._extract(self.params, jnp.asarray(grey, jnp.float32))
        return {"coarse": coarse, "fine": fine, "scale": jnp.asarray(scale, jnp.float32)}

    def match(self, query: Mapping, ref: Mapping) -> MatchSet:
        return self._match(self.params, query, ref)

    def sample(self, ref: Mapping, xy) -> jax.Array:
        return self._sample(ref, jnp.asarray(xy, jnp.float32))


def sample_fine(fine, scale, xy, res_f: int = 2):
    """fine [Hf, Wf, C] backbone fine map, scale [2], xy [M, 2] original pixels -> [M, C]
    (DeViLoc's get_features_from_coords with scale * res_f)."""
    from deviloc_jax.geometry import bilinear_sample

    return bilinear_sample(fine, xy / (scale * res_f)[None, :])
