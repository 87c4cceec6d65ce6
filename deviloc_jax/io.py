"""File helpers: image reading with errors that name the problem, atomic writes."""
from __future__ import annotations

import builtins
import collections
import importlib
import io
import os
import pickle
import tempfile
import zipfile
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from .errors import DevilocError


def default_cache_dir() -> Path:
    """Where converted weights, SIFT maps and match caches go: $DEVILOC_CACHE, else
    ~/.cache/deviloc_jax (never the read-only datasets folder)."""
    return Path(os.environ.get("DEVILOC_CACHE") or Path.home() / ".cache" / "deviloc_jax")


def default_datasets_dir() -> Path:
    """The small shared real datasets: $DEVILOC_DATASETS, else ../shared/datasets beside the checkout."""
    return Path(os.environ.get("DEVILOC_DATASETS") or Path(__file__).resolve().parents[2] / "shared" / "datasets")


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


class ImageReadError(DevilocError, OSError):
    """An image file is missing or cannot be decoded."""


def read_rgb(path) -> np.ndarray:
    """Reads an image file as [H, W, 3] uint8 RGB (grayscale is replicated to 3 channels).

    Raises ImageReadError for a missing, empty or undecodable file, and for a JPEG or PNG cut
    short (no end marker), which OpenCV would otherwise decode into a partly grey image."""
    return np.ascontiguousarray(_decode(path, colour=True)[:, :, ::-1])


def read_grey(path) -> np.ndarray:
    """Reads an image file as [H, W] uint8 grey, decoded as cv2.IMREAD_GRAYSCALE decodes it (what
    TopicFM's and DeViLoc's read_img_gray read: libpng and libjpeg convert colour to grey
    themselves, and differ from RGB2GRAY of the colour decode by a grey level in up to half the
    pixels). Raises ImageReadError as `read_rgb`."""
    return _decode(path, colour=False)


def image_dimensions(path) -> tuple[int, int]:
    """(width, height) of an image file; ImageReadError if it cannot be read."""
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ImageReadError(f"cannot read image {path}")
    return img.shape[1], img.shape[0]


def _decode(path, colour: bool) -> np.ndarray:
    import cv2

    path = Path(path)
    if not path.is_file():
        raise ImageReadError(f"image not found: {path}")
    data = path.read_bytes()
    if not data:
        raise ImageReadError(f"image {path} is an empty file")
    truncated = ((data[:2] == b"\xff\xd8" and b"\xff\xd9" not in data[-1024:])
                 or (data[:8] == b"\x89PNG\r\n\x1a\n" and b"IEND" not in data[-64:]))
    if truncated:
        raise ImageReadError(f"image {path} is truncated ({len(data)} bytes, no end-of-image marker): copy it again")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR if colour else cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise ImageReadError(f"cannot decode image {path} ({len(data)} bytes): not an image format OpenCV reads")
    return img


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
