"""Localization benchmarks: what every dataset loader returns (`EvalSet` of `Query`s), the
evaluation protocol of each dataset, the registry of datasets `deviloc-jax evaluate` knows,
and the hloc-layout text formats they share (query lists with intrinsics, image lists).

    ds = eval_dataset("strecha")                  # its module's EVAL: protocol, loader, options
    evset = ds.load(scene_dir, ds.protocol, cache_dir)
"""
from __future__ import annotations

import dataclasses
import importlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from ..cameras import Camera, refuse_fisheye
from ..errors import MapError
from ..maps import SceneMap
from ..query import Query


@dataclass(frozen=True)
class Protocol:
    """A dataset's evaluation protocol (the paper's supplementary and the upstream configs): the
    settings it fixes, None for the pipeline's own default (each setting has one default, where
    it is used: `localize.LocalizeConfig`, `pnp.PnPOptions`, the matcher's config; a run's
    `assembly.assemble` applies them). `localize` runs on `Protocol()`, the defaults.

    image_size: long side the matcher works at (matcher's config). qt_size: observed-assignment
    radius / CPA cell (px). topk: references per query. ransac: PnP-RANSAC inlier threshold (px).
    conf_thr: PIN confidence threshold. max_obs / min_obs: observed points per reference
    (upstream n_pts = (min, max)). n_matches: matches kept per pair; n_features: XFeat*
    features per image. pin_below: "deviloc" runs PIN only below this many observed +
    triangulated matches. match_thr: TopicFM's coarse-matching threshold (upstream
    match_coarse.thr); XFeat* has none. subpixel: False turns off the refinement of the
    matches' query keypoints (`LocalizeConfig.subpixel`; the methods without it,
    `lifting.MethodSpec.subpixel`, never refine). second_pass, gate_inferred: False
    turns off "deviloc"'s second pass and its gating of PIN's points (`LocalizeConfig`). min_inliers:
    fewer PnP inliers make a pose uncertain (`trust.TrustConfig`).
    """

    image_size: int | None = None
    qt_size: float | None = None
    topk: int | None = None
    ransac: float | None = None
    conf_thr: float | None = None
    max_obs: int | None = None
    min_obs: int | None = None
    n_matches: int | None = None
    n_features: int | None = None
    pin_below: int | None = None
    match_thr: float | None = None
    subpixel: bool | None = None
    second_pass: bool | None = None
    gate_inferred: bool | None = None
    min_inliers: int | None = None

    def replace(self, **overrides) -> "Protocol":
        """The protocol with the non-None overrides applied."""
        return dataclasses.replace(self, **{k: v for k, v in overrides.items() if v is not None})


@dataclass(frozen=True)
class EvalDataset:
    """A benchmark `deviloc-jax evaluate` knows (each dataset module defines one as EVAL).

    name; protocol: its Protocol; load(scene, protocol, cache_dir, **options) -> EvalSet;
    options: {option: help} of the command-line options it takes (sfm, pairs, query_model,
    slice); required: the options it cannot do without; about: one line for --help.
    """

    name: str
    protocol: Protocol
    load: Callable[..., "EvalSet"]
    options: dict[str, str] = field(default_factory=dict)
    required: tuple[str, ...] = ()
    about: str = ""


# dataset name -> the module defining its EVAL (imported on use)
EVAL_DATASETS = {"strecha": "strecha", "posed": "posed", "7scenes": "sevenscenes", "cambridge": "cambridge", "aachen": "aachen",
                 "robotcar": "robotcar", "cmu": "cmu", "hard": "hard"}


def eval_dataset(name: str) -> EvalDataset:
    """The registered EvalDataset `name`."""
    if name not in EVAL_DATASETS:
        raise KeyError(f"unknown dataset {name!r}; known: {sorted(EVAL_DATASETS)}")
    return importlib.import_module(f"{__package__}.{EVAL_DATASETS[name]}").EVAL


@dataclass
class EvalSet:
    """A localization benchmark scene.

    dataset, scene: names for reports. smap: the reference map.
    queries: Query list (refs ranked, possibly longer than top-k).
    gt: query name -> [4,4] world-to-camera ground truth (empty when withheld, as for
      Aachen / RobotCar / CMU test queries: submit the results file instead).
    result_names: query name -> name written in the results file (benchmark conventions).
    """

    dataset: str
    scene: str
    smap: SceneMap
    queries: list[Query]
    gt: dict[str, np.ndarray] = field(default_factory=dict)
    result_names: dict[str, str] = field(default_factory=dict)


def read_query_list(path) -> dict[str, Camera]:
    """hloc query list with intrinsics: `name MODEL W H params...` per line -> name -> Camera
    (MapError for a fisheye camera: `cameras.refuse_fisheye`)."""
    path = Path(path)
    if not path.is_file():
        raise MapError(f"query list not found: {path}")
    cams = {}
    for k, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        try:
            name, cam = Camera.from_line(line)
        except (MapError, ValueError) as e:
            raise MapError(f"{path}:{k}: {e}") from e
        cams[name] = cam
    refuse_fisheye(cams, f"query list {path}")
    return cams


def read_name_list(path) -> list[str]:
    """One image name per line (comments and blank lines skipped)."""
    path = Path(path)
    if not path.is_file():
        raise MapError(f"image list not found: {path}")
    return [ln.split()[0] for ln in path.read_text().splitlines() if ln.strip() and not ln.startswith("#")]


def check_query_images(names: list[str], image_dir) -> None:
    """MapError naming the query images `image_dir / name` that are not files (all of `names`)."""
    missing = [n for n in names if not (Path(image_dir) / n).is_file()]
    if missing:
        raise MapError(f"{len(missing)} of {len(names)} query images not found in {image_dir}, e.g. {missing[:3]}")


def pair_references(smap: SceneMap, pairs: dict[str, list[str]], queries) -> SceneMap:
    """smap with only the images `pairs` gives `queries` as references (in smap's order, every point
    kept: the same for every --shard, and nothing else of the map changes); references it lacks are
    left to the localizer, which drops them with a warning."""
    refs = {r for q in queries for r in pairs.get(q, ())}
    return smap.subset([n for n in smap.names if n in refs], keep_points=True)


def queries_from_pairs(cameras: dict[str, Camera], pairs: dict[str, list[str]], image_dir: Path,
                       names: list[str] | None = None) -> list[Query]:
    """Query objects for `names` (default: all cameras, in their order), each with its camera,
    image `image_dir / name` and ranked references `pairs[name]`; MapError naming the queries
    that have no pairs, or first those of them whose image is missing too (a query left out of a
    pairs file for want of its image; the images of queries with pairs are not checked here)."""
    names = list(cameras) if names is None else names
    missing = [n for n in names if n not in pairs]
    if missing:
        check_query_images(missing, image_dir)
        raise MapError(f"{len(missing)} queries have no pairs, e.g. {missing[:3]}")
    return [Query(n, Path(image_dir) / n, cameras[n], pairs[n]) for n in names]
