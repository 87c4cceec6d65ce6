"""Torch-free checkpoint reading: real layout, untrusted input, strict conversion."""
import json
import pickle
import zipfile

import numpy as np
import pytest

from deviloc_jax.checkpoint import (CheckpointError, Placeholder, convert_state_dict, identity,
                                    linear_kernel, load_params, load_torch_checkpoint, save_params,
                                    state_dict_from_checkpoint)


def _write_archive(path, pickle_bytes, storages=None):
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("archive/data.pkl", pickle_bytes)
        z.writestr("archive/byteorder", "little")
        z.writestr("archive/version", "3\n")
        for key, raw in (storages or {}).items():
            z.writestr(f"archive/data/{key}", raw)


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
    def glob(mod, name):
        return b"c" + mod.encode() + b"\n" + name.encode() + b"\n"

    def s(x):
        return b"X" + len(x).to_bytes(4, "little") + x.encode()

    def i(x):
        return b"K" + bytes([x])

    def tensor(stride):
        return (glob("torch._utils", "_rebuild_tensor_v2") + b"(" +
                b"(" + s("storage") + glob("torch", "FloatStorage") + s("0") + s("cpu") + i(6) + b"tQ" +
                i(0) + b"(" + i(2) + i(3) + b"t" + b"(" + i(stride[0]) + i(stride[1]) + b"t" +
                b"\x89" + glob("collections", "OrderedDict") + b")R" + b"tR")

    # transposed view: size (3, 2) over the same storage
    t = (glob("torch._utils", "_rebuild_tensor_v2") + b"(" +
         b"(" + s("storage") + glob("torch", "FloatStorage") + s("0") + s("cpu") + i(6) + b"tQ" +
         i(0) + b"(" + i(3) + i(2) + b"t" + b"(" + i(1) + i(3) + b"t" +
         b"\x89" + glob("collections", "OrderedDict") + b")R" + b"tR")
    sd = b"}(" + s("w") + tensor((3, 1)) + s("wt") + t + b"u"
    cfg = glob("yacs.config", "CfgNode") + b")R" + b"}(" + s("lr") + b"G" + np.float64(1e-3).tobytes()[::-1] + b"ub"
    return b"\x80\x02}(" + s("state_dict") + sd + s("hyper_parameters") + cfg + b"u."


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
def _int(x: int) -> bytes:
    import struct

    return b"J" + struct.pack("<i", x)


def _tensor_pickle(size, stride, offset=0, numel=6, storage="FloatStorage") -> bytes:
    """Protocol-2 opcodes for {"state_dict": {"w": T}} with T's rebuild arguments as given."""
    def glob(mod, name):
        return b"c" + mod.encode() + b"\n" + name.encode() + b"\n"

    def s(x):
        return b"X" + len(x).to_bytes(4, "little") + x.encode()

    t = (glob("torch._utils", "_rebuild_tensor_v2") + b"(" +
         b"(" + s("storage") + glob("torch", storage) + s("0") + s("cpu") + _int(numel) + b"tQ" +
         _int(offset) + b"(" + b"".join(map(_int, size)) + b"t" + b"(" + b"".join(map(_int, stride)) + b"t" +
         b"\x89" + glob("collections", "OrderedDict") + b")R" + b"tR")
    return b"\x80\x02}(" + s("state_dict") + b"}(" + s("w") + t + b"uu."


def _load_w(tmp_path, pkl, raw, name="t.ckpt", **kw):
    path = tmp_path / name
    _write_archive(path, pkl, {"0": raw}, **kw)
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


def test_save_and_load_params_roundtrip_bit_identical(tmp_path):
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
