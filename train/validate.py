"""Validation on held-out queries: loss, and pose AUC at 2/5/10 deg from PnP on CPA output.

As upstream (deviloc/utils/metrics.py): the pose error of a query is max(rotation
error, angle between estimated and true world-to-camera translation vectors), a failed
PnP counts as an infinite error, and AUC@t is the area under the recall-vs-error curve
up to t, divided by t. The camera-centre error (map units) is reported too.
"""
from __future__ import annotations

from pathlib import Path

import jax.numpy as jnp
import numpy as np

from deviloc_jax.cpa import valid_cells
from deviloc_jax.cameras import Camera
from deviloc_jax.loss import UNSUPERVISED_CONF
from deviloc_jax.metrics import rank_correlation
from deviloc_jax.pose_errors import angular_errors, pose_auc, pose_error, reprojection_errors
from deviloc_jax.lifting import infer_2d3d
from deviloc_jax.pnp import PnPError, PnPOptions, estimate_pose
from deviloc_jax.xla_options import jit as xla_jit

from .config import TrainConfig
from .data import load_sample, select_refs
from .step import batch_loss, pin_config

AUC_THRESHOLDS = (2, 5, 10)


@xla_jit(options="attention", static_argnames=("pin_cfg", "qt_size", "conf_thr"))
def _infer(params, b, *, pin_cfg, qt_size, conf_thr):
    V, N = b["kq"].shape[:2]
    return infer_2d3d(params, pin_cfg, b["kq"], b["kr"], b["kr_feats"].astype(jnp.float32), b["valid"],
                      b["obs_pts2d"], b["obs_pts3d"], b["obs_feats"].astype(jnp.float32), b["obs_valid"], b["K"],
                      b["T"], qt_size=qt_size, conf_thr=conf_thr, max_cells=V * N).merged


@xla_jit(options="attention", static_argnames=("pin_cfg", "qt_size", "label_px"))
def _loss(params, batch, *, pin_cfg, qt_size, label_px):
    return batch_loss(params, batch, pin_cfg, qt_size, label_px=label_px)[0]


def validate(params, cfg: TrainConfig, files: list[Path]) -> dict:
    """Loss and pose metrics over cached validation samples (first topk references each).

    Returns {"loss", "auc@2", "auc@5", "auc@10", "median_R_deg", "median_t_deg",
    "median_center_err", "pnp_failures", "n_queries", "n_matches", "conf_rank_corr"}; the last
    is Spearman's correlation of CPA's confidence with the reprojection error (px, true pose) of
    its inferred points (negative: the confidence ranks the errors).
    """
    pin_cfg = pin_config(cfg)
    options = PnPOptions(ransac=cfg.ransac)
    losses, errs, rot, trans, centre, n_matches, fails = [], [], [], [], [], [], 0
    inf_conf, inf_err = [], []
    for f in files:
        s = select_refs(load_sample(f), cfg.topk, None)
        b = {k: jnp.asarray(v) for k, v in s.items()}
        losses.append(float(_loss(params, {k: v[None] for k, v in b.items()}, pin_cfg=pin_cfg, qt_size=cfg.qt_size,
                                  label_px=cfg.conf_label_px)))
        p2, p3, conf = valid_cells(_infer(params, b, pin_cfg=pin_cfg, qt_size=cfg.qt_size, conf_thr=cfg.conf_thr))
        n_matches.append(len(p2))
        H, W = s["q_depth"].shape
        camera = Camera.from_K_center(s["q_K"].astype(np.float64), W, H)
        T_gt = s["q_T"].astype(np.float64)
        inferred = conf < UNSUPERVISED_CONF               # observed points carry confidence 1
        inf_conf.append(conf[inferred])
        inf_err.append(reprojection_errors(p2[inferred], p3[inferred], camera, T_gt))
        try:
            T = estimate_pose(p2, p3, camera, options).T
        except PnPError:
            fails += 1
            errs.append(np.inf), rot.append(np.inf), trans.append(np.inf), centre.append(np.inf)
            continue
        R_err, t_err = angular_errors(T[:3, :3], T[:3, 3], T_gt[:3, :3], T_gt[:3, 3], up_to_sign=True)
        errs.append(max(t_err, R_err)), rot.append(R_err), trans.append(t_err)
        centre.append(pose_error(T, T_gt)[0])
    return {"loss": float(np.mean(losses)), **pose_auc(errs, AUC_THRESHOLDS), "median_R_deg": float(np.median(rot)),
            "median_t_deg": float(np.median(trans)), "median_center_err": float(np.median(centre)),
            "pnp_failures": fails, "n_queries": len(files), "n_matches": float(np.mean(n_matches)),
            "conf_rank_corr": rank_correlation(np.concatenate(inf_conf), np.concatenate(inf_err))}
