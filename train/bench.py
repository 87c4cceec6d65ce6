"""Benchmarks of the PIN training step (synthetic-preset sizes, random inputs).

train_step_f32:  B=2 queries x V=2 views, 512 matches, 512 observed points, PIN "xfeat",
                 float32 matmuls (the default).
train_step_bf16: the same step with jax.default_matmul_precision("bfloat16") (the
                 mixed-precision option: bf16 matmul inputs, f32 accumulation and params).
"""
from __future__ import annotations

import dataclasses

from deviloc_jax.bench import Record, flops_of, time_call, train_batch


def _train_step(precision: str, runs: int) -> Record:
    from .config import load_config
    from .step import init_state, make_train_step, pin_config, put_batch

    cfg = dataclasses.replace(load_config("synthetic"), matmul_precision=precision)
    batch = put_batch(train_batch(cfg.batch_size, cfg.topk, cfg.n_matches, cfg.max_obs, pin_config(cfg).dim_feat), None)
    fn = make_train_step(cfg, 86)
    state = [init_state(cfg, 86)]
    flops = flops_of(fn, state[0], batch)

    def call():
        state[0], m = fn(state[0], batch)
        return m["loss"]

    return time_call(f"train_step_{'bf16' if precision == 'bfloat16' else 'f32'}", call, runs=runs, flops=flops,
                     note=f"PIN train step B={cfg.batch_size} V={cfg.topk} N={cfg.n_matches} No={cfg.max_obs}, "
                          f"matmul precision {precision}")


def train_step_f32(runs: int = 10) -> Record:
    return _train_step("highest", runs)


def train_step_bf16(runs: int = 10) -> Record:
    return _train_step("bfloat16", runs)
