"""The jitted PIN training step: vmap(PIN) over views -> CPA -> DevilocLoss, AdamW.

    state = init_state(cfg, pin_cfg, steps_per_epoch, key)
    step = make_train_step(cfg, pin_cfg, steps_per_epoch, mesh)     # jit, state donated
    state, metrics = step(state, batch)

A batch is the cached feature arrays (train/features.py) with a leading [B] axis and
exactly topk views: kq [B, V, N, 2] ... q_depth [B, Hd, Wd]. With a mesh, the batch
is sharded over its "data" axis and params/optimizer state are replicated; XLA turns
the batch mean into a cross-device reduction, so the step is the single-device step.

Optimiser as upstream: AdamW (lr 1e-3, weight decay 1e-3, torch defaults betas/eps),
lr x lr_gamma at each epoch milestone, gradients clipped to global norm grad_clip.
"""
from __future__ import annotations

import dataclasses
import functools
from functools import partial
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from deviloc_jax.loss import LABEL_PX, query_loss_terms
from deviloc_jax.lifting import infer_2d3d
from deviloc_jax.models.pin import CONFIGS as PIN_CONFIGS, PINConfig, init_params

from .config import TrainConfig

CONF_PARAMS = ("out_conf", "conf_prior")   # the PIN modules train_params="conf" trains
BATCH_KEYS = ("kq", "kr", "kr_feats", "valid", "obs_pts2d", "obs_pts3d", "obs_feats", "obs_valid", "K", "T",
              "q_K", "q_T", "q_depth")


class TrainState(NamedTuple):
    """params: PIN params; opt_state: optax state; step: [] int32; rng: [2] uint32 key data."""

    params: Any
    opt_state: Any
    step: Any
    rng: Any


def pin_config(cfg: TrainConfig) -> PINConfig:
    """The PINConfig of a run: the named preset with cfg.pin_overrides applied."""
    if cfg.pin not in PIN_CONFIGS:
        raise ValueError(f"unknown PIN preset {cfg.pin!r}; known: {sorted(PIN_CONFIGS)}")
    return dataclasses.replace(PIN_CONFIGS[cfg.pin], **dict(cfg.pin_overrides))


def lr_schedule(cfg: TrainConfig, steps_per_epoch: int) -> optax.Schedule:
    """lr x lr_gamma from the first step of each milestone epoch (torch MultiStepLR per epoch)."""
    return optax.piecewise_constant_schedule(
        cfg.lr, {int(m) * steps_per_epoch: cfg.lr_gamma for m in cfg.lr_milestones})


def make_optimizer(cfg: TrainConfig, steps_per_epoch: int) -> optax.GradientTransformation:
    """Clip to global norm, then AdamW with the epoch-milestone step decay; with
    train_params "conf" every parameter outside CONF_PARAMS (the confidence head and its trust
    term) gets a zero update."""
    tx = optax.chain(optax.clip_by_global_norm(cfg.grad_clip),
                     optax.adamw(lr_schedule(cfg, steps_per_epoch), b1=0.9, b2=0.999, eps=1e-8,
                                 weight_decay=cfg.weight_decay))
    if cfg.train_params == "all":
        return tx

    def labels(params):
        return {k: jax.tree_util.tree_map(lambda _: "train" if k in CONF_PARAMS else "frozen", v)
                for k, v in params.items()}
    return optax.multi_transform({"train": tx, "frozen": optax.set_to_zero()}, labels)


def init_state(cfg: TrainConfig, steps_per_epoch: int, key=None) -> TrainState:
    """Fresh params (key = PRNGKey(cfg.seed) by default), optimizer state, step 0."""
    key = jax.random.PRNGKey(cfg.seed) if key is None else key
    k_init, k_run = jax.random.split(key)
    params = jax.tree_util.tree_map(jnp.asarray, init_params(pin_config(cfg), k_init))  # device arrays:
    # the same input signature as the step's outputs, so the step compiles once
    opt_state = make_optimizer(cfg, steps_per_epoch).init(params)
    return TrainState(params, opt_state, jnp.zeros((), jnp.int32), jax.random.key_data(k_run))


def query_terms(params, pin_cfg: PINConfig, b: dict, qt_size: float, label_px: float = LABEL_PX):
    """Loss terms of one query (no batch axis): CPA over all V*N matches, training mode;
    label_px: the confidence label radius (loss.query_loss_terms).

    Returns (point [], bce [], n_supervised [], n_cells []).
    """
    V, N = b["kq"].shape[:2]
    out = infer_2d3d(params, pin_cfg, b["kq"], b["kr"], b["kr_feats"].astype(jnp.float32), b["valid"],
                     b["obs_pts2d"], b["obs_pts3d"], b["obs_feats"].astype(jnp.float32), b["obs_valid"],
                     b["K"], b["T"], qt_size=qt_size, conf_thr=None, max_cells=V * N,
                     view_batching="vmap")   # lax.map measured slower under grad, CPU included (docs/benchmarks.md)
    m = out.merged
    point, bce, n = query_loss_terms(m.pts2d, m.pts3d, m.conf, m.valid, b["q_depth"].astype(jnp.float32),
                                     b["q_K"], b["q_T"], label_px)
    return point, bce, n, m.n_cells


def batch_loss(params, batch: dict, pin_cfg: PINConfig, qt_size: float, weight_loss: float = 1.0,
               label_px: float = LABEL_PX):
    """Upstream DevilocLoss of a batch: weight * mean_b(point + 0.5 * bce). Returns (loss, aux)."""
    point, bce, n, cells = jax.vmap(lambda b: query_terms(params, pin_cfg, b, qt_size, label_px))(batch)
    loss = weight_loss * jnp.mean(point + 0.5 * bce)
    return loss, {"point": jnp.mean(point), "bce": jnp.mean(bce), "n_supervised": jnp.mean(n.astype(jnp.float32)),
                  "n_cells": jnp.mean(cells.astype(jnp.float32))}


def drop_observed(batch: dict, key, rate: float, rate_max: float = 0.0) -> dict:
    """Augmentation: drops each observed point with probability `rate` (mask only); with
    rate_max > rate, each view's probability is drawn uniformly from [rate, rate_max]."""
    if max(rate, rate_max) <= 0:
        return batch
    shape = batch["obs_valid"].shape                                   # [B, V, No]
    if rate_max > rate:                # (a fixed rate keeps the key stream of earlier runs)
        k_rate, key = jax.random.split(key)
        rate = jax.random.uniform(k_rate, shape[:-1] + (1,), minval=rate, maxval=rate_max)
    keep = jax.random.uniform(key, shape) >= rate
    return batch | {"obs_valid": batch["obs_valid"].astype(bool) & keep}


def _step(state: TrainState, batch: dict, *, cfg: TrainConfig, pin_cfg: PINConfig, steps_per_epoch: int):
    key, sub = jax.random.split(jax.random.wrap_key_data(state.rng))
    batch = drop_observed(batch, sub, cfg.obs_dropout, cfg.obs_dropout_max)

    def loss_fn(trained):
        params = state.params | trained
        return batch_loss(params, batch, pin_cfg, cfg.qt_size, label_px=cfg.conf_label_px)

    # differentiating only what is trained lets XLA drop the frozen trunk's backward pass
    trained = ({k: v for k, v in state.params.items() if k in CONF_PARAMS} if cfg.train_params == "conf"
               else state.params)
    with jax.default_matmul_precision(cfg.matmul_precision):
        (loss, aux), grads = jax.value_and_grad(loss_fn, has_aux=True)(trained)
    grads = jax.tree_util.tree_map(jnp.zeros_like, state.params) | grads
    tx = make_optimizer(cfg, steps_per_epoch)
    updates, opt_state = tx.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    lr = lr_schedule(cfg, steps_per_epoch)(state.step)
    metrics = aux | {"loss": loss, "grad_norm": optax.tree.norm(grads), "lr": lr}
    return TrainState(params, opt_state, state.step + 1, jax.random.key_data(key)), metrics


def data_mesh(devices=None) -> Mesh:
    """A 1-D mesh over `devices` (default: all) with axis name "data"."""
    devices = jax.devices() if devices is None else devices
    return Mesh(np.asarray(devices), ("data",))


_STEP_FIELDS = ("pin", "pin_overrides", "lr", "weight_decay", "lr_milestones", "lr_gamma", "grad_clip", "qt_size",
                "matmul_precision", "obs_dropout", "obs_dropout_max", "conf_label_px", "train_params")


def make_train_step(cfg: TrainConfig, steps_per_epoch: int, mesh: Mesh | None = None):
    """The jitted step (state donated). With a mesh: batch sharded on "data", state replicated.

    The global batch size must be a multiple of the mesh size. Cached on the fields the
    step depends on, so runs differing only in bookkeeping (max_steps, logging, ...) share
    one compiled step per process.
    """
    if mesh is not None and cfg.batch_size % mesh.size:
        raise ValueError(f"batch_size {cfg.batch_size} is not a multiple of the {mesh.size} devices")
    key = TrainConfig.from_dict({k: getattr(cfg, k) for k in _STEP_FIELDS})
    return _jitted_step(key, steps_per_epoch, mesh)


@functools.lru_cache(maxsize=16)
def _jitted_step(cfg: TrainConfig, steps_per_epoch: int, mesh: Mesh | None):
    fn = partial(_step, cfg=cfg, pin_cfg=pin_config(cfg), steps_per_epoch=steps_per_epoch)
    if mesh is None:
        return jax.jit(fn, donate_argnums=0)
    rep, shard = NamedSharding(mesh, P()), NamedSharding(mesh, P("data"))
    return jax.jit(fn, donate_argnums=0, in_shardings=(rep, shard), out_shardings=(rep, rep))


def put_batch(batch: dict, mesh: Mesh | None) -> dict:
    """Host arrays -> device arrays (sharded over "data" with a mesh)."""
    if mesh is None:
        return {k: jnp.asarray(v) for k, v in batch.items()}
    shard = NamedSharding(mesh, P("data"))
    # every process holds the whole global batch: each device takes its slice (multi-host safe)
    return {k: jax.make_array_from_callback(np.shape(v), shard, lambda idx, v=v: np.asarray(v)[idx])
            for k, v in batch.items()}


def replicate(tree, mesh: Mesh | None):
    """Places a pytree replicated on the mesh (no-op without one)."""
    if mesh is None:
        return tree
    return jax.device_put(tree, NamedSharding(mesh, P()))
