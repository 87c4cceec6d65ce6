"""`deviloc-jax crosscheck --live UPSTREAM_DIR --ckpt FILE`: the original and the port side by side.

Where torch and the original DeViLoc code are importable, this runs the original PIN
(`deviloc.models.modules.Pts3DInfer`, weights from the user's checkpoint) and the original
DevilocLoss on seeded random inputs, and compares them with the port on the same inputs:
a check with the user's own weights, beyond the fixed fixtures.

UPSTREAM_DIR is a checkout of TruongKhang/DeViLoc; only `deviloc/models/modules.py`,
`deviloc/losses/loss.py` and `deviloc/utils/geometry.py` are imported (the package
`__init__` files, which need yacs and the TopicFM submodule, are not run). Optional imports that play no part
here are stood in for when absent: `timm.models.layers.DropPath` (identity at inference)
and `kornia.geometry.calibration.undistort_points` (only used with distortion, which these
inputs do not have; the stand-in raises if called).
"""
from __future__ import annotations

import sys
import types
from pathlib import Path

import numpy as np

from . import Check, compare


class LiveUnavailable(RuntimeError):
    """torch or the original code cannot be imported."""


def _stand_in_optional_modules() -> None:
    try:
        import timm.models.layers  # noqa: F401
    except ImportError:
        import torch.nn as nn

        class DropPath(nn.Identity):
            def __init__(self, *args, **kwargs):
                super().__init__()

        layers = types.ModuleType("timm.models.layers")
        layers.DropPath = DropPath
        for name, mod in (("timm", types.ModuleType("timm")), ("timm.models", types.ModuleType("timm.models")),
                          ("timm.models.layers", layers)):
            sys.modules.setdefault(name, mod)
    try:
        import kornia.geometry.calibration  # noqa: F401
    except ImportError:
        def undistort_points(*_args, **_kwargs):
            raise LiveUnavailable("kornia is not installed: live checks with distortion need it")

        calib = types.ModuleType("kornia.geometry.calibration")
        calib.undistort_points = undistort_points
        for name, mod in (("kornia", types.ModuleType("kornia")),
                          ("kornia.geometry", types.ModuleType("kornia.geometry")),
                          ("kornia.geometry.calibration", calib)):
            sys.modules.setdefault(name, mod)


def import_upstream(upstream_dir: str | Path):
    """Imports torch and the original modules. Returns (torch, Pts3DInfer, DevilocLoss)."""
    try:
        import torch
    except ImportError as e:
        raise LiveUnavailable("--live needs torch installed (pip install torch), to run the original code") from e
    upstream = Path(upstream_dir).resolve()
    if not (upstream / "deviloc" / "models" / "modules.py").is_file():
        raise LiveUnavailable(f"{upstream} is not a DeViLoc checkout (no deviloc/models/modules.py)")
    _stand_in_optional_modules()
    # The package __init__ files pull in the matcher (yacs, third_party TopicFM); the modules
    # compared here need none of it, so their packages are entered without running them.
    for pkg in ("deviloc", "deviloc.models", "deviloc.losses", "deviloc.utils"):
        if pkg not in sys.modules:
            mod = types.ModuleType(pkg)
            mod.__path__ = [str(upstream.joinpath(*pkg.split(".")))]
            sys.modules[pkg] = mod
    try:
        from deviloc.losses.loss import DevilocLoss
        from deviloc.models.modules import Pts3DInfer
    except ImportError as e:
        raise LiveUnavailable(f"cannot import the original code from {upstream}: {e}") from e
    return torch, Pts3DInfer, DevilocLoss


def random_view(rng: np.random.Generator, max_obs: int, n_kpts: int, dim_feat: int, hw=(480, 640)):
    """A random reference view: K, world-to-camera T, observed points in front of the camera,
    keypoints in the image, features. Returns a dict of float32 arrays."""
    H, W = hw
    f = rng.uniform(400, 700)
    K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1]], np.float32)
    angle = rng.normal(0, 0.2, 3)
    R = _rodrigues(angle)
    T = np.eye(4, dtype=np.float32)
    T[:3, :3], T[:3, 3] = R, rng.normal(0, 1, 3)
    uv = rng.uniform([0, 0], [W, H], (max_obs, 2))
    z = rng.uniform(2, 12, max_obs)
    cam = np.concatenate([uv, np.ones((max_obs, 1))], 1) @ np.linalg.inv(K).T * z[:, None]
    obs = (cam - T[:3, 3]) @ R
    return {"K": K, "T": T, "obs_pts3d": obs.astype(np.float32),
            "obs_feats": rng.standard_normal((max_obs, dim_feat)).astype(np.float32),
            "kpts2d": rng.uniform([0, 0], [W, H], (n_kpts, 2)).astype(np.float32),
            "kpts_feats": rng.standard_normal((n_kpts, dim_feat)).astype(np.float32)}


def _rodrigues(r: np.ndarray) -> np.ndarray:
    th = np.linalg.norm(r)
    k = r / th
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return (np.eye(3) + np.sin(th) * Kx + (1 - np.cos(th)) * Kx @ Kx).astype(np.float32)


def run_live(upstream_dir: str | Path, ckpt: str | Path, seed: int = 0, max_obs: int = 800,
             n_kpts: int = 1500) -> list[Check]:
    """PIN (user's checkpoint) and loss, original vs port, on seeded random inputs."""
    import jax.numpy as jnp

    from deviloc_jax.checkpoint import load_torch_checkpoint, state_dict_from_checkpoint
    from deviloc_jax.loss import deviloc_loss
    from deviloc_jax.models.pin import PIN, PINConfig, params_from_checkpoint

    torch, Pts3DInfer, DevilocLoss = import_upstream(upstream_dir)
    obj = load_torch_checkpoint(ckpt)
    params, cfg_dict = params_from_checkpoint(obj)
    cfg = PINConfig.from_dict(cfg_dict)
    sd = state_dict_from_checkpoint(obj, ("model.pts3d_infer.", "pts3d_infer.", ""))
    upstream_cfg = {"dim_point": cfg.dim_point, "dim_model": cfg.dim_model, "nhead": cfg.nhead,
                    "n_pts2d_layers": 1, "n_pts3d_layers": 1, "n_propa_layers": cfg.n_propa_layers,
                    "n_infer_layers": cfg.n_infer_layers}
    net = Pts3DInfer(upstream_cfg, cfg.dim_feat).eval()
    net.load_state_dict({k: torch.from_numpy(np.array(v)) for k, v in sd.items()})

    rng = np.random.default_rng(seed)
    v = random_view(rng, max_obs, n_kpts, cfg.dim_feat)
    t = lambda x: torch.from_numpy(x)[None]  # noqa: E731
    with torch.inference_mode():
        k3_ref, c_ref = net(t(v["obs_pts3d"]), t(v["obs_feats"]), t(v["kpts2d"]), t(v["kpts_feats"]),
                            (t(v["K"]), t(v["T"]), None))
    k3, c = PIN(cfg).apply({"params": params}, v["obs_pts3d"], v["obs_feats"], np.ones(max_obs, bool),
                           v["kpts2d"], v["kpts_feats"], np.ones(n_kpts, bool), v["K"], v["T"])
    checks = [compare("live", "pin kpts3d (user ckpt)", k3, k3_ref[0].numpy(), atol=1e-4, rtol=1e-4),
              compare("live", "pin conf (user ckpt)", c, c_ref[0, :, 0].numpy(), atol=1e-4, rtol=1e-4)]

    # loss on the PIN output, with a depth map rendered from the observed points' depth range
    B, H, W = 1, 120, 160
    depth = rng.uniform(2, 12, (B, 1, H, W)).astype(np.float32)
    depth[:, :, ::7] = 0
    Kq = np.array([[[100, 0, W / 2], [0, 100, H / 2], [0, 0, 1]]], np.float32)
    pts2d = rng.uniform([0, 0], [W - 1, H - 1], (B, n_kpts, 2)).astype(np.float32)
    pts3d = np.asarray(k3)[None]
    conf = np.clip(np.asarray(c), 1e-3, 1 - 2e-3)[None, :, None].astype(np.float32)
    conf[:, :20] = 1.0
    tp, tc = torch.tensor(pts3d, requires_grad=True), torch.tensor(conf, requires_grad=True)
    loss_ref = DevilocLoss({"weight_loss": 1.0})(
        ([torch.from_numpy(pts2d[0])], [tp[0]], [tc[0]]),
        {"query_depth": torch.from_numpy(depth), "query_K": torch.from_numpy(Kq),
         "query_T": torch.from_numpy(v["T"][None])})
    loss_ref.backward()
    import jax

    loss, (g3, gc) = jax.value_and_grad(deviloc_loss, argnums=(1, 2))(
        jnp.asarray(pts2d), jnp.asarray(pts3d), jnp.asarray(conf[..., 0]), jnp.ones((B, n_kpts), bool),
        jnp.asarray(depth[:, 0]), jnp.asarray(Kq), jnp.asarray(v["T"][None]))
    checks += [compare("live", "loss", loss, loss_ref.item(), atol=1e-5, rtol=1e-4),
               compare("live", "d loss / d pts3d", g3, tp.grad.numpy(), atol=1e-6, rtol=1e-3),
               compare("live", "d loss / d conf", gc, tc.grad.numpy()[..., 0], atol=1e-6, rtol=1e-3)]
    return checks
