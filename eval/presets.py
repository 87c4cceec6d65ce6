"""Per-dataset evaluation presets (the paper's supplementary and the upstream configs).

image_size: long side the matcher works at (None: the matcher's own default).
qt_size: observed-assignment radius / CPA cell (px). topk: references per query.
ransac: PnP-RANSAC max_error (px). conf_thr: PIN confidence threshold.
max_obs / min_obs: observed points per reference (upstream n_pts = (min, max)).
n_matches: matches kept per pair; n_features: XFeat* features per image.
"""
from __future__ import annotations

from dataclasses import dataclass, replace


@dataclass(frozen=True)
class Preset:
    image_size: int | None
    qt_size: float
    topk: int
    ransac: float
    conf_thr: float = 0.1
    max_obs: int = 8192
    min_obs: int = 50
    n_matches: int = 2048
    n_features: int | None = None  # XFeat* dense features per image (None: XFeat* default 4000)


PRESETS: dict[str, Preset] = {
    # Strecha (this project's protocol): full 1536x1024 images, 5 pose-closest references,
    # a 4 px snap onto the SIFT map, RANSAC 12 px; 8000 XFeat* features (4000 at this size
    # doubles the baseline's error, see docs/results.md).
    "strecha": Preset(image_size=1536, qt_size=4, topk=5, ransac=12.0, min_obs=10, n_matches=8192,
                      n_features=8000),
    "7scenes": Preset(image_size=640, qt_size=2, topk=10, ransac=20.0, max_obs=5000),
    "cambridge": Preset(image_size=864, qt_size=4, topk=20, ransac=20.0, max_obs=10000),
    "aachen": Preset(image_size=864, qt_size=4, topk=50, ransac=15.0, conf_thr=0.5, max_obs=8000),
    "robotcar": Preset(image_size=864, qt_size=4, topk=20, ransac=15.0, conf_thr=0.5, max_obs=10000),
    "cmu": Preset(image_size=864, qt_size=4, topk=10, ransac=20.0, max_obs=10000),
}


def get_preset(dataset: str, **overrides) -> Preset:
    """The preset of `dataset` with non-None overrides applied."""
    if dataset not in PRESETS:
        raise KeyError(f"unknown dataset {dataset!r}; known: {sorted(PRESETS)}")
    return replace(PRESETS[dataset], **{k: v for k, v in overrides.items() if v is not None})
