"""`deviloc-jax convert CKPT OUT_DIR`: torch checkpoint -> orbax params + config JSON."""
from __future__ import annotations

import argparse

from deviloc_jax.checkpoint import load_torch_checkpoint, save_params

# model name -> "module:function"; the function takes a loaded checkpoint object
# and returns (params, config dict). Each model file owns its converter.
CONVERTERS = {
    "pin": "deviloc_jax.models.pin:params_from_checkpoint",
    "xfeat": "deviloc_jax.models.xfeat:params_from_checkpoint",
    "topicfm": "deviloc_jax.models.topicfm:params_from_checkpoint",
}


def _converter(name: str):
    import importlib

    module, fn = CONVERTERS[name].split(":")
    return getattr(importlib.import_module(module), fn)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("convert", help="convert a PyTorch checkpoint to Flax params (orbax + config.json)",
                       description="Convert a torch.save checkpoint (DeViLoc Lightning checkpoint, "
                                   "TopicFM checkpoint or plain state_dict) without importing torch. "
                                   "Writes OUT_DIR/<model>/{params,config.json} for each model found.")
    p.add_argument("ckpt", help="torch checkpoint file (.ckpt / .pt / .pth)")
    p.add_argument("out_dir", help="output directory")
    p.add_argument("--models", default=None,
                   help=f"comma-separated subset of {','.join(CONVERTERS)} (default: every model the file holds)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace model folders already in OUT_DIR (without it a non-empty OUT_DIR is refused)")
    p.set_defaults(func=run)


def run(args) -> int:
    from pathlib import Path

    from deviloc_jax.checkpoint import CheckpointError, ModelNotInCheckpoint
    from deviloc_jax.errors import UsageError

    names = args.models.split(",") if args.models else list(CONVERTERS)
    unknown = [n for n in names if n not in CONVERTERS]
    if unknown:
        raise UsageError(f"unknown models {unknown}; choose from {sorted(CONVERTERS)}")
    out_dir = Path(args.out_dir)
    if out_dir.exists() and (not out_dir.is_dir() or any(out_dir.iterdir())) and not args.overwrite:
        raise UsageError(f"{out_dir} exists and is not empty; pass --overwrite to replace the model folders "
                         "in it (other files are kept)")
    obj = load_torch_checkpoint(args.ckpt)
    converted = []
    for name in names:
        try:
            converted.append((name, *_converter(name)(obj)))
        except ModelNotInCheckpoint:
            if args.models:              # asked for explicitly: its absence is an error
                raise
        except CheckpointError as e:
            raise CheckpointError(f"{name}: {e}") from None
    if not converted:
        raise CheckpointError(f"{args.ckpt}: holds none of the models {names}")
    for name, params, config in converted:       # every model converted before anything is written
        save_params(out_dir / name, params, config)
        print(f"wrote {out_dir / name}")
    return 0
