"""What every localization-dataset loader returns, and the hloc-layout text formats
they share (query lists with intrinsics, image lists)."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..localize import Query
from ..maps import Camera, MapError, SceneMap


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
    """hloc query list with intrinsics: `name MODEL W H params...` per line -> name -> Camera."""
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
    return cams


def read_name_list(path) -> list[str]:
    """One image name per line (comments and blank lines skipped)."""
    path = Path(path)
    if not path.is_file():
        raise MapError(f"image list not found: {path}")
    return [ln.split()[0] for ln in path.read_text().splitlines() if ln.strip() and not ln.startswith("#")]


def queries_from_pairs(cameras: dict[str, Camera], pairs: dict[str, list[str]], image_dir: Path,
                       names: list[str] | None = None, name_map=lambda n: n) -> list[Query]:
    """Query objects for `names` (default: all cameras) with references from `pairs`.

    name_map: query name -> key in `pairs` (e.g. adding a "query/" prefix)."""
    names = list(cameras) if names is None else names
    missing = [n for n in names if name_map(n) not in pairs]
    if missing:
        raise MapError(f"{len(missing)} queries have no pairs, e.g. {missing[:3]}")
    return [Query(n, Path(image_dir) / n, cameras[n], pairs[name_map(n)]) for n in names]
