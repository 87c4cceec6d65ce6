"""The localizer's input: one query image with its camera and ranked references. Every
benchmark loader (`datasets.evalset`) makes them; `localize.Localizer` reads them."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from .cameras import Camera


@dataclass
class Query:
    """name: result-file name; image_path; camera (COLMAP params); refs: ranked map names."""

    name: str
    image_path: Path
    camera: Camera
    refs: list[str]
