"""PIN, DeViLoc's Point Inference Network, in Flax (single reference view; vmap over views).

Given the observed 3D points of a reference view (with their visual features) and
2D keypoints of that view (with features), PIN predicts a depth for every keypoint
and a confidence. Layout, in the order it runs:

    observed points -> camera frame; depth normalised by min/max of valid observed depths
    obs:  pts2d_emb(xy / z * pts2d_scale), depth_emb(norm_depth * depth_scale)
          -> depth_enc (self-attention over obs depths) -> pts3d_emb(concat)     [No, dim_point]
    kpts: pts2d_emb(K^-1 [x, y, 1] [:2] * pts2d_scale) -> propa layers (cross to obs)  [Nk, dim_point]
    merge2d / merge3d: MLP(concat(point embedding, visual feature))             [*, dim_model]
    n_infer_layers x (obs self-attention, kpts cross-attention to obs)
    depth head -> depth = out * (max - min) + min;  conf head(concat(feat, depth / (max - min)))
    kpts3d = T^-1 (K^-1 [x, y, 1] * depth)

Attention layers are pre-norm with ONE LayerNorm (norm1) applied to both queries and
keys/values, layer-scales gamma1/gamma2, then a GELU MLP. Keypoints are never keys, so
padded keypoints cannot influence valid ones; padded observed points are masked out of
every attention and of the depth min/max.

    cfg = CONFIGS["topicfm"]
    pin = PIN(cfg)
    kpts3d, conf = pin.apply({"params": params}, obs_pts3d, obs_feats, obs_valid,
                             kpts2d, kpts_feats, kpts_valid, K, T)
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Mapping, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from deviloc_jax.checkpoint import (CheckpointError, KeyMap, ModelNotInCheckpoint, convert_state_dict, identity,
                                    linear_kernel, state_dict_from_checkpoint)
from deviloc_jax.cameras import undistort_points
from deviloc_jax.geometry import cam_to_world, pixel_rays, world_to_cam
from deviloc_jax.models.attention import multihead_attention
from deviloc_jax.models.layers import TORCH_LN_EPS, gelu



@dataclass(frozen=True)
class PINConfig:
    """Sizes of PIN (upstream `pts3d_infer` config plus the matcher's feature width).

    dim_point: width of the point (2D / depth) embeddings.
    dim_model: width after merging with visual features.
    nhead: attention heads in every layer.
    n_propa_layers: keypoint -> observed-point propagation layers.
    n_infer_layers: pairs of (observed self-attention, keypoint cross-attention).
    dim_feat: width of the matcher's visual features (TopicFM fine: 128, XFeat: 64).
    depth_prior: 0 = upstream PIN (the released weights). k > 0 = this project's variant: the
      depth head regresses a residual on the depth of the observed point nearest to the
      keypoint in the image, and both heads also see that depth, its pixel distance and the
      depth spread of the k nearest observed points (zero residual at initialisation, so an
      untrained PIN starts as the nearest-point rule).
    conf_prior: 1 (with depth_prior) = the confidence logit also has a linear term in the prior's
      trust features (that distance and spread), zero at initialisation: inside the confidence
      head they are 2 of its 260 inputs, and trained there with upstream's loss the confidence
      did not learn them, though a logistic fit on the two alone ranks PIN's errors.
    """

    dim_point: int = 128
    dim_model: int = 256
    nhead: int = 4
    n_propa_layers: int = 1
    n_infer_layers: int = 3
    dim_feat: int = 128
    depth_prior: int = 0
    conf_prior: int = 0

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "PINConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown PINConfig fields {unknown}; known: {sorted(names)}")
        return cls(**{k: int(v) for k, v in d.items()})


CONFIGS: dict[str, PINConfig] = {
    "topicfm": PINConfig(dim_feat=128),   # released DeViLoc weights (TopicFM fine features)
    "xfeat": PINConfig(dim_feat=64),      # XFeat* descriptors
    "xfeat-prior": PINConfig(dim_feat=64, depth_prior=4),   # XFeat*, residual on the nearest observed depth
    "xfeat-prior-conf": PINConfig(dim_feat=64, depth_prior=4, conf_prior=1),   # + the confidence's trust term
}

_TRUST_SCALE = 8.0   # undoes the prior's /8 on log1p(distance): O(1) inputs for the trust term


class MLP(nn.Module):
    """Linear -> GELU (exact erf) -> Linear. x [..., in] -> [..., out_dim]."""

    hidden: int
    out_dim: int

    @nn.compact
    def __call__(self, x):
        x = nn.Dense(self.hidden, name="fc1")(x)
        x = gelu(x)
        return nn.Dense(self.out_dim, name="fc2")(x)


class AttentionLayer(nn.Module):
    """Pre-norm multi-head attention block of upstream PIN (shared norm1 for q and kv).

    q: [Nq, dim] queries; kv: [Nkv, dim] keys/values; kv_valid: [Nkv] bool (False = ignored).
    Returns [Nq, dim] = x + gamma2 * MLP(norm2(x)), x = q + gamma1 * proj(attention).
    block_bytes, softmax_shift, attention_impl: implementation choices of `multihead_attention`.
    """

    dim: int
    nhead: int
    block_bytes: int | None = 1 << 24
    softmax_shift: str = "auto"
    attention_impl: str = "auto"

    @nn.compact
    def __call__(self, q, kv, kv_valid):
        norm1 = nn.LayerNorm(epsilon=TORCH_LN_EPS, name="norm1")
        qv = nn.Dense(self.dim, use_bias=False, name="q")(norm1(q))                 # [Nq, dim]
        kvv = nn.Dense(2 * self.dim, use_bias=False, name="kv")(norm1(kv))          # [Nkv, 2 dim]
        x = multihead_attention(qv, kvv, kv_valid.astype(bool), self.nhead, self.block_bytes,
                                self.softmax_shift, self.attention_impl)
        x = nn.Dense(self.dim, name="proj")(x)
        gamma1 = self.param("gamma1", nn.initializers.ones, (self.dim,))
        gamma2 = self.param("gamma2", nn.initializers.ones, (self.dim,))
        x = q + gamma1[None, :] * x
        y = MLP(2 * self.dim, self.dim, name="mlp")(nn.LayerNorm(epsilon=TORCH_LN_EPS, name="norm2")(x))
        return x + gamma2[None, :] * y


class _Head(nn.Module):
    """MLP(hidden) -> LayerNorm -> MLP(dim_model, 1). x [N, in] -> [N]."""

    hidden: int
    dim: int

    @nn.compact
    def __call__(self, x):
        x = MLP(self.hidden, self.dim, name="mlp1")(x)
        x = nn.LayerNorm(epsilon=TORCH_LN_EPS, name="norm")(x)
        return MLP(self.dim, 1, name="mlp2")(x)[:, 0]


class ObservedState(NamedTuple):
    """What PIN's keypoint stream needs of one view's observed points (`PIN.observed`); a pytree.

    obs_cam: [No, 3] observed points, camera frame; obs_valid: [No] bool; min_z, range_z: []
    the depth normalisation (min and max - min + 1e-8 over valid points; 0 and 1 + 1e-8 without);
    any_obs: [] bool; opts3d: [No, dim_point] keys of the propagation layers; ofeats: n_infer_layers
    x [No, dim_model], the keys of each keypoint cross-attention layer.
    """

    obs_cam: Any
    obs_valid: Any
    min_z: Any
    range_z: Any
    any_obs: Any
    opts3d: Any
    ofeats: tuple


class PIN(nn.Module):
    """Point Inference Network of DeViLoc (upstream `Pts3DInfer`), one reference view.

    Inputs (padded to static sizes):
      obs_pts3d: [No, 3] observed 3D points, world frame.
      obs_feats: [No, dim_feat] their visual features in the reference image.
      obs_valid: [No] bool, False on padding.
      kpts2d: [Nk, 2] reference keypoints, pixels of K.
      kpts_feats: [Nk, dim_feat] their visual features.
      kpts_valid: [Nk] bool, False on padding.
      K: [3, 3] intrinsics; T: [4, 4] world-to-camera pose of the reference view.
      dist: optional [8] OpenCV distortion of the keypoints (`cameras.undistort_points`,
        `Camera.opencv`); None = undistorted pixels (upstream dist_coeffs=None).
    Returns:
      kpts3d: [Nk, 3] predicted 3D points, world frame (0 where invalid).
      conf: [Nk] confidence in (0, 1) (0 where invalid or no valid observed point).
    The observed points never attend to keypoints, so the two streams run apart too:
    `apply(..., method=PIN.observed)` once per view, then `method=PIN.keypoints` on any subset of
    its keypoints (`lifting.lift_view` does so in chunks), with __call__'s results.
    attn_block_bytes, softmax_shift, attention_impl: implementation choices of
      `multihead_attention` (same results to float32 rounding). On the CPU "auto" runs the fused
      C++ kernel; XLA's attention is blocked by attn_block_bytes and shifted by softmax_shift,
      for which under `jax.vmap` pass "max" (`model.lift_views` does).
    """

    cfg: PINConfig
    attn_block_bytes: int | None = 1 << 24
    softmax_shift: str = "auto"
    attention_impl: str = "auto"

    def setup(self):
        c = self.cfg
        if c.conf_prior and not c.depth_prior:
            raise ValueError("PINConfig.conf_prior needs depth_prior > 0 (its inputs are the prior's)")

        def layer(dim, name):
            return AttentionLayer(dim, c.nhead, self.attn_block_bytes, self.softmax_shift, self.attention_impl,
                                  name=name)

        self.pts2d_scale = self.param("pts2d_scale", nn.initializers.constant(10.0), (2,))
        self.depth_scale = self.param("depth_scale", nn.initializers.constant(10.0), (1,))
        self.pts2d_emb = MLP(c.dim_point, c.dim_point, name="pts2d_emb")
        self.depth_emb = MLP(c.dim_point, c.dim_point, name="depth_emb")
        self.depth_enc = layer(c.dim_point, "depth_enc")
        self.pts3d_emb = nn.Dense(c.dim_point, use_bias=False, name="pts3d_emb")
        self.propa = [layer(c.dim_point, f"propa_{i}") for i in range(c.n_propa_layers)]
        self.merge2d = MLP(c.dim_model, c.dim_model, name="merge2d")
        self.merge3d = MLP(c.dim_model, c.dim_model, name="merge3d")
        self.infer = [layer(c.dim_model, f"infer_{i}") for i in range(2 * c.n_infer_layers)]
        self.out_coords = _Head(c.dim_model, c.dim_model, name="out_coords")
        self.out_conf = _Head(2 * c.dim_model, c.dim_model, name="out_conf")
        if c.conf_prior:
            self.conf_prior_term = nn.Dense(1, name="conf_prior")

    def observed(self, obs_pts3d, obs_feats, obs_valid, T) -> ObservedState:
        """The observed-point stream of one view (inputs as __call__'s). Returns ObservedState."""
        obs_valid = obs_valid.astype(bool)
        obs_cam = world_to_cam(T, obs_pts3d)
        z = obs_cam[:, 2]
        any_obs = jnp.any(obs_valid)
        min_z = jnp.where(any_obs, jnp.min(jnp.where(obs_valid, z, jnp.inf)), 0.0)
        max_z = jnp.where(any_obs, jnp.max(jnp.where(obs_valid, z, -jnp.inf)), 1.0)
        range_z = (max_z - min_z) + 1e-8

        obs_xy = obs_cam[:, :2] / (z[:, None] + 1e-8) * self.pts2d_scale[None, :]
        obs_depth = ((z - min_z) / range_z)[:, None]
        opts2d = self.pts2d_emb(obs_xy)
        odepth = self.depth_emb(obs_depth * self.depth_scale[None, :])
        odepth = self.depth_enc(odepth, odepth, obs_valid)
        opts3d = self.pts3d_emb(jnp.concatenate([opts2d, odepth], axis=-1))
        ofeat = self.merge3d(jnp.concatenate([opts3d, obs_feats], axis=-1))
        ofeats = []
        for i in range(self.cfg.n_infer_layers):
            ofeat = self.infer[2 * i](ofeat, ofeat, obs_valid)        # observed self
            ofeats.append(ofeat)
        return ObservedState(obs_cam, obs_valid, min_z, range_z, any_obs, opts3d, tuple(ofeats))

    def keypoints(self, obs: ObservedState, kpts2d, kpts_feats, kpts_valid, K, T, dist=None):
        """The keypoint stream: kpts2d [Nk, 2], kpts_feats, kpts_valid, K, T, dist as __call__'s against
        one view's `observed` state. Returns (kpts3d [Nk, 3], conf [Nk]) as __call__."""
        c = self.cfg
        kpts_valid = kpts_valid.astype(bool)
        if dist is not None:
            kpts2d = undistort_points(kpts2d, K, dist)
        rays = pixel_rays(K, kpts2d)
        kpts = self.pts2d_emb(rays[:, :2] * self.pts2d_scale[None, :])
        for lay in self.propa:
            kpts = lay(kpts, obs.opts3d, obs.obs_valid)
        kfeat = self.merge2d(jnp.concatenate([kpts, kpts_feats], axis=-1))
        for i, ofeat in enumerate(obs.ofeats):
            kfeat = self.infer[2 * i + 1](kfeat, ofeat, obs.obs_valid)   # keypoints cross

        if c.depth_prior:
            z0, prior = _nearest_depth_prior(rays, obs.obs_cam, obs.obs_valid, K, obs.min_z, obs.range_z,
                                             c.depth_prior)
            depth = z0 + self.out_coords(jnp.concatenate([kfeat, prior], axis=-1)) * obs.range_z
            extra = [prior]
        else:
            depth = self.out_coords(kfeat) * obs.range_z + obs.min_z
            extra = []
        kpts3d = cam_to_world(T, rays * depth[:, None])
        conf_in = jnp.concatenate([kfeat, (jax.lax.stop_gradient(depth) / obs.range_z)[:, None]] + extra, axis=-1)
        logit = self.out_conf(conf_in)
        if c.conf_prior:
            logit = logit + self.conf_prior_term(prior[:, 1:] * jnp.array([[_TRUST_SCALE, 1.0]]))[:, 0]
        conf = jax.nn.sigmoid(logit)

        kpts3d = jnp.where(kpts_valid[:, None], kpts3d, 0.0)
        conf = jnp.where(kpts_valid & obs.any_obs, conf, 0.0)
        return kpts3d, conf

    def __call__(self, obs_pts3d, obs_feats, obs_valid, kpts2d, kpts_feats, kpts_valid, K, T, dist=None):
        obs = self.observed(obs_pts3d, obs_feats, obs_valid, T)
        return self.keypoints(obs, kpts2d, kpts_feats, kpts_valid, K, T, dist)


def _nearest_depth_prior(rays, obs_cam, obs_valid, K, min_z, range_z, k: int):
    """Depth of the nearest observed point in the image, and what says how far to trust it.

    rays: [Nk, 3] keypoint rays (z = 1); obs_cam: [No, 3] observed points, camera frame;
    obs_valid: [No]; K: [3, 3]; min_z, range_z: the view's depth normalisation; k: neighbours.
    Returns z0 [Nk] (the nearest valid point's depth; min_z where none) and prior [Nk, 3]:
    (z0 - min_z) / range_z, log1p(its distance in px) / 8, the depth range of the k nearest
    over range_z (all 0 where no observed point is valid).
    """
    k = min(k, obs_cam.shape[0])
    z = obs_cam[:, 2]
    ok = obs_valid & (z > 0)
    xy = obs_cam[:, :2] / jnp.where(ok, z, 1.0)[:, None]
    focal = jnp.sqrt(jnp.abs(K[0, 0] * K[1, 1]))
    d2 = jnp.sum((rays[:, None, :2] - xy[None]) ** 2, axis=-1) * focal ** 2          # [Nk, No] px^2
    # the barrier keeps XLA:CPU's TopK kernel: without it the slices of top_k's sort fold into
    # their users and the whole [Nk, No] sort runs (4096 x 1024: ~1 s against ~0.1 s)
    neg, idx = jax.lax.optimization_barrier(jax.lax.top_k(jnp.where(ok[None], -d2, -jnp.inf), k))
    hit = jnp.isfinite(neg)                                                           # [Nk, k]
    zk = z[idx]
    z0 = jnp.where(hit[:, 0], zk[:, 0], min_z)
    spread = (jnp.max(jnp.where(hit, zk, -jnp.inf), axis=1) - jnp.min(jnp.where(hit, zk, jnp.inf), axis=1))
    dist = jnp.sqrt(jnp.maximum(-jnp.where(hit[:, 0], neg[:, 0], 0.0), 0.0))
    prior = jnp.stack([(z0 - min_z) / range_z, jnp.log1p(dist) / 8.0,
                       jnp.where(hit[:, 0], spread, 0.0) / range_z], axis=-1)
    return z0, jax.lax.stop_gradient(prior)


def init_params(cfg: PINConfig, key=None) -> dict:
    """Random PIN params with PyTorch's default init, as upstream trains from (no compilation).

    Linear weights and biases ~ U(-1/sqrt(fan_in), 1/sqrt(fan_in)); LayerNorm scale 1, bias 0;
    gamma1/gamma2 1; pts2d_scale and depth_scale 10; with cfg.depth_prior the depth head's last
    layer is 0 (the prior's depth at initialisation), and the confidence's trust term is 0.
    key: a jax PRNG key (default PRNGKey(0)).
    Returns the nested params dict (float32 numpy arrays).
    """
    key = jax.random.PRNGKey(0) if key is None else key
    data = np.asarray(jax.random.key_data(key) if jnp.issubdtype(key.dtype, jax.dtypes.prng_key) else key)
    rng = np.random.default_rng(data.astype(np.uint32).ravel().tolist())
    fan_in: dict[tuple, int] = {}

    def leaf(path, x):
        names = tuple(getattr(k, "key", str(k)) for k in path)
        if names[-1] == "kernel":
            fan_in[names[:-1]] = x.shape[0]
        return names

    shapes = param_template(cfg)
    flat = jax.tree_util.tree_flatten_with_path(shapes)[0]
    paths = [leaf(p, x) for p, x in flat]
    out: dict = {}
    for names, (_, x) in zip(paths, flat):
        last, parent = names[-1], names[:-1]
        if last in ("pts2d_scale", "depth_scale"):
            v = np.full(x.shape, 10.0)
        elif last in ("gamma1", "gamma2") or (last == "scale"):
            v = np.ones(x.shape)
        elif last == "bias" and parent not in fan_in:      # LayerNorm bias
            v = np.zeros(x.shape)
        elif cfg.depth_prior and parent == ("out_coords", "mlp2", "fc2") or parent == ("conf_prior",):
            v = np.zeros(x.shape)
        else:                                              # Dense kernel or bias
            bound = 1.0 / np.sqrt(fan_in[parent])
            v = rng.uniform(-bound, bound, x.shape)
        node = out
        for n in names[:-1]:
            node = node.setdefault(n, {})
        node[last] = v.astype(np.float32)
    return out


def _example_args(cfg: PINConfig, no: int, nk: int):
    f32 = jnp.float32
    return (jnp.zeros((no, 3), f32).at[:, 2].set(1.0), jnp.zeros((no, cfg.dim_feat), f32), jnp.ones((no,), bool),
            jnp.zeros((nk, 2), f32), jnp.zeros((nk, cfg.dim_feat), f32), jnp.ones((nk,), bool),
            jnp.eye(3, dtype=f32), jnp.eye(4, dtype=f32))


def param_template(cfg: PINConfig) -> dict:
    """The params tree PIN(cfg) expects, as ShapeDtypeStructs (no compute)."""
    return jax.eval_shape(lambda: PIN(cfg).init(jax.random.PRNGKey(0), *_example_args(cfg, 4, 4)))["params"]


def _flatten_vector(x: np.ndarray) -> np.ndarray:
    return np.reshape(x, (-1,))


def _attention_keys(torch_name: str, flax_name: str) -> dict:
    m = {f"{torch_name}.q_layer.weight": ((flax_name, "q", "kernel"), linear_kernel),
         f"{torch_name}.kv_layer.weight": ((flax_name, "kv", "kernel"), linear_kernel),
         f"{torch_name}.gamma1": ((flax_name, "gamma1"), identity),
         f"{torch_name}.gamma2": ((flax_name, "gamma2"), identity)}
    m.update(_linear_keys(f"{torch_name}.proj", (flax_name, "proj")))
    for n in ("norm1", "norm2"):
        m.update(_norm_keys(f"{torch_name}.{n}", (flax_name, n)))
    m.update(_mlp_keys(f"{torch_name}.mlp", (flax_name, "mlp")))
    return m


def _linear_keys(torch_name: str, path: tuple) -> dict:
    return {f"{torch_name}.weight": (path + ("kernel",), linear_kernel),
            f"{torch_name}.bias": (path + ("bias",), identity)}


def _norm_keys(torch_name: str, path: tuple) -> dict:
    return {f"{torch_name}.weight": (path + ("scale",), identity),
            f"{torch_name}.bias": (path + ("bias",), identity)}


def _mlp_keys(torch_name: str, path: tuple) -> dict:
    return {**_linear_keys(f"{torch_name}.out.0", path + ("fc1",)),
            **_linear_keys(f"{torch_name}.out.2", path + ("fc2",))}


def key_map(cfg: PINConfig) -> KeyMap:
    """{upstream Pts3DInfer state_dict key: (flax param path, transform)} for PIN(cfg)."""
    m = {"pts2d_scale": (("pts2d_scale",), _flatten_vector),
         "depth_scale": (("depth_scale",), _flatten_vector),
         "pts3d_emb.weight": (("pts3d_emb", "kernel"), linear_kernel)}
    m.update(_mlp_keys("pts2d_emb", ("pts2d_emb",)))
    m.update(_mlp_keys("depth_emb", ("depth_emb",)))
    m.update(_attention_keys("depth_enc", "depth_enc"))
    for i in range(cfg.n_propa_layers):
        m.update(_attention_keys(f"propa_layers.{i}", f"propa_{i}"))
    m.update(_mlp_keys("merge2d_layers", ("merge2d",)))
    m.update(_mlp_keys("merge3d_layers", ("merge3d",)))
    for i in range(2 * cfg.n_infer_layers):
        m.update(_attention_keys(f"infer_layers.{i}", f"infer_{i}"))
    for head in ("out_coords", "out_conf"):
        m.update(_mlp_keys(f"{head}.0", (head, "mlp1")))
        m.update(_norm_keys(f"{head}.1", (head, "norm")))
        m.update(_mlp_keys(f"{head}.2", (head, "mlp2")))
    return m


_PREFIXES = ("model.pts3d_infer.", "pts3d_infer.", "")


def config_from_state_dict(sd: Mapping[str, np.ndarray], nhead: int = 4) -> PINConfig:
    """Infers PINConfig from tensor shapes (nhead is not visible in weights: upstream 4)."""
    try:
        dim_point = int(sd["pts3d_emb.weight"].shape[0])
        dim_model, merge_in = (int(s) for s in sd["merge2d_layers.out.0.weight"].shape)
    except KeyError as e:
        raise CheckpointError(f"PIN state_dict lacks {e.args[0]!r}, needed to infer its sizes") from e
    n_propa = len({k.split(".")[1] for k in sd if k.startswith("propa_layers.")})
    n_infer = len({k.split(".")[1] for k in sd if k.startswith("infer_layers.")})
    if n_infer % 2:
        raise CheckpointError(f"PIN state_dict has {n_infer} infer_layers; expected pairs (self, cross)")
    return PINConfig(dim_point=dim_point, dim_model=dim_model, nhead=nhead, n_propa_layers=n_propa,
                     n_infer_layers=n_infer // 2, dim_feat=merge_in - dim_point)


def params_from_checkpoint(obj: Any, cfg: PINConfig | None = None) -> tuple[dict, dict]:
    """PIN params from a loaded checkpoint (see `deviloc_jax.checkpoint.load_torch_checkpoint`).

    obj: a DeViLoc Lightning checkpoint (keys `model.pts3d_infer.*`), a state_dict with
      `pts3d_infer.*` keys, or a bare Pts3DInfer state_dict.
    cfg: expected config; None = inferred from the tensor shapes (nhead 4).
    Returns (params nested dict of float32 arrays, config dict of PINConfig).
    Raises CheckpointError ("no key starts with ...") when the file holds no PIN, or
    listing every missing / unexpected / wrongly shaped key.
    """
    sd_all = obj.get("state_dict", obj) if isinstance(obj, Mapping) else obj
    if not isinstance(sd_all, Mapping):
        raise CheckpointError(f"checkpoint holds a {type(sd_all).__name__}, not a state_dict mapping")
    prefix = next((p for p in _PREFIXES if f"{p}pts2d_scale" in sd_all or f"{p}merge2d_layers.out.0.weight"
                   in sd_all), None)
    if prefix is None:
        raise ModelNotInCheckpoint(f"no key starts with any of {list(_PREFIXES[:2])} (and no bare PIN keys); "
                                   f"first keys: {sorted(map(str, sd_all))[:8]}")
    sd = state_dict_from_checkpoint(obj, prefix)
    cfg = cfg or config_from_state_dict(sd)
    params = convert_state_dict(sd, key_map(cfg), param_template(cfg))
    return params, cfg.to_dict()


def pin_from_checkpoint(obj: Any) -> tuple[dict, PINConfig]:
    """`params_from_checkpoint` with the config as a PINConfig: (params, PINConfig)."""
    params, cfg = params_from_checkpoint(obj)
    return params, PINConfig.from_dict(cfg)
