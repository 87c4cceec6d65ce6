"""The training loop: caches -> jitted steps -> logs, validation, checkpoints, final export.

    summary = fit(load_config("synthetic"), Path("runs/pin_xfeat"), datasets_root, resume=False)

Workdir layout:
    config.json          the run's TrainConfig (a resume must use the same one)
    cache/               matcher outputs (train/features.py), reused across runs
    checkpoints/<step>/  orbax: state (params, optimizer, step, RNG) + iterator position
    metrics.jsonl        one JSON object per log / validation event (appended)
    pin_final/           the final params in save_params format (float32)

Multi-device: with more than one local device the batch is sharded over a 1-D "data"
mesh (train/step.py). Multi-host: call jax.distributed.initialize() before fit (see
docs/training.md); every host then runs this loop on the same files, jax.devices() spans
all hosts and each host feeds the global batch (put_batch shards it).
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import jax
import numpy as np

from deviloc_jax.checkpoint import save_params
from deviloc_jax.atomic import atomic_write_text

from .checkpoints import Checkpoints
from .config import TrainConfig
from .data import Batches
from .features import build_cache
from .step import data_mesh, init_state, make_train_step, pin_config, put_batch, replicate
from .validate import validate


class MetricsLog:
    """Appends JSON lines (flushed per event) to a file."""

    def __init__(self, path: Path):
        self.path = path

    def write(self, record: dict) -> None:
        with open(self.path, "a") as f:
            f.write(json.dumps(record) + "\n")


def _write_json_atomic(path: Path, obj) -> None:
    atomic_write_text(path, json.dumps(obj, indent=1, default=str))


def _host(tree):
    return jax.tree_util.tree_map(lambda x: np.asarray(jax.device_get(x)), tree)


def _init_from(fresh: dict, given: dict, source) -> dict:
    """`fresh` params with every parameter of `given` put in (same path and shape required); the
    ones `given` lacks (a module the run's PIN adds, e.g. conf_prior) keep their initialisation."""
    flat_fresh = dict(jax.tree_util.tree_flatten_with_path(fresh)[0])
    flat_given = dict(jax.tree_util.tree_flatten_with_path(given)[0])
    name = jax.tree_util.keystr
    bad = [f"{name(k)} {np.shape(v)}" for k, v in flat_given.items()
           if k not in flat_fresh or np.shape(flat_fresh[k]) != np.shape(v)]
    if bad:
        raise ValueError(f"--init {source}: parameters the run's PIN does not have (or of other shapes): {bad[:5]}")
    kept = sorted({name(k[:1]) for k in flat_fresh if k not in flat_given})
    if kept:
        print(f"--init {source}: {', '.join(kept)} not in it, initialised afresh")
    treedef = jax.tree_util.tree_structure(fresh)
    leaves = [jax.numpy.asarray(flat_given.get(k, v)) for k, v in flat_fresh.items()]
    return jax.tree_util.tree_unflatten(treedef, leaves)


def fit(cfg: TrainConfig, workdir: str | Path, datasets_root: Path | None, resume: bool = False,
        cache_root: Path | None = None, progress: bool = True, init: Path | None = None) -> dict:
    """Trains PIN as configured. Returns the last validation metrics with "step" and "wall_s".

    workdir: the run directory (see module docstring). resume: continue from its latest
    checkpoint (refused if the saved config differs). cache_root: where feature caches
    live (default workdir/cache). datasets_root: the shared small real datasets (or None).
    init: start a new run from these PIN params (a save_params directory, e.g. another
    run's pin_final) instead of a random init; optimizer state and step start fresh; modules
    the init lacks keep their initialisation (`_init_from`).
    """
    from tqdm import tqdm

    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    cfg_path = workdir / "config.json"
    ckpt = Checkpoints(workdir / "checkpoints", cfg.keep_checkpoints)
    if resume:
        if cfg_path.exists():
            saved = TrainConfig.from_dict(json.loads(cfg_path.read_text()))
            if not saved.same_run(cfg):
                diff = sorted(k for k, v in saved.to_dict().items() if k != "max_steps" and cfg.to_dict()[k] != v)
                raise ValueError(f"--resume: the config differs from {cfg_path} in {diff}")
    elif ckpt.latest_step() is not None:
        raise ValueError(f"{workdir} already has checkpoints (step {ckpt.latest_step()}): pass --resume "
                         "to continue or use another --workdir")
    _write_json_atomic(cfg_path, cfg.to_dict())

    t0 = time.time()
    cache_root = Path(cache_root) if cache_root is not None else workdir / "cache"
    train_files = build_cache(cfg, "train", cache_root, datasets_root, progress)
    val_files = build_cache(cfg, "val", cache_root, datasets_root, progress)
    batches = Batches(train_files, cfg.batch_size, cfg.topk, cfg.random_topk, cfg.seed)
    spe = batches.steps_per_epoch
    total = cfg.max_steps if cfg.max_steps is not None else cfg.epochs * spe

    state = init_state(cfg, spe)
    if init is not None and not (resume and ckpt.latest_step() is not None):
        from deviloc_jax.weights import load_pin

        params, _ = load_pin(init)
        state = state._replace(params=_init_from(state.params, params, init))
    if resume and ckpt.latest_step() is not None:
        state, meta, step, skipped = ckpt.restore_intact(state)
        for bad, reason in skipped:
            print(f"resume: checkpoint step {bad} is unreadable ({reason}); moved it to "
                  f"{ckpt.directory.name}_damaged/")
        if skipped:
            print(f"resume: continuing from step {step}")
        state = jax.tree_util.tree_map(jax.numpy.asarray, state)
        batches.position = (int(meta["epoch"]), int(meta["index"]))
    mesh = data_mesh() if jax.device_count() > 1 else None
    state = replicate(state, mesh)
    step_fn = make_train_step(cfg, spe, mesh)
    log = MetricsLog(workdir / "metrics.jsonl")
    step = int(state.step)
    val = {}
    bar = tqdm(total=total, initial=step, desc="train", disable=not progress)
    while step < total:
        batch = put_batch(next(batches), mesh)
        state, m = step_fn(state, batch)
        step += 1
        bar.update(1)
        if step % cfg.log_every == 0 or step == total:
            rec = {k: float(v) for k, v in _host(m).items()}
            bar.set_postfix(loss=f"{rec['loss']:.4f}")
            log.write({"event": "train", "step": step, "epoch": step / spe, "wall_s": time.time() - t0, **rec})
        if step % cfg.val_every == 0 or step == total:
            val = validate(_host(state.params), cfg, val_files)
            log.write({"event": "val", "step": step, "wall_s": time.time() - t0, **val})
            bar.write(f"step {step}: " + ", ".join(f"{k} {v:.4g}" for k, v in val.items()))
        if step % cfg.ckpt_every == 0 or step == total:
            epoch, index = batches.position
            ckpt.save(step, _host(state), {"epoch": epoch, "index": index, "config": cfg.to_dict()})
    bar.close()
    ckpt.close()
    params = _host(state.params)
    if not val:                                   # nothing left to train (a finished run resumed)
        val = validate(params, cfg, val_files)
    save_params(workdir / "pin_final", params, {"pin": pin_config(cfg).__dict__, "train": cfg.to_dict()})
    return {"step": step, "wall_s": time.time() - t0, **val}
