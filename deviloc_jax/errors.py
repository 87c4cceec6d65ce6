"""The package's own error types (checked value types for command-line flags: `cli_types`).

Every error this package raises for bad input or a step that cannot go on derives from
`DevilocError` (as well as from the builtin type it always was: MapError is still a
ValueError). `deviloc-jax` prints such an error as one line `deviloc-jax: error: ...` and
exits 1 (2 for `UsageError`); anything else is a bug and keeps its traceback.
"""
from __future__ import annotations


class DevilocError(Exception):
    """Bad input or an impossible step, explained in the message (no traceback needed)."""


class MapError(DevilocError, ValueError):
    """A map (or its inputs) is unusable: missing files, unknown names, bad cameras or poses."""


class UsageError(DevilocError):
    """Command-line arguments that do not fit together (found after parsing; exit status 2)."""
