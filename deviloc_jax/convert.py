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
    p.set_defaults(func=run)


def run(args) -> int:
    from deviloc_jax.checkpoint import CheckpointError

    obj = load_torch_checkpoint(args.ckpt)
    names = args.models.split(",") if args.models else list(CONVERTERS)
    done = []
    for name in names:
        if name not in CONVERTERS:
            raise SystemExit(f"unknown model {name!r}; choose from {sorted(CONVERTERS)}")
        try:
            params, config = _converter(name)(obj)
        except CheckpointError as e:
            if args.models:  # asked for explicitly: a failure is an error
                raise SystemExit(f"{name}: {e}")
            if "no key starts with" in str(e):
                continue  # the file does not hold this model
            raise SystemExit(f"{name}: {e}")
        out = f"{args.out_dir}/{name}"
        save_params(out, params, config)
        done.append(out)
        print(f"wrote {out}")
    if not done:
        raise SystemExit(f"{args.ckpt}: holds none of the models {names}")
    return 0
