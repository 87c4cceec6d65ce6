"""`deviloc-jax train`: train PIN on frozen-matcher features (see docs/training.md)."""
from __future__ import annotations

import argparse
import json
from pathlib import Path
from deviloc_jax.cli_types import nonnegative_int


def register(subparsers) -> None:
    from .config import CONFIGS

    p = subparsers.add_parser(
        "train", help="train PIN (matcher frozen) with checkpoints, validation and resume",
        description="Train DeViLoc's PIN on cached frozen-matcher features: vmap(PIN) over reference "
                    "views, CPA, DevilocLoss, AdamW with upstream step decay. Data parallel over all "
                    "local devices. Presets: " + ", ".join(sorted(CONFIGS)) + ".")
    p.add_argument("--config", required=True,
                   help="preset name or JSON file ({\"base\": preset, field: value, ...})")
    p.add_argument("--data", default=None, help="dataset root for source 'megadepth' (upstream layout)")
    p.add_argument("--matcher-weights", default=None,
                   help="TopicFM checkpoint for matcher 'topicfm' (topicfm_fast.ckpt or the DeViLoc .ckpt)")
    p.add_argument("--datasets", default=None,
                   help="the small shared real datasets (7-Scenes, MegaDepth pair) "
                        "(default $DEVILOC_DATASETS or ../shared/datasets; 'none' to skip)")
    p.add_argument("--workdir", default="runs/pin", help="run directory (checkpoints, metrics, cache)")
    p.add_argument("--cache", default=None, help="feature cache directory (default WORKDIR/cache)")
    p.add_argument("--resume", action="store_true", help="continue from the latest checkpoint in --workdir")
    p.add_argument("--max-steps", type=nonnegative_int, default=None, help="override the number of steps")
    p.add_argument("--init", default=None, metavar="DIR",
                   help="start from these PIN params (another run's pin_final or shipped weights)")
    p.add_argument("--export", default=None, metavar="DIR",
                   help="after training, write the final PIN as float16 shipping weights to DIR "
                        "(deviloc_jax.weights format, e.g. deviloc_jax/weights/pin_xfeat)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def _datasets_root(arg: str | None) -> Path | None:
    from deviloc_jax.paths import default_datasets_dir

    if arg == "none":
        return None

    root = Path(arg) if arg else default_datasets_dir()
    return root if root.is_dir() else None


def run(args: argparse.Namespace) -> int:
    from .config import load_config
    from .loop import fit

    cfg = load_config(args.config, data=args.data, max_steps=args.max_steps, matcher_weights=args.matcher_weights)
    summary = fit(cfg, Path(args.workdir), _datasets_root(args.datasets), resume=args.resume,
                  cache_root=Path(args.cache) if args.cache else None, progress=not args.no_progress,
                  init=Path(args.init) if args.init else None)
    if args.export:
        from deviloc_jax.checkpoint import load_params
        from deviloc_jax.weights import export_pin

        from .step import pin_config

        params, _ = load_params(Path(args.workdir) / "pin_final")
        export_pin(params, pin_config(cfg), args.export, {"train": cfg.to_dict(), "summary": summary})
        summary["exported"] = str(args.export)
    print(json.dumps(summary, indent=1))
    return 0
