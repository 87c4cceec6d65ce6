"""`deviloc-jax convert` for PIN: bit-identical round trip, strict errors naming the keys."""
import numpy as np
import pytest

from deviloc_jax.checkpoint import CheckpointError, load_params, load_torch_checkpoint
from deviloc_jax.cli import main
from deviloc_jax.models.pin import PINConfig, params_from_checkpoint


@pytest.fixture(scope="module")
def ckpt(reference):
    return load_torch_checkpoint(reference / "deviloc_random.ckpt")


def _flat(tree, prefix=""):
    out = {}
    for k, v in tree.items():
        out.update(_flat(v, f"{prefix}{k}/") if isinstance(v, dict) else {prefix + k: v})
    return out


def test_cli_round_trip_is_bit_identical(reference, ckpt, tmp_path):
    assert main(["convert", str(reference / "deviloc_random.ckpt"), str(tmp_path / "out"), "--models", "pin"]) == 0
    loaded, config = load_params(tmp_path / "out" / "pin")
    assert PINConfig.from_dict(config) == PINConfig()
    direct, _ = params_from_checkpoint(ckpt)
    a, b = _flat(loaded), _flat(direct)
    assert set(a) == set(b) and len(a) == 151
    for k in a:
        assert a[k].dtype == np.float32 and np.array_equal(a[k], b[k]), k
    sd = ckpt["state_dict"]
    np.testing.assert_array_equal(a["infer_3/kv/kernel"], sd["model.pts3d_infer.infer_layers.3.kv_layer.weight"].T)
    np.testing.assert_array_equal(a["pts2d_scale"], sd["model.pts3d_infer.pts2d_scale"].reshape(-1))


def test_accepts_bare_and_prefixed_state_dicts(ckpt):
    pin = {k[len("model.pts3d_infer."):]: v for k, v in ckpt["state_dict"].items()
           if k.startswith("model.pts3d_infer.")}
    ref, _ = params_from_checkpoint(ckpt)
    for obj in (pin, {"pts3d_infer." + k: v for k, v in pin.items()}, {"state_dict": pin}):
        got, cfg = params_from_checkpoint(obj)
        assert cfg["dim_feat"] == 128
        assert all(np.array_equal(_flat(got)[k], _flat(ref)[k]) for k in _flat(ref))


def test_errors_name_missing_and_misshaped_keys(ckpt):
    pin = {k[len("model.pts3d_infer."):]: v for k, v in ckpt["state_dict"].items()
           if k.startswith("model.pts3d_infer.")}
    broken = dict(pin)
    del broken["infer_layers.2.proj.bias"]
    broken["out_conf.1.weight"] = np.zeros(7, np.float32)
    with pytest.raises(CheckpointError) as e:
        params_from_checkpoint(broken)
    msg = str(e.value)
    assert "infer_layers.2.proj.bias" in msg and "missing keys" in msg
    assert "out_conf.1.weight" in msg and "(7,)" in msg
    # a config that does not fit (XFeat-sized features) names the merge layers
    with pytest.raises(CheckpointError, match="merge2d_layers.out.0.weight"):
        params_from_checkpoint(pin, PINConfig(dim_feat=64))


def test_checkpoint_without_pin_is_skipped_by_cli(ckpt, tmp_path):
    matcher_only = {k: v for k, v in ckpt["state_dict"].items() if k.startswith("model.matcher.")}
    with pytest.raises(CheckpointError, match="no key starts with"):
        params_from_checkpoint({"state_dict": matcher_only})


def test_convert_refuses_a_non_empty_output_folder(reference, tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    ckpt = str(reference / "deviloc_random.ckpt")
    assert main(["convert", ckpt, str(out), "--models", "pin"]) == 2
    assert "not empty; pass --overwrite" in capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]
    assert main(["convert", ckpt, str(out), "--models", "pin", "--overwrite"]) == 0
    assert (out / "notes.txt").read_text() == "mine" and (out / "pin" / "config.json").is_file()


def test_convert_errors_are_one_line(tmp_path, capsys):
    bad = tmp_path / "bad.ckpt"
    bad.write_bytes(b"PK\x03\x04" + b"\0" * 100)
    assert main(["convert", str(bad), str(tmp_path / "o")]) == 1
    err = capsys.readouterr().err
    assert err.startswith("deviloc-jax: error: ") and "truncated or corrupt zip" in err and "Traceback" not in err
    assert main(["convert", str(bad), str(tmp_path / "o"), "--models", "pin,nope"]) == 2
    assert "unknown models ['nope']" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
