"""Torch-free checkpoint reading: real layout, untrusted input, strict conversion."""
import json
import os
import pickle
import subprocess
import sys
import zipfile

import ml_dtypes
import numpy as np
import pytest

from deviloc_jax.checkpoint import (CheckpointError, Placeholder, convert_state_dict, identity,
                                    linear_kernel, load_params, load_torch_checkpoint, save_params,
                                    state_dict_from_checkpoint)


# ---------------------------------------------------------------- archives built by hand
def _int(x: int) -> bytes:
    import struct

    return b"J" + struct.pack("<i", x)


def _pk(x) -> bytes:
    """Protocol-2 opcodes building the Python value x (ints, floats, bools, str, tuples, None), or
    x itself when it is already opcodes (bytes)."""
    import struct

    if isinstance(x, bytes):
        return x
    if isinstance(x, bool):
        return b"\x88" if x else b"\x89"
    if isinstance(x, int):
        if -2 ** 31 <= x < 2 ** 31:
            return _int(x)
        n = (x.bit_length() + 8) // 8
        return b"\x8a" + bytes([n]) + x.to_bytes(n, "little", signed=True)      # LONG1
    if isinstance(x, float):
        return b"G" + struct.pack(">d", x)
    if isinstance(x, str):
        return b"X" + len(x).to_bytes(4, "little") + x.encode()
    if isinstance(x, tuple):
        return b"(" + b"".join(map(_pk, x)) + b"t"
    if x is None:
        return b"N"
    raise TypeError(x)


def _glob(mod, name) -> bytes:
    return b"c" + mod.encode() + b"\n" + name.encode() + b"\n"


def _call(mod, name, *args) -> bytes:
    return _glob(mod, name) + _pk(tuple(args)) + b"R"


def _storage(numel, storage=("torch", "FloatStorage"), key="0", tag="storage") -> bytes:
    """A persistent id as torch.save writes it: (tag, storage class or dtype, key, device, numel)."""
    return _pk((tag, _glob(*storage), key, "cpu", numel)) + b"Q"


def _tensor(storage_ops, offset, size, stride) -> bytes:
    return _call("torch._utils", "_rebuild_tensor_v2", storage_ops, offset, size, stride, False,
                 _call("collections", "OrderedDict"))


def _sd_pickle(**tensors) -> bytes:
    """{"state_dict": {name: value opcodes}} as a protocol-2 pickle."""
    items = b"".join(_pk(k) + v for k, v in tensors.items())
    return b"\x80\x02}(" + _pk("state_dict") + b"}(" + items + b"uu."


def _error(path) -> str:
    """The CheckpointError message of loading path, with the path itself written <path>."""
    with pytest.raises(CheckpointError) as e:
        load_torch_checkpoint(path)
    return str(e.value).replace(str(path), "<path>")


def _zip(path, entries: dict, compression=zipfile.ZIP_STORED):
    with zipfile.ZipFile(path, "w", compression=compression) as z:
        for name, data in entries.items():
            z.writestr(name, data)
    return path


def _write_archive(path, pickle_bytes, storages=None):
    """A torch.save-style archive: data.pkl, byteorder, version and the storages by key."""
    _zip(path, {"archive/data.pkl": pickle_bytes, "archive/byteorder": "little", "archive/version": "3\n",
                **{f"archive/data/{key}": raw for key, raw in (storages or {}).items()}})


def test_reference_checkpoint_matches_shape_listing(reference):
    obj = load_torch_checkpoint(reference / "deviloc_random.ckpt")
    shapes = json.loads((reference / "state_dict_shapes.json").read_text())
    sd = obj["state_dict"]
    assert obj["epoch"] == 0
    assert set(sd) == set(shapes)
    for k, v in sd.items():
        assert list(v.shape) == shapes[k]["shape"], k
        assert str(v.dtype) == shapes[k]["dtype"], k
    pin = state_dict_from_checkpoint(obj, "model.pts3d_infer.")
    matcher = state_dict_from_checkpoint(obj, ("model.matcher.", "matcher.", ""))
    assert len(pin) == 151 and len(matcher) == 191
    n_matcher = sum(v.size for k, v in matcher.items() if not k.endswith("num_batches_tracked"))
    assert abs(n_matcher / 1e6 - 11.6) < 0.1
    # values are real, perturbed floats: not all zeros and finite
    assert np.isfinite(pin["pts2d_scale"]).all() and np.abs(pin["pts2d_scale"]).sum() > 0


class _EvilNewObj(dict):
    """A dict subclass (like Lightning's AttributeDict) pickles via NEWOBJ + SETITEMS."""


class _Evil:
    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        import os
        return (os.system, (f"echo pwned > {self.marker}",))


def test_malicious_pickle_never_runs(tmp_path):
    marker = tmp_path / "pwned"
    payload = pickle.dumps({"state_dict": {}, "hyper_parameters": _Evil(marker)}, protocol=2)
    path = tmp_path / "evil.ckpt"
    _write_archive(path, payload)
    obj = load_torch_checkpoint(path)
    assert not marker.exists()
    hp = obj["hyper_parameters"]
    assert isinstance(hp, Placeholder) and hp.module in ("posix", "os") and hp.name == "system"
    assert hp.args == (f"echo pwned > {marker}",)


def test_dict_subclass_and_unknown_objects_load_inert(tmp_path):
    hp = _EvilNewObj(lr=0.001, name="x")
    path = tmp_path / "hp.ckpt"
    _write_archive(path, pickle.dumps({"state_dict": {}, "hyper_parameters": hp}, protocol=2))
    got = load_torch_checkpoint(path)["hyper_parameters"]
    assert isinstance(got, Placeholder) and got.name == "_EvilNewObj"
    assert sorted(got.items) == [("lr", 0.001), ("name", "x")]


def test_unknown_classes_become_inert_placeholders(tmp_path):
    # A Lightning-style checkpoint: two tensor views of one storage plus a yacs config object.
    storage = np.arange(6, dtype=np.float32)
    path = tmp_path / "lightning.ckpt"
    _write_archive(path, _manual_pickle(), {"0": storage.tobytes()})
    obj = load_torch_checkpoint(path)
    np.testing.assert_array_equal(obj["state_dict"]["w"], storage.reshape(2, 3))
    np.testing.assert_array_equal(obj["state_dict"]["wt"], storage.reshape(2, 3).T)
    cfg = obj["hyper_parameters"]
    assert isinstance(cfg, Placeholder) and (cfg.module, cfg.name) == ("yacs.config", "CfgNode")
    assert cfg.state == {"lr": 1e-3}


def _manual_pickle() -> bytes:
    """Protocol-2 opcodes for {"state_dict": {"w": T, "wt": T.t()}, "hyper_parameters": CfgNode(...)}."""
    w = _tensor(_storage(6), 0, (2, 3), (3, 1))
    wt = _tensor(_storage(6), 0, (3, 2), (1, 3))          # transposed view of the same storage
    cfg = _call("yacs.config", "CfgNode") + b"}(" + _pk("lr") + _pk(1e-3) + b"ub"
    return (b"\x80\x02}(" + _pk("state_dict") + b"}(" + _pk("w") + w + _pk("wt") + wt + b"u"
            + _pk("hyper_parameters") + cfg + b"u.")


def test_corrupt_and_legacy_files_are_named(tmp_path):
    bad = tmp_path / "bad.ckpt"
    bad.write_bytes(b"not a checkpoint at all")
    with pytest.raises(CheckpointError, match="not a torch checkpoint"):
        load_torch_checkpoint(bad)
    legacy = tmp_path / "legacy.pt"
    legacy.write_bytes(pickle.dumps({"a": 1}, protocol=2))
    with pytest.raises(CheckpointError, match="legacy"):
        load_torch_checkpoint(legacy)
    nopkl = tmp_path / "nopkl.ckpt"
    with zipfile.ZipFile(nopkl, "w") as z:
        z.writestr("foo/bar.txt", "x")
    with pytest.raises(CheckpointError, match="data.pkl"):
        load_torch_checkpoint(nopkl)
    with pytest.raises(CheckpointError, match="not found"):
        load_torch_checkpoint(tmp_path / "missing.ckpt")
    short = tmp_path / "short.ckpt"
    _write_archive(short, _manual_pickle(), {"0": b"\0" * 8})
    with pytest.raises(CheckpointError, match="storage 0 claims 6 x float32 but its entry has 8 bytes"):
        load_torch_checkpoint(short)
    # a download cut short: the zip's central directory is gone; the advice is not "re-save"
    whole = tmp_path / "whole.ckpt"
    _write_archive(whole, _manual_pickle(), {"0": np.arange(6, dtype=np.float32).tobytes()})
    cut = tmp_path / "cut.ckpt"
    cut.write_bytes(whole.read_bytes()[: whole.stat().st_size // 2])
    with pytest.raises(CheckpointError, match="truncated or corrupt zip") as e:
        load_torch_checkpoint(cut)
    assert "re-save" not in str(e.value)


# ---------------------------------------------------------------- crafted tensors
def _tensor_pickle(size, stride, offset=0, numel=6, storage="FloatStorage") -> bytes:
    """Protocol-2 opcodes for {"state_dict": {"w": T}} with T's rebuild arguments as given."""
    return _sd_pickle(w=_tensor(_storage(numel, ("torch", storage)), offset, size, stride))


def _load_w(tmp_path, pkl, raw, name="t.ckpt"):
    path = tmp_path / name
    _write_archive(path, pkl, {"0": raw})
    return load_torch_checkpoint(path)["state_dict"]["w"]


def test_storage_offset_and_views_are_honoured(tmp_path):
    raw = np.arange(10, dtype=np.float32).tobytes()
    w = _load_w(tmp_path, _tensor_pickle((2, 3), (3, 1), offset=4, numel=10), raw)
    np.testing.assert_array_equal(w, [[4, 5, 6], [7, 8, 9]])
    w = _load_w(tmp_path, _tensor_pickle((3, 2), (1, 3), offset=1, numel=10), raw)
    np.testing.assert_array_equal(w, [[1, 4], [2, 5], [3, 6]])
    w = _load_w(tmp_path, _tensor_pickle((2, 3), (0, 1), offset=7, numel=10), raw)      # an expanded view
    np.testing.assert_array_equal(w, [[7, 8, 9], [7, 8, 9]])
    assert _load_w(tmp_path, _tensor_pickle((0, 3), (3, 1), numel=10), raw).shape == (0, 3)


@pytest.mark.parametrize("size,stride,offset,match", [
    ((2, 3), (-128, -1), 0, "negative"),
    ((2, 3), (-100000, -1000), 0, "negative"),     # segfaulted before
    ((2, 3), (3, 1), -4, "offset must be a non-negative"),
    ((2, 3), (3, 1), 5, "runs past its storage"),  # the last element would be storage[5 + 5]
    ((2, 3), (3, 1), 10, "runs past its storage"),
    ((4, 3), (3, 1), 0, "runs past its storage"),
    ((-2, 3), (3, 1), 0, "negative"),
    ((100000, 100000), (0, 0), 0, "larger than the archive"),   # 1-element storage -> 37 GiB
    ((2, 3), (1,), 0, "differ in length"),
])
def test_crafted_tensor_views_are_refused(tmp_path, size, stride, offset, match):
    raw = np.arange(10, dtype=np.float32).tobytes()
    with pytest.raises(CheckpointError, match=match):
        _load_w(tmp_path, _tensor_pickle(size, stride, offset, numel=10), raw)


def test_big_endian_archives(tmp_path):
    vals = np.arange(6, dtype=np.float32) * 1.5 - 2
    path = tmp_path / "be.ckpt"
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("archive/data.pkl", _tensor_pickle((2, 3), (3, 1)))
        z.writestr("archive/byteorder", "big")
        z.writestr("archive/data/0", vals.astype(">f4").tobytes())
    w = load_torch_checkpoint(path)["state_dict"]["w"]
    np.testing.assert_array_equal(w, vals.reshape(2, 3))
    assert w.dtype == np.float32 and w.dtype.byteorder in ("=", "<", "|")
    with zipfile.ZipFile(tmp_path / "odd.ckpt", "w") as z:
        z.writestr("archive/data.pkl", _tensor_pickle((2, 3), (3, 1)))
        z.writestr("archive/byteorder", "middle")
        z.writestr("archive/data/0", vals.tobytes())
    with pytest.raises(CheckpointError, match="byteorder must be"):
        load_torch_checkpoint(tmp_path / "odd.ckpt")


def test_inflation_bombs_are_refused(tmp_path):
    path = tmp_path / "bomb.ckpt"
    n = 16 << 20                                     # 64 MiB of float32 zeros, deflated to ~64 KiB
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as z:
        z.writestr("archive/data.pkl", _tensor_pickle((n,), (1,), numel=n))
        z.writestr("archive/data/0", bytes(4 * n))
    assert path.stat().st_size < 1 << 20
    with pytest.raises(CheckpointError, match="inflates to 67108864 bytes"):
        load_torch_checkpoint(path)


def test_nan_weights_are_refused_by_name():
    key_map = {"a": (("a",), identity), "b": (("b",), identity)}
    with pytest.raises(CheckpointError, match=r"NaN or infinite values \(2\):\n  a\n  b"):
        convert_state_dict({"a": np.array([1.0, np.nan]), "b": np.array([np.inf])}, key_map)


def test_convert_state_dict_lists_every_problem():
    template = {"dense": {"kernel": np.zeros((3, 4)), "bias": np.zeros(4)}, "scale": np.zeros(2)}
    key_map = {"fc.weight": (("dense", "kernel"), linear_kernel), "fc.bias": (("dense", "bias"), identity),
               "scale": (("scale",), identity)}
    good = {"fc.weight": np.ones((4, 3)), "fc.bias": np.ones(4), "scale": np.ones(2),
            "bn.num_batches_tracked": np.array(3)}
    params = convert_state_dict(good, key_map, template)
    assert params["dense"]["kernel"].shape == (3, 4) and params["dense"]["kernel"].dtype == np.float32
    bad = {"fc.weight": np.ones((4, 5)), "extra.weight": np.ones(1)}
    with pytest.raises(CheckpointError) as e:
        convert_state_dict(bad, key_map, template)
    msg = str(e.value)
    for needle in ("missing keys (2)", "fc.bias", "scale", "unexpected keys (1)", "extra.weight",
                   "shape mismatches (1)", "fc.weight: checkpoint (4, 5)", "expects (3, 4)"):
        assert needle in msg, needle


def test_save_and_load_params_roundtrip_bit_identical(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    rng = np.random.default_rng(0)
    params = {"a": {"kernel": rng.standard_normal((5, 7)).astype(np.float32)},
              "b": rng.standard_normal(3).astype(np.float32)}
    save_params(tmp_path / "out", params, {"dim": 7, "name": "x"})
    got, cfg = load_params(tmp_path / "out")
    assert cfg == {"dim": 7, "name": "x"}
    assert got["a"]["kernel"].dtype == np.float32
    np.testing.assert_array_equal(got["a"]["kernel"], params["a"]["kernel"])
    np.testing.assert_array_equal(got["b"], params["b"])
    with pytest.raises(CheckpointError, match="not a converted-params directory"):
        load_params(tmp_path)


def test_one_element_tensors_and_the_byte_cap(tmp_path):
    raw = np.array([7.5, 1.0], np.float32).tobytes()
    np.testing.assert_array_equal(_load_w(tmp_path, _tensor_pickle((1,), (1,), numel=2), raw), [7.5])
    np.testing.assert_array_equal(_load_w(tmp_path, _tensor_pickle((1, 1), (1, 1), offset=1, numel=2), raw), [[1.0]])
    # a zero-stride view a little larger than the archive is refused; its element count alone is not
    n = 300_000                                   # 1.2 MB of float32 from an archive of ~1 kB (+1 MiB slack)
    with pytest.raises(CheckpointError, match="larger than the archive"):
        _load_w(tmp_path, _tensor_pickle((n,), (0,), numel=2), raw)
    assert n < (1 << 20) < 4 * n


# ---------------------------------------------------------------- exact errors, rare layouts
def test_file_level_errors_are_exact(tmp_path):
    bad = tmp_path / "a.ckpt"
    bad.write_bytes(b"not a checkpoint at all")
    assert _error(bad) == "<path> is not a torch checkpoint (a torch.save zip archive); it starts with b'not a ch'"
    old = tmp_path / "b.ckpt"
    old.write_bytes(b"\x80\x02\x8a\x0alegacy magic")
    assert _error(old) == ("<path> is a legacy (pre-1.6) torch pickle, not a zip archive; re-save it with "
                           "torch>=1.6 `torch.save`")
    whole = _zip(tmp_path / "w.ckpt", {"archive/data.pkl": _sd_pickle()})
    cut = tmp_path / "c.ckpt"
    cut.write_bytes(whole.read_bytes()[:40])
    assert _error(cut) == ("<path> is a truncated or corrupt zip archive (40 bytes; its central directory is "
                           "missing): download or copy it again")
    assert _error(tmp_path / "none.ckpt") == "checkpoint not found: <path>"
    # the end record is there, the central directory it points to is not
    raw = whole.read_bytes()
    broken = tmp_path / "d.ckpt"
    broken.write_bytes(raw.replace(b"PK\x01\x02", b"XX\x01\x02"))
    assert zipfile.is_zipfile(broken)
    assert _error(broken) == "<path>: corrupt zip archive (Bad magic number for central directory)"
    names = _zip(tmp_path / "e.ckpt", {f"x/{i}": b"" for i in range(6)})
    assert _error(names) == ("<path>: zip archive without <name>/data.pkl (entries: ['x/0', 'x/1', 'x/2', "
                             "'x/3', 'x/4']...)")


def test_entry_errors_are_exact(tmp_path):
    crc = _zip(tmp_path / "crc.ckpt", {"archive/data.pkl": _sd_pickle()})
    raw = crc.read_bytes()
    crc.write_bytes(raw.replace(b"state_dict", b"state_dicT", 1))      # same length, wrong CRC
    assert _error(crc) == "<path>: entry archive/data.pkl is corrupt (Bad CRC-32 for file 'archive/data.pkl')"
    junk = _zip(tmp_path / "junk.ckpt", {"archive/data.pkl": b"garbage"})
    assert _error(junk) == "<path>: cannot unpickle archive/data.pkl (UnpicklingError: pickle data was truncated)"
    missing = _zip(tmp_path / "m.ckpt", {"archive/data.pkl": _sd_pickle(w=_tensor(_storage(6), 0, (6,), (1,)))})
    assert _error(missing) == "<path>: storage 0 missing from archive"
    odd = _zip(tmp_path / "o.ckpt", {"archive/data.pkl": _sd_pickle(), "archive/byteorder": b"\xfflittle"})
    assert _error(odd) == "<path>: byteorder must be 'little' or 'big', got '\ufffdlittle'"


@pytest.mark.parametrize("pid,message", [
    (_pk("storage") + b"Q", "unsupported persistent id in checkpoint: 'storage'"),
    (_pk(("storage",)) + b"Q", "unsupported persistent id in checkpoint: ('storage',)"),
    (_storage(6, tag="blob"), "unsupported persistent id in checkpoint: ('blob', "),
    (_pk(("storage", "FloatStorage", "0", "cpu", 6)) + b"Q", "unsupported storage type 'FloatStorage' for storage 0"),
    (_storage(6, storage=("numpy", "FloatStorage")),
     "unsupported storage type <class 'deviloc_jax.checkpoint.FloatStorage'> for storage 0"),
])
def test_persistent_ids_other_than_storages_are_refused(tmp_path, pid, message):
    path = _zip(tmp_path / "p.ckpt", {"archive/data.pkl": _sd_pickle(w=_tensor(pid, 0, (6,), (1,))),
                                      "archive/data/0": np.zeros(6, np.float32).tobytes()})
    assert _error(path).startswith(message)


@pytest.mark.parametrize("storage,offset,size,stride,message", [
    (_pk(5), 0, (2, 3), (3, 1), "tensor refers to an unreadable storage (5)"),
    (None, 0, (2.0, 3), (3, 1), "tensor size must be a tuple of ints, got (2.0, 3)"),
    (None, 0, 6, (1,), "tensor size must be a tuple of ints, got 6"),
    (None, 0, (2, 3), (True, 1), "tensor stride must be a tuple of ints, got (True, 1)"),
    (None, 0, (2, 3), 1, "tensor stride must be a tuple of ints, got 1"),
    (None, True, (2, 3), (3, 1), "tensor storage offset must be a non-negative int, got True"),
    (None, 1.0, (2, 3), (3, 1), "tensor storage offset must be a non-negative int, got 1.0"),
    (None, 0, (2, 3), (3,), "tensor size (2, 3) and stride (3,) differ in length"),
    (None, 0, (2, -3), (3, 1), "tensor of size (2, -3) with stride (3, 1): negative sizes or strides are refused"),
    (None, 5, (2, 3), (3, 1), "tensor of size (2, 3), stride (3, 1) at offset 5 runs past its storage of 10 elements"),
    # 2**32 * 2**32 wraps to 0 in int64: the exact product is refused by the cap, not taken as empty
    (None, 0, (2 ** 32, 2 ** 32), (0, 0), "tensor of size (4294967296, 4294967296) (73786976294838206464 bytes) "
                                          "is larger than the archive ("),
])
def test_tensor_errors_are_exact(tmp_path, storage, offset, size, stride, message):
    ops = _tensor(_storage(10) if storage is None else storage, offset, size, stride)
    path = _zip(tmp_path / "t.ckpt", {"archive/data.pkl": _sd_pickle(w=ops),
                                      "archive/data/0": np.arange(10, dtype=np.float32).tobytes()})
    assert _error(path).startswith(message)


def test_byte_cap_boundary(tmp_path):
    """A zero-stride byte tensor of exactly the cap (archive size + 1 MiB) loads; one byte more is refused."""
    def archive(n):
        return _zip(tmp_path / "cap.ckpt", {"archive/data.pkl": _sd_pickle(w=_tensor(
            _storage(1, ("torch", "ByteStorage")), 0, (n,), (0,))), "archive/data/0": b"\x07"})

    size = archive(1).stat().st_size            # fixed-width ints: the archive's size does not depend on n
    cap = size + (1 << 20)
    w = load_torch_checkpoint(archive(cap))["state_dict"]["w"]
    assert (tmp_path / "cap.ckpt").stat().st_size == size
    assert w.shape == (cap,) and w.dtype == np.uint8 and (w == 7).all()
    assert _error(archive(cap + 1)) == (f"tensor of size ({cap + 1},) ({cap + 1} bytes) is larger than the archive "
                                        f"({cap} bytes with slack): refused")


def test_entry_inflation_boundary(tmp_path):
    """An entry that inflates to exactly the cap is read; one byte more is refused, by name."""
    path = tmp_path / "z.ckpt"

    def archive(n):
        return _zip(path, {"archive/data.pkl": _sd_pickle(), "archive/pad": bytes(n)}, zipfile.ZIP_DEFLATED)

    n = 1 << 20
    for _ in range(10):                          # the deflated size hardly moves with n: a fixed point
        n, last = archive(n).stat().st_size + (1 << 20), n
        if n == last:
            break
    assert archive(n).stat().st_size + (1 << 20) == n
    assert load_torch_checkpoint(path) == {"state_dict": {}}
    size = archive(n + 2000).stat().st_size     # deflate grows < 2000 bytes for 2000 more zeros
    assert _error(path) == (f"<path>: entry archive/pad inflates to {n + 2000} bytes, more than the archive's own "
                            f"{size}: refused (torch.save does not compress)")


def test_storage_layouts(tmp_path):
    vals = np.arange(6, dtype=np.float32) - 2.5
    # no byteorder entry (older torch): little-endian
    path = _zip(tmp_path / "a.ckpt", {"archive/data.pkl": _sd_pickle(w=_tensor(_storage(6), 0, (2, 3), (3, 1))),
                                      "archive/data/0": vals.tobytes()})
    np.testing.assert_array_equal(load_torch_checkpoint(path)["state_dict"]["w"], vals.reshape(2, 3))
    # an entry longer than the storage's numel: the storage ends at numel
    long = _zip(tmp_path / "b.ckpt", {"archive/data.pkl": _sd_pickle(w=_tensor(_storage(4), 0, (6,), (1,))),
                                      "archive/data/0": vals.tobytes()})
    assert _error(long) == "tensor of size (6,), stride (1,) at offset 0 runs past its storage of 4 elements"
    # torch >= 2 names a dtype instead of a storage class; an empty storage holds an empty tensor
    sd = load_torch_checkpoint(_zip(tmp_path / "c.ckpt", {
        "archive/data.pkl": _sd_pickle(w=_tensor(_storage(6, ("torch", "float32")), 0, (2, 3), (3, 1)),
                                       e=_tensor(_storage(0, ("torch", "LongStorage"), key="1"), 0, (0, 3), (3, 1)),
                                       b=_tensor(_storage(2, ("torch", "BFloat16Storage"), key="2"), 1, (), ())),
        "archive/data/0": vals.tobytes(), "archive/data/1": b"",
        "archive/data/2": np.array([1.5, -3.0], np.float32).astype(ml_dtypes.bfloat16).tobytes()}))["state_dict"]
    np.testing.assert_array_equal(sd["w"], vals.reshape(2, 3))
    assert sd["e"].shape == (0, 3) and sd["e"].dtype == np.int64
    assert sd["b"].shape == () and str(sd["b"].dtype) == "bfloat16" and float(sd["b"]) == -3.0


def test_float32_archives_load_without_ml_dtypes(tmp_path):
    # bench.torch_original reads the reference TopicFM weights in a torch-only environment
    vals = np.arange(6, dtype=np.float32)
    path = _zip(tmp_path / "a.ckpt", {"archive/data.pkl": _sd_pickle(w=_tensor(_storage(6), 0, (2, 3), (3, 1))),
                                      "archive/data/0": vals.tobytes()})
    code = ("import sys; sys.modules['ml_dtypes'] = None\n"
            "from deviloc_jax.checkpoint import load_torch_checkpoint\n"
            f"print(load_torch_checkpoint({str(path)!r})['state_dict']['w'].sum())")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env=dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path)))
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "15.0"


def test_tensors_are_writeable_copies(tmp_path):
    """Two views of one storage come back as independent arrays (like the torch tensors after .clone())."""
    path = tmp_path / "v.ckpt"
    _write_archive(path, _manual_pickle(), {"0": np.arange(6, dtype=np.float32).tobytes()})
    sd = load_torch_checkpoint(path)["state_dict"]
    sd["w"] += 1
    np.testing.assert_array_equal(sd["wt"], np.arange(6, dtype=np.float32).reshape(2, 3).T)


def test_torch_globals_resolve_only_from_torch(tmp_path):
    """torch.Size builds a tuple; the same names from another module, and unknown torch names, stay inert."""
    ops = _pk((_call("torch", "Size", (2, 3)), _call("other", "Size", (2, 3)), _glob("other", "FloatStorage"),
               _glob("other", "float32"), _glob("torch", "Tensor"), _glob("torch", "float32")))
    obj = load_torch_checkpoint(_zip(tmp_path / "g.ckpt", {"archive/data.pkl": b"\x80\x02" + ops + b"."}))
    assert obj[0] == (2, 3) and type(obj[0]) is tuple
    assert [(p.module, p.name) for p in obj[1:5]] == [
        ("other", "Size"), ("other", "FloatStorage"), ("other", "float32"), ("torch", "Tensor")]
    assert obj[1].args == ((2, 3),)
    assert obj[5].dtype == np.float32


class _EvilList(list):
    """A list subclass pickles via NEWOBJ + APPEND (one item) or APPENDS (several); the unpickler
    calls `extend` for both on objects that are not lists."""


def test_list_subclasses_load_inert():
    import io

    from deviloc_jax.checkpoint import _RestrictedUnpickler

    def load(x):
        return _RestrictedUnpickler(io.BytesIO(pickle.dumps(x, protocol=2)), None, 0).load()

    one, many = load(_EvilList([1])), load(_EvilList([1, 2, 3]))
    assert isinstance(one, Placeholder) and one.name == "_EvilList" and one.items == [1]
    assert many.items == [1, 2, 3]


def test_state_dict_selection():
    w, b = np.zeros(2), np.ones(1)
    assert state_dict_from_checkpoint({"w": w, "epoch": 3, 4: b}) == {"w": w}      # plain state_dict, no prefix
    got = state_dict_from_checkpoint({"state_dict": {"model.w": w, "head.b": b}}, ("x.", "model.", ""))
    assert got == {"w": w}
    assert state_dict_from_checkpoint({"state_dict": {"model.w": w}}, ("", "model.")) == {"model.w": w}
    for bad, message in (([w], "checkpoint holds a list, not a state_dict mapping"),
                         ({"state_dict": 3}, "checkpoint holds a int, not a state_dict mapping"),
                         ({f"k{i:02d}": i for i in range(11)},
                          "checkpoint has no tensors (keys: ['k00', 'k01', 'k02', 'k03', 'k04', 'k05', 'k06', 'k07', "
                          "'k08', 'k09'])")):
        with pytest.raises(CheckpointError) as e:
            state_dict_from_checkpoint(bad)
        assert str(e.value) == message
    from deviloc_jax.checkpoint import ModelNotInCheckpoint

    with pytest.raises(ModelNotInCheckpoint) as e:
        state_dict_from_checkpoint({f"m.{i}": w for i in range(9, 0, -1)}, "x.")
    assert str(e.value) == ("no key starts with any of ['x.']; first keys: ['m.1', 'm.2', 'm.3', 'm.4', 'm.5', "
                            "'m.6', 'm.7', 'm.8']")


def test_conversion_reports_each_problem_alone_and_all_together():
    template = {"a": {"b": {"kernel": np.zeros((2, 3))}}, "s": np.zeros(2), "t": np.zeros(1), "u": np.zeros(4)}
    key_map = {"k": (("a", "b", "kernel"), linear_kernel), "s": (("s",), identity), "t": (("t",), identity),
               "u": (("u",), identity)}
    good = {"k": np.arange(6.0).reshape(3, 2), "s": np.ones(2), "t": np.ones(1), "u": np.ones(4)}
    params = convert_state_dict(good, key_map, template)
    np.testing.assert_array_equal(params["a"]["b"]["kernel"], np.arange(6.0).reshape(3, 2).T)
    assert set(params) == {"a", "s", "t", "u"}

    def message(sd, km=key_map, tpl=template):
        with pytest.raises(CheckpointError) as e:
            convert_state_dict(sd, km, tpl)
        return str(e.value)

    head = "checkpoint does not fit the model:\n"
    assert message({k: v for k, v in good.items() if k != "t"}) == head + "missing keys (1):\n  t"
    assert message({**good, "x": np.ones(1)}) == head + "unexpected keys (1):\n  x"
    assert message({**good, "u": np.ones(5)}) == head + ("shape mismatches (1):\n  u: checkpoint (5,) -> (5,), "
                                                         "model u expects (4,)")
    assert message({**good, "k": np.ones((2, 3))}) == head + ("shape mismatches (1):\n  k: checkpoint (2, 3) -> "
                                                              "(3, 2), model a/b/kernel expects (2, 3)")
    assert message({**good, "v": np.ones(1)}, {**key_map, "v": (("v", "w"), identity)}) == head + (
        "shape mismatches (1):\n  v: maps to v/w, which the model does not have")
    assert message(good, tpl={**template, "extra": {"kernel": np.zeros(1)}}) == head + (
        "model params no key fills (1):\n  extra/kernel")
    assert message({**good, "s": np.array([np.inf, 0.0])}) == head + "tensors with NaN or infinite values (1):\n  s"
    # problems early in the key map do not hide later ones
    km = {"gone": (("gone",), identity), "k": (("a", "nope"), identity), "s": (("s",), identity),
          "u": (("u",), identity), "t": (("t",), identity)}
    assert message({**good, "s": np.ones(3), "u": np.ones(5)}, km) == head + "\n".join([
        "missing keys (1):\n  gone", "shape mismatches (3):\n  k: maps to a/nope, which the model does not have",
        "  s: checkpoint (3,) -> (3,), model s expects (2,)", "  u: checkpoint (5,) -> (5,), model u expects (4,)",
        "model params no key fills (1):\n  a/b/kernel"])


def test_conv_kernel_layout():
    from deviloc_jax.checkpoint import conv_kernel

    w = np.random.default_rng(0).normal(size=(5, 3, 2, 4))          # [out, in, kh, kw], all sizes distinct
    k = conv_kernel(w)
    assert k.shape == (2, 4, 3, 5)
    for o, i, y, x in np.ndindex(w.shape):
        assert k[y, x, i, o] == w[o, i, y, x]


def test_save_params_replaces_atomically(tmp_path, monkeypatch):
    import orbax.checkpoint as ocp

    monkeypatch.chdir(tmp_path)               # relative paths would land here and be seen
    out = tmp_path / "weights" / "pin"
    save_params(out, {"a": np.zeros(2, np.float32)}, {"z": 1, "a": [1, 2]})
    assert (out / "config.json").read_text() == '{\n "a": [\n  1,\n  2\n ],\n "z": 1\n}'
    save_params(out, {"a": np.ones(3, np.float32)}, {"v": 2})           # replaces the old one
    params, cfg = load_params(out)
    assert cfg == {"v": 2} and params["a"].tolist() == [1, 1, 1]
    seen = []

    def failing_save(self, path, tree):
        seen.append((os.path.dirname(path), os.path.basename(os.path.dirname(path))))
        raise OSError("disk full")

    monkeypatch.setattr(ocp.PyTreeCheckpointer, "save", failing_save)
    with pytest.raises(OSError, match="disk full"):
        save_params(out, {"a": np.zeros(1, np.float32)}, {"v": 3})
    tmp_dir, tmp_name = seen[0]
    assert os.path.dirname(tmp_dir) == str(out.parent) and tmp_name.startswith(".tmp-")   # a hidden sibling
    assert sorted(os.listdir(out.parent)) == ["pin"] and sorted(os.listdir(tmp_path)) == ["weights"]
    assert load_params(out)[1] == {"v": 2}                                # the old one is untouched
