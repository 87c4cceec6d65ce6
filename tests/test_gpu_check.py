"""`deviloc-jax gpu-check` runs on the CPU (the dry run of the GPU check) and writes one JSON."""
import json
import sys

import numpy as np
import pytest

from deviloc_jax.bench import gpu_check, original, torch_original
from deviloc_jax.cli import main


def test_dry_run_writes_one_json_with_port_records_and_reasons(tmp_path):
    out = tmp_path / "gc" / "gpu_check.json"
    assert main(["gpu-check", "--out", str(out), "--only", "cpa_3x2048", "--runs", "1"]) == 0
    d = json.loads(out.read_text())
    port = {(r["name"], r["precision"]) for r in d["records"] if r["side"] == "port"}
    assert port == {("sgemm_peak", "fp32"), ("cpa_3x2048", "fp32")}      # CPA is not in REDUCED
    assert all(r["median_ms"] > 0 and r["runs"] == 1 for r in d["records"])
    # no original of CPA exists to time, and whatever else could not run says why
    assert d["skipped"] and all(isinstance(v, str) and v for v in d["skipped"].values())
    assert all(r["side"] == "original" and r["name"] == "cpa_3x2048" for r in d["records"] if r["side"] != "port")
    assert d["device"].startswith("cpu") and d["seconds"] > 0 and list(out.parent.iterdir()) == [out]


def test_unknown_record_is_refused():
    with pytest.raises(SystemExit, match="unknown gpu-check record"):
        main(["gpu-check", "--only", "nope"])


def test_reduced_precision_errors_of_pin():
    res = gpu_check.pin_precision_errors(64, 32)
    assert set(res) == {"tf32", "bf16"}
    for r in res.values():
        assert np.isfinite(r["pts_rel"]) and r["pts_rel"] >= 0 and r["conf_abs"] >= 0
        assert r["keeps_accuracy"] == (r["pts_rel"] <= gpu_check.KEEP_REL and r["conf_abs"] <= gpu_check.KEEP_CONF)


def test_originals_say_why_they_did_not_run(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "torch", None)          # import torch raises ImportError
    assert torch_original.run(None, None, 1) == {"device": None, "records": [],
                                                  "skipped": {"all": "torch is not installed"}}
    bad = tmp_path / "python"
    bad.write_text("#!/bin/sh\necho 'no torch here' >&2\nexit 3\n")
    bad.chmod(0o755)
    res = original.original_records(str(bad), None, 1, ["pin_2048x1000"])
    assert res["records"] == [] and "failed: no torch here" in res["skipped"]["all"]


def test_the_original_train_step_takes_the_ports_sizes():
    from deviloc_jax.train.config import load_config
    from deviloc_jax.train.step import pin_config

    cfg = load_config("synthetic")          # what train/bench.py's train_step records run
    assert torch_original.TRAIN_STEP_SIZES == (cfg.batch_size, cfg.topk, cfg.n_matches, cfg.max_obs,
                                               pin_config(cfg).dim_feat)


def test_bench_times_the_original_before_and_after_the_port(tmp_path, capsys):
    """`bench --original PY`: the original's records of both runs in the JSON, original / port and
    the stages both sides timed in the table."""
    from deviloc_jax.bench import Record, _fmt_stages

    fake = tmp_path / "python"            # writes one original record where --json points
    fake.write_text('#!/bin/sh\nwhile [ "$1" != --json ]; do shift; done\n'
                    'echo \'{"device": "fake", "skipped": {}, "records": [{"name": "cpa_3x2048", '
                    '"precision": "fp32", "median_ms": 100.0, "side": "original"}]}\' > "$2"\n')
    fake.chmod(0o755)
    out = tmp_path / "b.json"
    assert main(["bench", "--only", "cpa_3x2048", "--runs", "1", "--original", str(fake), "--json", str(out)]) == 0
    d = json.loads(out.read_text())
    assert [(r["side"], r.get("run")) for r in d if r["name"] == "cpa_3x2048"] == [
        ("port", None), ("original", 0), ("original", 1)]
    port = next(r["median_ms"] for r in d if r["side"] == "port" and r["name"] == "cpa_3x2048")
    row = next(line for line in capsys.readouterr().out.splitlines() if line.startswith("cpa_3x2048") and " / " in line)
    assert row.split()[1:4] == ["100.0", "/", "100.0"] and row.endswith(f"{100 / port:5.2f}x")
    rec = Record("r", 10.0, 10.0, 10.0, 1, None, "cpu", stages={"a": 5.0, "b": 2.0, "c": 1.0})
    originals = [{"stages": {"a": 10.0, "b": 4.0}}, {"stages": {"a": 20.0}}, {"stages": {"b": 6.0}}]
    lines = _fmt_stages(rec, originals).splitlines()   # a and b timed twice, c never
    assert [ln.split()[0] for ln in lines] == ["a", "b"] and lines[0].endswith(" 3.00x") and lines[1].endswith(" 2.50x")
