"""PIN weights: the PIN trained for this project (shipped with the package) and PIN weights
from files (pretrained weights inside PyPI wheels: `deviloc_jax.wheels`).

    params, cfg = load_pin()                          # the shipped PIN for XFeat* features
    params, cfg = load_pin("converted/pin")           # a converted folder, or a DeViLoc .ckpt

`pin_xfeat/` (see its MODEL_CARD.md) is PIN (PINConfig preset "xfeat", dim_feat 64)
trained with `deviloc-jax train --config synthetic` on XFeat* features. It is stored in
the `save_params` format with float16 arrays (small); `load_pin` returns float32.
"""
from __future__ import annotations

import os
from pathlib import Path

import jax
import numpy as np

from deviloc_jax.checkpoint import CheckpointError, load_params, save_params

WEIGHTS_DIR = Path(__file__).resolve().parent

# matcher name -> shipped PIN directory
DEFAULT_PIN = {"xfeat": "pin_xfeat"}


def load_pin(weights: str | os.PathLike | None = None, matcher: str = "xfeat"):
    """PIN params and config from `weights`: a folder (`export_pin`'s, or the `pin/` folder
    `deviloc-jax convert` writes) or a DeViLoc / PIN torch checkpoint (.ckpt); None = the PIN
    shipped for `matcher`.

    Returns (params: nested dict of float32 np.ndarray, PINConfig).
    Raises CheckpointError when no weights exist for the matcher or the files are unreadable.
    """
    from deviloc_jax.checkpoint import load_torch_checkpoint
    from deviloc_jax.models.pin import PINConfig, pin_from_checkpoint

    if weights is None:
        if matcher not in DEFAULT_PIN:
            raise CheckpointError(f"no shipped PIN for matcher {matcher!r}; shipped: {sorted(DEFAULT_PIN)}")
        directory = WEIGHTS_DIR / DEFAULT_PIN[matcher]
    else:
        directory = Path(weights)
        if directory.is_file():
            return pin_from_checkpoint(load_torch_checkpoint(directory))
        if not directory.is_dir():
            raise CheckpointError(f"PIN weights not found: {directory}")
    params, config = load_params(directory)
    config = config.get("pin", config)  # export_pin nests it; convert writes it bare
    try:
        pin_config = PINConfig.from_dict(config)
    except (TypeError, KeyError, ValueError) as e:
        raise CheckpointError(f"{directory}/config.json is not a PIN config: {e}") from e
    return jax.tree_util.tree_map(lambda x: np.asarray(x, np.float32), params), pin_config


def export_pin(params, pin_config, directory: str | os.PathLike, meta: dict | None = None,
               dtype=np.float16) -> None:
    """Writes PIN params for shipping: `save_params` format, arrays cast to `dtype`.

    params: nested dict of arrays; pin_config: PINConfig; meta: extra JSON (training summary).
    An existing MODEL_CARD.md in `directory` is kept.
    """
    cast = jax.tree_util.tree_map(lambda x: np.asarray(x, dtype), params)
    card = Path(directory) / "MODEL_CARD.md"
    kept = card.read_bytes() if card.is_file() else None       # save_params replaces the folder
    save_params(directory, cast, {"pin": pin_config.to_dict(), "dtype": np.dtype(dtype).name, **(meta or {})})
    if kept is not None:
        card.write_bytes(kept)
