"""Strict JAX settings for every test, the reference-fixture and datasets folders, and a five-image
Strecha scene at a quarter of its size."""
import os
from pathlib import Path

import jax
import numpy as np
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


@pytest.fixture(scope="session")
def strecha(datasets, tmp_path_factory):
    """fountain-P11 images 0000-0004 at a quarter size (384x256) with their cameras, in the
    Strecha layout: 0000, 0002 and 0004 map, 0001 and 0003 query (pycolmap 4.2 triangulates
    nothing from a two-image map)."""
    import cv2

    scale = 0.25
    src = datasets / "strecha" / "fountain-P11"
    root = tmp_path_factory.mktemp("strecha")
    scene = root / "fountain-P11"
    (scene / "images").mkdir(parents=True)
    (scene / "gt_dense_cameras").mkdir()
    for i in range(5):
        name = f"{i:04d}.jpg"
        img = cv2.imread(str(src / "images" / name))
        cv2.imwrite(str(scene / "images" / name), cv2.resize(img, None, fx=scale, fy=scale,
                                                              interpolation=cv2.INTER_AREA))
        lines = (src / "gt_dense_cameras" / f"{name}.camera").read_text().splitlines()
        K = np.array([list(map(float, ln.split())) for ln in lines[:3]])
        K[:2] *= scale                                     # COLMAP-convention K scales with the image
        w, h = (int(v) for v in lines[8].split())
        text = "\n".join(" ".join(f"{v:.6f}" for v in row) for row in K)
        (scene / "gt_dense_cameras" / f"{name}.camera").write_text(
            text + "\n" + "\n".join(lines[3:8]) + f"\n{int(w * scale)} {int(h * scale)}\n")
    return scene
