"""Where the package keeps its files: the cache folder and the shared datasets folder."""
from __future__ import annotations

import os
from pathlib import Path


def default_cache_dir() -> Path:
    """Where converted weights, SIFT maps and match caches go: $DEVILOC_CACHE, else
    ~/.cache/deviloc_jax (never the read-only datasets folder)."""
    return Path(os.environ.get("DEVILOC_CACHE") or Path.home() / ".cache" / "deviloc_jax")


def default_datasets_dir() -> Path:
    """The small shared real datasets: $DEVILOC_DATASETS, else ../shared/datasets beside the checkout."""
    return Path(os.environ.get("DEVILOC_DATASETS") or Path(__file__).resolve().parents[2] / "shared" / "datasets")
