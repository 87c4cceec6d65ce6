"""Strict JAX settings for every test, and the reference-fixture folder."""
import os
from pathlib import Path

import jax
import pytest

jax.config.update("jax_numpy_rank_promotion", "raise")
jax.config.update("jax_enable_x64", False)
jax.config.update("jax_default_matmul_precision", "highest")

from deviloc_jax.crosscheck import reference_dir  # noqa: E402

DATASETS = Path(os.environ.get("DEVILOC_DATASETS", Path(__file__).resolve().parents[2] / "shared" / "datasets"))


@pytest.fixture(scope="session", autouse=True)
def _per_run_cache(tmp_path_factory):
    """Tests read nothing outside the repository but ../shared and this run's own cache
    (weights are fetched into it once per run); DEVILOC_XFEAT_WEIGHTS would bypass the fetch."""
    mp = pytest.MonkeyPatch()
    mp.setenv("DEVILOC_CACHE", str(tmp_path_factory.mktemp("cache")))
    mp.delenv("DEVILOC_XFEAT_WEIGHTS", raising=False)
    yield
    mp.undo()


@pytest.fixture(autouse=True)
def _retrace_for_mutmut_stats():
    """mutmut's stats run (docs/testing.md) credits a test with the functions it calls; a jitted
    function that an earlier test already traced is not called again, so the test would not be
    run against that function's mutants. Only in that run, every test traces afresh."""
    if os.environ.get("MUTANT_UNDER_TEST") == "stats":
        jax.clear_caches()
    yield


@pytest.fixture(scope="session")
def reference() -> Path:
    """The PyTorch golden outputs ($DEVILOC_REFERENCE or ../shared/reference). Missing = failure."""
    ref = reference_dir()
    if not (ref / "README.md").exists():
        pytest.fail(f"reference folder not found at {ref}: set DEVILOC_REFERENCE=DIR to the folder "
                    "with the PyTorch golden outputs (pin_forward.npz, ...). These tests never skip.",
                    pytrace=False)
    return ref


@pytest.fixture(scope="session")
def datasets() -> Path:
    """The small real datasets ($DEVILOC_DATASETS or ../shared/datasets). Missing = failure."""
    if not (DATASETS / "README.md").exists():
        pytest.fail(f"datasets folder not found at {DATASETS}: set DEVILOC_DATASETS=DIR.", pytrace=False)
    return DATASETS
