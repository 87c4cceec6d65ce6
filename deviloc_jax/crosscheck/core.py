"""Checkers for the DeViLoc core: PIN (pin_forward.npz), CPA (cpa_merge.npz), loss (loss.npz).

Tolerances are relative to each tensor's scale (`compare_scaled`): 5x the float32 original's
largest error against float64 over 20 seeded inputs and weight perturbations on two CPUs
(`crosscheck --live --seeds 20`, docs/crosscheck.md: the port stays within 4x it, the fixture
is off by up to 1x). CPA is averaging only and was not in that study: default tolerances.
"""
from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from deviloc_jax.crosscheck.compare import Check, compare, compare_exact, compare_scaled
from deviloc_jax.xla_options import jit as xla_jit


# x max |reference|; the original's largest float32 error against float64 was 1.04e-6 (kpts3d),
# 4.2e-7 (conf), 1.2e-7 (loss), 1.9e-7 (d loss / d conf) on the seeds; d loss / d pts3d 3.2e-6
# there but 3.6e-5 on loss.npz's own inputs (a float64 rerun of the original on them)
REL_TOL = {"kpts3d": 5.5e-6, "conf": 2.1e-6, "loss": 6e-7, "grad_pts3d": 1.8e-4, "grad_conf": 9.4e-7}


@lru_cache(maxsize=4)
def _pin_from_checkpoint(path: str):
    from deviloc_jax.checkpoint import load_torch_checkpoint, state_dict_from_checkpoint
    from deviloc_jax.models.pin import pin_from_checkpoint

    obj = load_torch_checkpoint(path)
    params, cfg = pin_from_checkpoint(obj)
    sd = state_dict_from_checkpoint(obj, "model.pts3d_infer.")
    n_torch = sum(v.size for k, v in sd.items() if not k.endswith("num_batches_tracked"))
    return params, cfg, n_torch


def _pad_rows(x, n, rng, fill=None):
    extra = rng.normal(size=(n,) + x.shape[1:]).astype(x.dtype) * 5 if fill is None else np.full(
        (n,) + x.shape[1:], fill, x.dtype)
    return np.concatenate([x, extra])


def check_pin(ref: Path) -> list[Check]:
    """PIN forward with the PIN weights of deviloc_random.ckpt, plain and padded."""
    from deviloc_jax.models.pin import PIN

    fx = "pin_forward.npz"
    d = np.load(ref / fx)
    params, cfg, n_torch = _pin_from_checkpoint(str(ref / "deviloc_random.ckpt"))
    n_jax = sum(int(np.size(x)) for x in jax.tree_util.tree_leaves(params))
    checks = [compare_exact(fx, "PIN params converted from deviloc_random.ckpt (count)", n_jax, n_torch)]
    fn = xla_jit(lambda p, *a: PIN(cfg).apply({"params": p}, *a), options="attention")
    no, nk = len(d["obs_pts3d"]), len(d["kpts2d"])
    want3d, wantc = d["kpts3d"], d["conf"][:, 0]
    kpts3d, conf = fn(params, d["obs_pts3d"], d["obs_feats"], np.ones(no, bool), d["kpts2d"],
                      d["kpts2d_feats"], np.ones(nk, bool), d["K"], d["T"])
    checks.append(compare_scaled(fx, "kpts3d", kpts3d, want3d, REL_TOL["kpts3d"]))
    checks.append(compare_scaled(fx, "conf", conf, wantc, REL_TOL["conf"]))
    # camera-frame depth of the prediction (what the depth head regresses)
    T = d["T"]
    depth = lambda p: np.asarray(p) @ T[:3, :3].T[:, 2] + T[2, 3]  # noqa: E731
    checks.append(compare_scaled(fx, "kpts depth (camera frame)", depth(kpts3d), depth(want3d), REL_TOL["kpts3d"]))

    # the same inputs with padding rows (far-away junk, marked invalid) must give the same values
    rng = np.random.default_rng(0)
    po, pk = 37, 51
    kp3d, kpc = fn(params, _pad_rows(d["obs_pts3d"], po, rng), _pad_rows(d["obs_feats"], po, rng),
                   np.arange(no + po) < no, _pad_rows(d["kpts2d"], pk, rng),
                   _pad_rows(d["kpts2d_feats"], pk, rng), np.arange(nk + pk) < nk, d["K"], d["T"])
    checks.append(compare_scaled(fx, f"kpts3d, padded (+{po} obs, +{pk} kpts)", np.asarray(kp3d)[:nk], want3d,
                                 REL_TOL["kpts3d"]))
    checks.append(compare_scaled(fx, f"conf, padded (+{po} obs, +{pk} kpts)", np.asarray(kpc)[:nk], wantc,
                                 REL_TOL["conf"]))
    return checks


def check_cpa(ref: Path) -> list[Check]:
    """CPA in eval (conf_thr) and train mode, qt 2 and 4: cell count and values (in order), padded input."""
    from deviloc_jax.cpa import cpa

    fx = "cpa_merge.npz"
    d = np.load(ref / fx)
    m = len(d["pts2d"])
    pad = 100  # padded input rows must not create cells
    pts2d = np.concatenate([d["pts2d"], np.zeros((pad, 2), np.float32)])
    pts3d = np.concatenate([d["pts3d"], np.ones((pad, 3), np.float32)])
    conf = np.concatenate([d["conf"][:, 0], np.ones(pad, np.float32)])
    valid = np.arange(m + pad) < m
    checks = []
    for mode in ("eval", "train"):
        for qt in (2, 4):
            key = f"{mode}_qt{qt}"
            thr = float(d["conf_thr"]) if mode == "eval" else None
            res = cpa(pts2d, pts3d, conf, valid, qt_size=float(qt), conf_thr=thr, max_cells=m)
            n_want = len(d[f"{key}_pts2d"])
            n = int(res.n_cells)
            checks.append(compare_exact(fx, f"{key} n_cells", n, n_want))
            checks.append(compare_exact(fx, f"{key} n_dropped", int(res.n_dropped), 0))
            checks.append(compare(fx, f"{key} pts2d", np.asarray(res.pts2d)[:n], d[f"{key}_pts2d"]))
            checks.append(compare(fx, f"{key} pts3d", np.asarray(res.pts3d)[:n], d[f"{key}_pts3d"]))
            checks.append(compare(fx, f"{key} conf", np.asarray(res.conf)[:n], d[f"{key}_conf"][:, 0]))
    return checks


def check_loss(ref: Path) -> list[Check]:
    """DevilocLoss value and its gradients w.r.t. pts3d and conf."""
    from deviloc_jax.loss import deviloc_loss

    fx = "loss.npz"
    d = np.load(ref / fx)
    b, n = d["pts2d"].shape[:2]
    fn = jax.jit(jax.value_and_grad(deviloc_loss, argnums=(1, 2)))
    loss, (g3d, gconf) = fn(jnp.asarray(d["pts2d"]), jnp.asarray(d["pts3d"]), jnp.asarray(d["conf"][..., 0]),
                            jnp.ones((b, n), bool), jnp.asarray(d["depth"][:, 0]), jnp.asarray(d["K"]),
                            jnp.asarray(d["T"]))
    return [compare_scaled(fx, "loss", loss, d["loss"], REL_TOL["loss"]),
            compare_scaled(fx, "grad_pts3d", g3d, d["grad_pts3d"], REL_TOL["grad_pts3d"]),
            compare_scaled(fx, "grad_conf", gconf, d["grad_conf"][..., 0], REL_TOL["grad_conf"])]
