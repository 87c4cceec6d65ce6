"""The `deviloc-jax` command. Each subcommand lives in its own module, which exposes
`register(subparsers)` (argument definitions only: heavy imports wait for the command's
`run`). Errors derived from `errors.DevilocError` and missing files print one line
`deviloc-jax: error: ...` (exit 1; 2 for bad usage); anything else keeps its traceback."""
from __future__ import annotations

import argparse
import importlib
import sys

# (command, module defining `register(subparsers)`, or "module:function" naming another register
# function), in the order `--help` lists them. This module is the one place of the library that
# names the apps (eval/, train/): nothing else in deviloc_jax/ imports them (tests/test_imports.py).
COMMANDS = [
    ("demo", "deviloc_jax.eval.demo"),
    ("convert", "deviloc_jax.convert"),
    ("crosscheck", "deviloc_jax.crosscheck"),
    ("bench", "deviloc_jax.cli:register_bench"),
    ("gpu-check", "deviloc_jax.cli:register_gpu_check"),
    ("map", "deviloc_jax.cli_map"),
    ("convert-map", "deviloc_jax.cli_map:register_convert"),
    ("localize", "deviloc_jax.eval.cli_localize"),
    ("evaluate", "deviloc_jax.eval.cli_evaluate"),
    ("map-density", "deviloc_jax.eval.map_density"),
    ("hard-set", "deviloc_jax.eval.hard_set"),
    ("gt-check", "deviloc_jax.eval.gt_check"),
    ("relpose", "deviloc_jax.eval.relpose"),
    ("train", "deviloc_jax.train.cli"),
    ("fetch-data", "deviloc_jax.train.public_data"),
]

# the training app's benchmark records, which `bench` and `gpu-check` run besides the library's own
APP_BENCHES = {
    "train_step_f32": "deviloc_jax.train.bench:train_step_f32",
    "train_step_bf16": "deviloc_jax.train.bench:train_step_bf16",
}


def benches() -> dict[str, str]:
    """Every benchmark record, name -> "module:function": the apps', then the library's (`bench.BENCHES`)."""
    return APP_BENCHES | importlib.import_module("deviloc_jax.bench").BENCHES


# `bench` and `gpu-check` get the whole registry (loaded by name, as every command is: the
# crosscheck's eval path runs `main`, and an import statement here would close a circle)
def register_bench(sub: argparse._SubParsersAction) -> None:
    importlib.import_module("deviloc_jax.bench").register(sub, benches())


def register_gpu_check(sub: argparse._SubParsersAction) -> None:
    importlib.import_module("deviloc_jax.bench.gpu_check").register(sub, benches())


class DefaultsHelpFormatter(argparse.HelpFormatter):
    """`--help` that states each option's default once: "(default: X)" is appended where the
    help does not mention a default itself and there is one to state (not None, not a flag's
    False)."""

    def _get_help_string(self, action):
        text = action.help or ""
        if ("default" in text or action.default in (None, False, argparse.SUPPRESS) or action.nargs == 0
                or (not action.option_strings and action.nargs not in ("?", "*"))):
            return text
        return text + " (default: %(default)s)"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="deviloc-jax",
        description="DeViLoc in JAX: convert checkpoints, cross-check against PyTorch, "
                    "localize, evaluate, train, benchmark.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for _name, entry in COMMANDS:
        module, _, function = entry.partition(":")
        getattr(importlib.import_module(module), function or "register")(sub)
    for command in sub.choices.values():     # one formatter for every command's --help
        command.formatter_class = DefaultsHelpFormatter
    return parser


def main(argv: list[str] | None = None) -> int:
    from .errors import DevilocError, UsageError

    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except UsageError as e:
        print(f"deviloc-jax {args.command}: error: {e}", file=sys.stderr)
        return 2
    except (DevilocError, FileNotFoundError) as e:
        print(f"deviloc-jax: error: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
