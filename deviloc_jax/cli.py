"""The `deviloc-jax` command. Each subcommand lives in its own module, which
exposes `register(subparsers)`; modules are imported only for their command."""
from __future__ import annotations

import argparse
import importlib
import sys

# (command, module defining `register(subparsers)`), in the order `--help` lists them.
COMMANDS = [
    ("demo", "deviloc_jax.demo"),
    ("convert", "deviloc_jax.convert"),
    ("crosscheck", "deviloc_jax.crosscheck"),
    ("bench", "deviloc_jax.bench"),
    ("localize", "eval.cli_localize"),
    ("evaluate", "eval.cli_evaluate"),
    ("relpose", "eval.relpose"),
    ("train", "train.cli"),
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="deviloc-jax",
        description="DeViLoc in JAX: convert checkpoints, cross-check against PyTorch, "
                    "localize, evaluate, train, benchmark.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for _name, module in COMMANDS:
        importlib.import_module(module).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
