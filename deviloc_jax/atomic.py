"""Atomic writes: readers never see a half-written file."""
from __future__ import annotations

import os
import tempfile
from contextlib import contextmanager
from pathlib import Path

import numpy as np


@contextmanager
def atomic_open(path, mode: str = "w"):
    """Opens a temporary sibling of `path` for writing; on success it replaces `path`, on an
    exception it is removed. Readers never see a half-written file. Creates parent folders."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, mode) as f:
            yield f
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def atomic_write_text(path, text: str) -> None:
    """Writes `text` to `path` atomically."""
    with atomic_open(path, "w") as f:
        f.write(text)


def atomic_write_bytes(path, data: bytes) -> None:
    """Writes `data` to `path` atomically."""
    with atomic_open(path, "wb") as f:
        f.write(data)


def atomic_savez(path, **arrays) -> None:
    """np.savez to `path` atomically (the name is kept as given)."""
    with atomic_open(path, "wb") as f:
        np.savez(f, **arrays)


def atomic_save_npy(path, array) -> None:
    """np.save to `path` atomically."""
    with atomic_open(path, "wb") as f:
        np.save(f, array)
