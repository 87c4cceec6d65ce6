"""Torch-free, restricted reading of `torch.save` archives and strict conversion.

A checkpoint is untrusted input. The unpickler here resolves only the globals a
tensor checkpoint needs (tensor/storage rebuild functions, OrderedDict, plain
containers); every other global becomes an inert `Placeholder` that records its
arguments and is never called. No code from the file can run.

    obj = load_torch_checkpoint("deviloc_weights.ckpt")   # tensors -> np.ndarray
    sd = state_dict_from_checkpoint(obj, prefix="model.pts3d_infer.")
    params = convert_state_dict(sd, key_map, template)     # strict, names every problem
"""
from __future__ import annotations

import collections
import functools
import io
import math
import os
import pickle
import zipfile
from dataclasses import dataclass
from typing import Any, Callable, Mapping, Sequence
from zlib import error as zlib_error

import numpy as np

from .errors import DevilocError


class CheckpointError(DevilocError, ValueError):
    """A checkpoint could not be read or does not fit the model."""


class ModelNotInCheckpoint(CheckpointError):
    """The checkpoint holds no tensors of the requested model (no key has its prefix)."""


_BF16 = "bfloat16"   # ml_dtypes' bfloat16, imported on first use (`_np_dtype`)
# torch's legacy storage classes and its dtypes (torch >= 2 pickles UntypedStorage with a dtype).
_STORAGE_DTYPES = {
    "DoubleStorage": np.float64, "FloatStorage": np.float32, "HalfStorage": np.float16,
    "BFloat16Storage": _BF16, "LongStorage": np.int64, "IntStorage": np.int32, "ShortStorage": np.int16,
    "CharStorage": np.int8, "ByteStorage": np.uint8, "BoolStorage": np.bool_,
}
_TORCH_DTYPES = {
    "float64": np.float64, "double": np.float64, "float32": np.float32, "float": np.float32,
    "float16": np.float16, "half": np.float16, "bfloat16": _BF16, "int64": np.int64,
    "long": np.int64, "int32": np.int32, "int": np.int32, "int16": np.int16, "int8": np.int8,
    "uint8": np.uint8, "bool": np.bool_,
}


def _np_dtype(t) -> np.dtype:
    """numpy dtype of a table entry; ml_dtypes (shipped with jax) only for bfloat16, so reading
    float32 checkpoints also works in a torch-only environment (`bench.torch_original`)."""
    if t == _BF16:
        import ml_dtypes

        return np.dtype(ml_dtypes.bfloat16)
    return np.dtype(t)


class Placeholder:
    """Stands in for an unknown global of a checkpoint (a class or a function).

    Calling or instantiating it (pickle REDUCE / NEWOBJ / BUILD / SETITEMS) only
    records what it was given, so `hyper_parameters` objects load while no code
    from the file runs. `module` and `name` say what the global was.
    """

    module = ""
    name = ""

    def __new__(cls, *args, **kwargs):
        obj = object.__new__(cls)
        obj.args, obj.kwargs, obj.state, obj.items = args, kwargs, None, []
        return obj

    def __init__(self, *args, **kwargs):
        pass

    def __setstate__(self, state):
        self.state = state

    def extend(self, items):
        self.items.extend(items)

    def __setitem__(self, key, value):
        self.items.append((key, value))

    def __repr__(self):
        return f"Placeholder({self.module}.{self.name})"


def _placeholder(module: str, name: str) -> type[Placeholder]:
    return type(name, (Placeholder,), {"module": module, "name": name})


@dataclass(frozen=True)
class _TorchDtype:
    """A torch storage class or dtype global, resolved to its numpy dtype."""
    dtype: np.dtype


def _ints(x, what: str) -> tuple[int, ...]:
    if not isinstance(x, (tuple, list)) or not all(isinstance(v, int) and not isinstance(v, bool) for v in x):
        raise CheckpointError(f"tensor {what} must be a tuple of ints, got {x!r}")
    return tuple(x)


def _rebuild_tensor(storage, offset, size, stride, *_unused, max_bytes: int):
    """A tensor as a numpy copy of its view into `storage`, every index checked first:
    non-negative offset and strides, the whole view inside the storage, and at most
    max_bytes (zero strides would otherwise blow a 1-element storage up)."""
    if not isinstance(storage, np.ndarray):
        raise CheckpointError(f"tensor refers to an unreadable storage ({storage!r})")
    size, stride = _ints(size, "size"), _ints(stride, "stride")
    if not isinstance(offset, int) or isinstance(offset, bool) or offset < 0:
        raise CheckpointError(f"tensor storage offset must be a non-negative int, got {offset!r}")
    if len(size) != len(stride):
        raise CheckpointError(f"tensor size {size} and stride {stride} differ in length")
    if any(s < 0 for s in size) or any(st < 0 for st in stride):
        raise CheckpointError(f"tensor of size {size} with stride {stride}: negative sizes or strides are refused")
    numel = math.prod(size)   # exact: an int64 product can wrap to 0 and pass the cap
    if numel * storage.dtype.itemsize > max_bytes:
        raise CheckpointError(f"tensor of size {size} ({numel * storage.dtype.itemsize} bytes) is larger than the "
                              f"archive ({max_bytes} bytes with slack): refused")
    if numel == 0:
        return np.zeros(size, storage.dtype)
    needed = offset + sum((s - 1) * st for s, st in zip(size, stride)) + 1
    if needed > storage.size:
        raise CheckpointError(f"tensor of size {size}, stride {stride} at offset {offset} runs past its storage "
                              f"of {storage.size} elements")
    itemsize = storage.dtype.itemsize
    view = np.lib.stride_tricks.as_strided(storage[offset:], shape=size, strides=tuple(st * itemsize for st in stride))
    return np.array(view)   # a copy: tensors sharing a storage do not alias


def _rebuild_parameter(data, *_unused):
    return data


def _rebuild_from_type(func, _type, args, _state):
    return func(*args)


_REBUILD_TENSOR = {("torch._utils", "_rebuild_tensor_v2"), ("torch._utils", "_rebuild_tensor")}
_SAFE_GLOBALS: dict[tuple[str, str], Any] = {
    ("torch._utils", "_rebuild_parameter"): _rebuild_parameter,
    ("torch._utils", "_rebuild_parameter_with_state"): _rebuild_parameter,
    ("torch._tensor", "_rebuild_from_type_v2"): _rebuild_from_type,
    ("collections", "OrderedDict"): collections.OrderedDict,
    ("builtins", "dict"): dict,
    ("builtins", "list"): list,
    ("builtins", "tuple"): tuple,
    ("builtins", "set"): set,
    ("builtins", "frozenset"): frozenset,
    ("builtins", "int"): int,
    ("builtins", "float"): float,
    ("builtins", "bool"): bool,
    ("builtins", "str"): str,
    ("builtins", "bytes"): bytes,
    ("builtins", "complex"): complex,
    ("builtins", "slice"): slice,
}


class _RestrictedUnpickler(pickle.Unpickler):
    def __init__(self, file, load_storage: Callable[[np.dtype, str, int], np.ndarray], max_tensor_bytes: int):
        super().__init__(file)
        self._load_storage = load_storage
        self._max_tensor_bytes = max_tensor_bytes

    def find_class(self, module, name):
        if (module, name) in _REBUILD_TENSOR:
            return functools.partial(_rebuild_tensor, max_bytes=self._max_tensor_bytes)
        if (module, name) in _SAFE_GLOBALS:
            return _SAFE_GLOBALS[(module, name)]
        if module == "torch":
            if name in _STORAGE_DTYPES:
                return _TorchDtype(_np_dtype(_STORAGE_DTYPES[name]))
            if name in _TORCH_DTYPES:
                return _TorchDtype(_np_dtype(_TORCH_DTYPES[name]))
            if name == "Size":
                return tuple
        return _placeholder(module, name)

    def persistent_load(self, pid):
        if not (isinstance(pid, tuple) and len(pid) >= 5 and pid[0] == "storage"):
            raise CheckpointError(f"unsupported persistent id in checkpoint: {pid!r}")
        storage_type, key, numel = pid[1], pid[2], pid[4]   # pid[3] is the device
        if not isinstance(storage_type, _TorchDtype):
            raise CheckpointError(f"unsupported storage type {storage_type!r} for storage {key}")
        return self._load_storage(storage_type.dtype, str(key), int(numel))


# torch.save stores its entries uncompressed, so no entry (and no tensor, which views one
# storage) is larger than the file; these caps allow that and refuse inflation bombs.
_SLACK_BYTES = 1 << 20


def load_torch_checkpoint(path: str | os.PathLike) -> Any:
    """Reads a `torch.save` zip archive without torch.

    Returns the saved object with every tensor as a numpy array (same dtype and
    shape). Raises CheckpointError naming what was found when the file is not a
    readable torch zip archive (legacy tar/pickle formats, truncated files included),
    or when an entry or a tensor would be larger than the archive itself (+1 MiB):
    torch.save writes uncompressed entries, so only a crafted file asks for more.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise CheckpointError(f"checkpoint not found: {path}")
    file_size = os.path.getsize(path)
    if not zipfile.is_zipfile(path):
        with open(path, "rb") as f:
            head = f.read(8)
        if head[:4] == b"PK\x03\x04":
            raise CheckpointError(f"{path} is a truncated or corrupt zip archive ({file_size} bytes; its central "
                                  "directory is missing): download or copy it again")
        if head[:2] == b"\x80\x02":
            raise CheckpointError(f"{path} is a legacy (pre-1.6) torch pickle, not a zip archive; re-save it "
                                  "with torch>=1.6 `torch.save`")
        raise CheckpointError(f"{path} is not a torch checkpoint (a torch.save zip archive); it starts with {head!r}")
    cap = file_size + _SLACK_BYTES
    try:
        zf = zipfile.ZipFile(path)
        infos = {i.filename: i for i in zf.infolist()}
    except (zipfile.BadZipFile, OSError) as e:
        raise CheckpointError(f"{path}: corrupt zip archive ({e})") from e
    names = list(infos)
    big = [n for n, i in infos.items() if i.file_size > cap]
    if big:
        raise CheckpointError(f"{path}: entry {big[0]} inflates to {infos[big[0]].file_size} bytes, more than the "
                              f"archive's own {file_size}: refused (torch.save does not compress)")
    pkl = [n for n in names if n.endswith("data.pkl") and n.count("/") == 1]
    if not pkl:
        raise CheckpointError(f"{path}: zip archive without <name>/data.pkl (entries: {names[:5]}...)")
    root = pkl[0].split("/")[0]

    def read(entry: str) -> bytes:
        try:
            return zf.read(entry)
        except (zipfile.BadZipFile, OSError, EOFError, zlib_error) as e:
            raise CheckpointError(f"{path}: entry {entry} is corrupt ({e})") from e

    byteorder = "little"
    if f"{root}/byteorder" in names:
        byteorder = read(f"{root}/byteorder").decode(errors="replace").strip()
        if byteorder not in ("little", "big"):
            raise CheckpointError(f"{path}: byteorder must be 'little' or 'big', got {byteorder!r}")
    cache: dict[str, np.ndarray] = {}

    def load_storage(dtype: np.dtype, key: str, numel: int) -> np.ndarray:
        if key not in cache:
            entry = f"{root}/data/{key}"
            if entry not in names:
                raise CheckpointError(f"{path}: storage {key} missing from archive")
            if numel < 0 or numel * dtype.itemsize > infos[entry].file_size:
                raise CheckpointError(f"{path}: storage {key} claims {numel} x {dtype} but its entry has "
                                      f"{infos[entry].file_size} bytes")
            raw = read(entry)
            arr = np.frombuffer(raw, dtype=dtype.newbyteorder("<" if byteorder == "little" else ">"), count=numel)
            cache[key] = arr.astype(dtype)
        return cache[key]

    try:
        return _RestrictedUnpickler(io.BytesIO(read(pkl[0])), load_storage, cap).load()
    except CheckpointError:
        raise
    except Exception as e:  # malformed pickle stream
        raise CheckpointError(f"{path}: cannot unpickle {pkl[0]} ({type(e).__name__}: {e})") from e


def state_dict_from_checkpoint(obj: Any, prefix: str | Sequence[str] = "") -> dict[str, np.ndarray]:
    """Picks the tensors of one sub-model out of a loaded checkpoint.

    obj: a loaded checkpoint; `obj["state_dict"]` is used when present (Lightning),
      else `obj` itself must be a mapping of names to arrays.
    prefix: one prefix or several tried in order (e.g. ("model.matcher.", "matcher.", ""));
      the first that matches any key is stripped, keys without it are dropped.
    Returns {name: array}.
    """
    sd = obj.get("state_dict", obj) if isinstance(obj, Mapping) else obj
    if not isinstance(sd, Mapping):
        raise CheckpointError(f"checkpoint holds a {type(sd).__name__}, not a state_dict mapping")
    arrays = {k: v for k, v in sd.items() if isinstance(k, str) and isinstance(v, np.ndarray)}
    if not arrays:
        raise CheckpointError("checkpoint has no tensors (keys: %s)" % list(sd)[:10])
    prefixes = [prefix] if isinstance(prefix, str) else list(prefix)
    for p in prefixes:
        if not p or any(k.startswith(p) for k in arrays):
            return {k[len(p):]: v for k, v in arrays.items() if k.startswith(p)}
    raise ModelNotInCheckpoint(f"no key starts with any of {prefixes}; first keys: {sorted(arrays)[:8]}")


# A key map says, for every torch key, where it goes in the Flax params and how
# it is transformed: {torch_key: (("module", "sub", "kernel"), transform)}.
KeyMap = Mapping[str, tuple[tuple[str, ...], Callable[[np.ndarray], np.ndarray]]]


def identity(x: np.ndarray) -> np.ndarray:
    return x


def linear_kernel(w: np.ndarray) -> np.ndarray:
    """torch Linear weight [out, in] -> flax Dense kernel [in, out]."""
    return w.T


def conv_kernel(w: np.ndarray) -> np.ndarray:
    """torch Conv2d weight [out, in, kh, kw] -> flax Conv kernel [kh, kw, in, out]."""
    return w.transpose(2, 3, 1, 0)


def _flatten(tree: Mapping, prefix=()) -> dict[tuple[str, ...], Any]:
    out = {}
    for k, v in tree.items():
        if isinstance(v, Mapping):
            out.update(_flatten(v, prefix + (k,)))
        else:
            out[prefix + (k,)] = v
    return out


def convert_state_dict(state_dict: Mapping[str, np.ndarray], key_map: KeyMap,
                       template: Mapping | None = None, dtype=np.float32) -> dict:
    """Strictly maps a torch state_dict onto a nested Flax params dict.

    state_dict: {torch_key: array}; `*.num_batches_tracked` entries are ignored.
    key_map: {torch_key: (flax_path, transform)} covering every expected key.
    template: the params the model expects (e.g. from `model.init`), used for
      shape checks and to find params no key fills; shapes or ShapeDtypeStructs work.
    Raises CheckpointError listing all missing keys, unexpected keys, shape mismatches and
    tensors with NaN or infinite values by name. Returns the nested params dict of `dtype` arrays.
    """
    sd = {k: v for k, v in state_dict.items() if not k.endswith("num_batches_tracked")}
    missing = sorted(k for k in key_map if k not in sd)
    unexpected = sorted(k for k in sd if k not in key_map)
    mismatched, params = [], {}
    nonfinite = sorted(k for k in key_map if k in sd and not np.isfinite(sd[k]).all())
    flat_template = _flatten(template) if template is not None else None
    for key, (path, transform) in key_map.items():
        if key not in sd:
            continue
        value = np.asarray(transform(np.asarray(sd[key])), dtype=dtype)
        if flat_template is not None:
            want = flat_template.get(tuple(path))
            if want is None:
                mismatched.append(f"{key}: maps to {'/'.join(path)}, which the model does not have")
                continue
            if tuple(want.shape) != value.shape:
                mismatched.append(f"{key}: checkpoint {tuple(np.shape(sd[key]))} -> {value.shape}, "
                                  f"model {'/'.join(path)} expects {tuple(want.shape)}")
                continue
        node = params
        for p in path[:-1]:
            node = node.setdefault(p, {})
        node[path[-1]] = value
    filled = {tuple(p) for p, _ in key_map.values()}
    unfilled = sorted("/".join(p) for p in flat_template or {} if p not in filled)
    if missing or unexpected or mismatched or unfilled or nonfinite:
        lines = []
        for title, items in (("missing keys", missing), ("unexpected keys", unexpected),
                             ("shape mismatches", mismatched), ("model params no key fills", unfilled),
                             ("tensors with NaN or infinite values", nonfinite)):
            if items:
                lines.append(f"{title} ({len(items)}):\n  " + "\n  ".join(items))
        raise CheckpointError("checkpoint does not fit the model:\n" + "\n".join(lines))
    return params


def save_params(directory: str | os.PathLike, params: Mapping, config: Mapping) -> None:
    """Writes converted params (orbax, under `params/`) and the model config (`config.json`).

    The write is atomic: everything goes to a temporary sibling that is renamed
    into place, so an interrupted save never leaves a half-written directory.
    """
    import json
    import shutil
    import tempfile

    import orbax.checkpoint as ocp

    directory = os.path.abspath(os.fspath(directory))
    parent = os.path.dirname(directory)
    os.makedirs(parent, exist_ok=True)
    tmp = tempfile.mkdtemp(prefix=".tmp-", dir=parent)
    try:
        with ocp.PyTreeCheckpointer() as ckptr:
            ckptr.save(os.path.join(tmp, "params"), dict(params))
        with open(os.path.join(tmp, "config.json"), "w") as f:
            json.dump(dict(config), f, indent=1, sort_keys=True)
        if os.path.exists(directory):
            shutil.rmtree(directory)
        os.replace(tmp, directory)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def load_params(directory: str | os.PathLike) -> tuple[dict, dict]:
    """Reads what `save_params` wrote. Returns (params as numpy arrays, config dict)."""
    import json

    import orbax.checkpoint as ocp

    directory = os.path.abspath(os.fspath(directory))
    for need in ("params", "config.json"):
        if not os.path.exists(os.path.join(directory, need)):
            raise CheckpointError(f"{directory} is not a converted-params directory (no {need})")
    with ocp.PyTreeCheckpointer() as ckptr:
        params = ckptr.restore(os.path.join(directory, "params"))
    with open(os.path.join(directory, "config.json")) as f:
        config = json.load(f)
    return _to_numpy(params), config


def _to_numpy(tree):
    if isinstance(tree, Mapping):
        return {k: _to_numpy(v) for k, v in tree.items()}
    return np.asarray(tree)
