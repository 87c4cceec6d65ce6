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
    def __reduce__(self):
        import os
        return (os.system, ("echo pwned > /tmp/deviloc_pwned",))


def test_malicious_pickle_never_runs(tmp_path):
    import os

    marker = "/tmp/deviloc_pwned"
    if os.path.exists(marker):
        os.remove(marker)
    payload = pickle.dumps({"state_dict": {}, "hyper_parameters": _Evil()}, protocol=2)
    path = tmp_path / "evil.ckpt"
    _write_archive(path, payload)
    obj = load_torch_checkpoint(path)
    assert not os.path.exists(marker)
    hp = obj["hyper_parameters"]
    assert isinstance(hp, Placeholder) and hp.module in ("posix", "os") and hp.name == "system"
    assert hp.args == ("echo pwned > /tmp/deviloc_pwned",)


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
    with pytest.raises(CheckpointError, match="not a torch zip archive"):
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
    truncated = tmp_path / "trunc.ckpt"
    _write_archive(truncated, _manual_pickle(), {"0": b"\0" * 8})
    with pytest.raises(CheckpointError, match="storage 0 has 8 bytes"):
        load_torch_checkpoint(truncated)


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
