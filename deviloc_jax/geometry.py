"""Camera geometry and feature-map sampling, in JAX (single view; vmap for batches).

Conventions: K [3,3] maps camera coordinates to pixels; T [4,4] is
world-to-camera; pixel coordinates are (x, y) with integer values at pixel
centres of the array they index (torch `grid_sample(align_corners=True)`).
"""
from __future__ import annotations

import jax.numpy as jnp


def world_to_cam(T, pts3d):
    """T [4,4] world-to-camera, pts3d [N,3] world -> [N,3] camera frame."""
    return pts3d @ T[:3, :3].T + T[:3, 3][None, :]


def cam_to_world(T, pts3d_cam):
    """T [4,4] world-to-camera, pts3d_cam [N,3] -> [N,3] world frame."""
    R, t = T[:3, :3], T[:3, 3]
    return (pts3d_cam - t[None, :]) @ R


def project(K, T, pts3d, eps: float = 1e-6):
    """Projects world points. K [3,3], T [4,4], pts3d [N,3] -> (pts2d [N,2], depth [N], in_front [N])."""
    cam = world_to_cam(T, pts3d)
    depth = cam[:, 2]
    uv = (cam / (depth[:, None] + eps)) @ K.T
    return uv[:, :2], depth, depth > 0


def pixel_rays(K, pts2d):
    """Pixels [N, 2] -> camera-frame rays [N, 3] with z = 1 (K^-1 [x, y, 1]); times a depth
    they are the back-projected points."""
    return jnp.concatenate([pts2d, jnp.ones_like(pts2d[:, :1])], axis=-1) @ jnp.linalg.inv(K).T


def bilinear_sample(fmap, xy):
    """Bilinear sampling with zero padding, torch grid_sample(align_corners=True) semantics.

    fmap: [H, W, C] feature map; xy: [N, 2] positions in fmap pixels (x, y).
    Returns [N, C]. Neighbours outside the map contribute zero.
    """
    H, W = fmap.shape[0], fmap.shape[1]
    x, y = xy[:, 0], xy[:, 1]
    x0, y0 = jnp.floor(x), jnp.floor(y)
    out = jnp.zeros((xy.shape[0], fmap.shape[2]), fmap.dtype)
    for dx in (0, 1):
        for dy in (0, 1):
            xi, yi = x0 + dx, y0 + dy
            w = (1 - jnp.abs(x - xi)) * (1 - jnp.abs(y - yi))
            inside = (xi >= 0) & (xi <= W - 1) & (yi >= 0) & (yi <= H - 1)
            xc = jnp.clip(xi, 0, W - 1).astype(jnp.int32)
            yc = jnp.clip(yi, 0, H - 1).astype(jnp.int32)
            out = out + fmap[yc, xc] * jnp.where(inside, w, 0.0)[:, None]
    return out


def nearest_sample(fmap, xy):
    """Nearest-pixel sampling with zero padding, torch grid_sample(mode="nearest", align_corners=True).

    fmap: [H, W, C]; xy: [N, 2] in fmap pixels. Rounds half to even, as torch does. Returns [N, C].
    """
    H, W = fmap.shape[0], fmap.shape[1]
    xi, yi = jnp.round(xy[:, 0]), jnp.round(xy[:, 1])
    inside = (xi >= 0) & (xi <= W - 1) & (yi >= 0) & (yi <= H - 1)
    vals = fmap[jnp.clip(yi, 0, H - 1).astype(jnp.int32), jnp.clip(xi, 0, W - 1).astype(jnp.int32)]
    return jnp.where(inside[:, None], vals, 0.0)
