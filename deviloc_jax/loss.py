"""DeViLoc's training loss (upstream DevilocLoss) in JAX, on padded batches.

Per query b, with ground-truth camera points from the query depth map at the
matched query keypoints (nearest sampling, grid_sample(align_corners=True)):

    mask   = valid & depth > 0 & conf < 1 - 1e-3        (observed points, conf 1, are excluded)
    s      = std of the masked GT depths (population std, clamped at 1e-6)
    point  = [n > 50] * mean_masked |T pts3d / s - gt / s|_2
    bce    = mean_masked BCE(conf, |K T pts3d - kq| < label_px)   (upstream 8 px; projection not differentiated)
    loss   = weight_loss * mean_b (point + 0.5 * bce)

Differences from upstream only where upstream is undefined: a query with no
masked match contributes 0 to the BCE term (upstream: NaN).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from deviloc_jax.geometry import nearest_sample, pixel_rays, project, world_to_cam

LABEL_PX = 8.0   # upstream's confidence label radius
_MIN_PTS = 50
UNSUPERVISED_CONF = 1 - 1e-3   # matches this confident are observed points (conf 1): not supervised


def _bce(p, y):
    """torch binary_cross_entropy elementwise (logs clamped at -100)."""
    return -(y * jnp.maximum(jnp.log(p), -100.0) + (1 - y) * jnp.maximum(jnp.log1p(-p), -100.0))


def query_loss_terms(pts2d, pts3d, conf, valid, depth, K, T, label_px: float = LABEL_PX):
    """Loss terms of one query.

    pts2d: [N, 2] query keypoints in depth-map pixels; pts3d: [N, 3] world points;
    conf: [N] in [0, 1]; valid: [N] bool (False on padding); depth: [H, W] GT depth (0 = missing);
    K: [3, 3]; T: [4, 4] world-to-camera GT pose; label_px: a point whose projection lands
    within this many pixels of its keypoint has confidence label 1, else 0.
    Returns (point_term [], bce_term [], n_supervised [] int32).
    """
    d = nearest_sample(depth[:, :, None], pts2d)[:, 0]
    mask = valid.astype(bool) & (d > 0) & (jax.lax.stop_gradient(conf) < UNSUPERVISED_CONF)
    gt_cam = pixel_rays(K, pts2d) * d[:, None]
    m = mask.astype(jnp.float32)
    n = jnp.sum(m)
    z = gt_cam[:, 2]
    mean_z = jnp.sum(z * m) / (n + 1e-8)
    var_z = jnp.sum((z - mean_z) ** 2 * m) / (n + 1e-8)
    scale = jnp.sqrt(jnp.maximum(var_z, 1e-12))

    diff = world_to_cam(T, pts3d) / scale - gt_cam / scale
    sq = jnp.sum(diff * diff, axis=-1)
    err = jnp.sqrt(jnp.where(mask, sq, 1.0))  # masked-out rows never reach sqrt'(0)
    point = (n > _MIN_PTS).astype(jnp.float32) * jnp.sum(err * m) / (n + 1e-8)

    proj, _, _ = project(K, T, jax.lax.stop_gradient(pts3d))
    pix = jnp.sqrt(jnp.sum((pts2d - proj) ** 2, axis=-1))
    labels = (pix < label_px).astype(jnp.float32)
    bce = jnp.sum(jnp.where(mask, _bce(jnp.where(mask, conf, 0.5), labels), 0.0)) / jnp.maximum(n, 1.0)
    return point, bce, n.astype(jnp.int32)


def deviloc_loss(pts2d, pts3d, conf, valid, depth, K, T, weight_loss: float = 1.0, label_px: float = LABEL_PX):
    """DevilocLoss over a batch of B queries (differentiable in pts3d and conf).

    pts2d: [B, N, 2]; pts3d: [B, N, 3]; conf: [B, N]; valid: [B, N] bool;
    depth: [B, H, W]; K: [B, 3, 3]; T: [B, 4, 4]; weight_loss: upstream config weight_loss;
    label_px: the confidence label radius (query_loss_terms).
    Returns the scalar loss.
    """
    point, bce, _ = jax.vmap(lambda *a: query_loss_terms(*a, label_px=label_px))(pts2d, pts3d, conf, valid, depth, K, T)
    return weight_loss * jnp.mean(point + 0.5 * bce)
