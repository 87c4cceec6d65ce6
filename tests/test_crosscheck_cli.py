"""The crosscheck command: table, JSON, exit codes, and the --live mode's preconditions."""
import json
import os
import sys
import types

import pytest

from deviloc_jax.cli import main
from deviloc_jax.crosscheck.live import LiveUnavailable, import_upstream


def test_crosscheck_json_and_exit_code(reference, tmp_path, capsys):
    out = tmp_path / "cc.json"
    assert main(["crosscheck", "--reference", str(reference), "--only", "cpa_merge,loss", "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["pass"] is True and set(doc["fixtures"]) == {"cpa_merge.npz", "loss.npz"}
    assert all(c["passed"] for f in doc["fixtures"].values() for c in f["checks"])
    assert "max abs err" in capsys.readouterr().out


def test_crosscheck_fails_on_a_tampered_fixture(reference, tmp_path):
    import numpy as np

    d = dict(np.load(reference / "cpa_merge.npz"))
    d["eval_qt2_pts3d"] = d["eval_qt2_pts3d"] + 1e-2
    np.savez(tmp_path / "cpa_merge.npz", **d)
    assert main(["crosscheck", "--reference", str(tmp_path)]) == 1


def test_crosscheck_missing_folder(tmp_path):
    assert main(["crosscheck", "--reference", str(tmp_path / "nope")]) == 2


def test_live_needs_torch(monkeypatch):
    monkeypatch.setitem(sys.modules, "torch", None)  # import torch -> ImportError
    with pytest.raises(LiveUnavailable, match="needs torch"):
        import_upstream("/nonexistent")


def test_live_needs_a_deviloc_checkout(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "torch", types.ModuleType("torch"))
    with pytest.raises(LiveUnavailable, match="not a DeViLoc checkout"):
        import_upstream(tmp_path)


def test_live_needs_ckpt():
    assert main(["crosscheck", "--live", "/nonexistent"]) == 2


@pytest.mark.skipif(not os.environ.get("DEVILOC_UPSTREAM"), reason="set DEVILOC_UPSTREAM to a DeViLoc checkout "
                    "(and install torch) to run the original side by side")
def test_live_matches_the_original(reference):
    pytest.importorskip("torch")
    from deviloc_jax.crosscheck.live import run_live

    checks = run_live(os.environ["DEVILOC_UPSTREAM"], reference / "deviloc_random.ckpt", max_obs=300, n_kpts=500)
    assert len(checks) == 5 and all(c.passed for c in checks), checks
