"""Reading .npy / .npz files without ever running code from them: plain arrays directly,
object arrays (pickles) only on request and through an unpickler that calls no function
from the file."""
from __future__ import annotations

import builtins
import collections
import importlib
import io
import os
import pickle
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from .errors import DevilocError


class UnsafeFileError(DevilocError, ValueError):
    """A data file holds something this package refuses to load, or cannot be read safely."""


_NUMPY_GLOBALS = {
    ("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"), ("numpy._core.multiarray", "scalar"),
    ("numpy", "ndarray"), ("numpy", "dtype"),
}
_BUILTINS = {"dict", "list", "tuple", "set", "frozenset", "int", "float", "bool", "str", "bytes", "complex"}


class Record:
    """An object of an unknown pickled class: its attributes, nothing else (never runs code)."""

    _class = ""

    def __new__(cls, *args, **kwargs):
        obj = object.__new__(cls)
        obj.__dict__["_args"] = args
        return obj

    def __setstate__(self, state):
        if isinstance(state, tuple) and len(state) == 2:   # (dict, slots)
            state = {**(state[0] or {}), **(state[1] or {})}
        if isinstance(state, dict):
            self.__dict__.update(state)

    def __setitem__(self, key, value):                       # dict subclasses (EasyDict, ...)
        self.__dict__[key] = value

    def __repr__(self):
        return f"Record({self._class})"


class _DataUnpickler(pickle.Unpickler):
    """Unpickles numpy arrays, plain containers and scalars; any other class becomes an inert
    `Record` of its attributes, and no function from the file is ever called."""

    def find_class(self, module, name):
        if (module, name) in _NUMPY_GLOBALS:
            if module.startswith("numpy.core"):          # numpy 1.x pickles; same objects in numpy 2
                module = "numpy._core" + module[len("numpy.core"):] if hasattr(np, "_core") else module
            return getattr(importlib.import_module(module), name)
        if module == "builtins" and name in _BUILTINS:
            return getattr(builtins, name)
        if module == "collections" and name == "OrderedDict":
            return collections.OrderedDict
        return type(name, (Record,), {"_class": f"{module}.{name}", "__module__": __name__})


def load_pickled_npy(source, name: str | None = None) -> Any:
    """An object .npy (what np.save writes for dicts and object arrays), from a path or a
    binary file, read with `_DataUnpickler`: no code from the file runs.

    Returns the stored object (`.item()` of a 0-d object array), or the array itself.
    """
    if isinstance(source, (str, os.PathLike)):
        path = Path(source)
        if not path.is_file():
            raise FileNotFoundError(f"missing file {path}")
        source, name = io.BytesIO(path.read_bytes()), str(path)
    f = source
    try:
        version = np.lib.format.read_magic(f)
        read_header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                       else np.lib.format.read_array_header_2_0)
        _, _, dtype = read_header(f)
    except ValueError as e:
        raise UnsafeFileError(f"{name} is not a .npy file: {e}") from e
    if not dtype.hasobject:
        f.seek(0)
        return np.lib.format.read_array(f, allow_pickle=False)
    try:
        arr = _DataUnpickler(f, encoding="latin1").load()
    except Exception as e:
        raise UnsafeFileError(f"could not unpickle {name}: {e}") from e
    if not isinstance(arr, np.ndarray):
        return arr
    return arr.item() if arr.shape == () else arr


def load_npz(path, objects: bool = False) -> dict[str, Any]:
    """Every array of an .npz (or .npy: key "") file, without ever running code from it.

    objects=False: a file with object arrays raises UnsafeFileError naming the file and key.
    objects=True: object arrays are unpickled by `_DataUnpickler` (numpy arrays, plain
      containers and scalars only; other classes load as inert `Record`s), for data files
      that store lists of strings or arrays as objects (MegaDepth scene_info).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"not found: {path}")
    if path.suffix == ".npy":
        return {"": load_pickled_npy(path) if objects else _read_array(path, path.read_bytes(), "")}
    try:
        with zipfile.ZipFile(path) as z:
            return {n[:-4] if n.endswith(".npy") else n: _read_array(path, z.read(n), n, objects)
                    for n in z.namelist()}
    except (zipfile.BadZipFile, OSError, EOFError) as e:
        raise UnsafeFileError(f"cannot read {path} as npz: {e}") from e


def _read_array(path: Path, raw: bytes, key: str, objects: bool = False):
    f = io.BytesIO(raw)
    try:
        version = np.lib.format.read_magic(f)
        header = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
        _, _, dtype = header(f)
        f.seek(0)
        if not dtype.hasobject:
            return np.lib.format.read_array(f, allow_pickle=False)
    except ValueError as e:
        raise UnsafeFileError(f"{path}: entry {key!r} is not a readable .npy array ({e})") from e
    if not objects:
        raise UnsafeFileError(f"{path}: array {key!r} holds pickled Python objects; refusing to unpickle them "
                              "(they can run code)")
    return load_pickled_npy(io.BytesIO(raw), f"{path}:{key}")
