"""Image reading with errors that name the problem."""
from __future__ import annotations

from pathlib import Path

import numpy as np


class ImageReadError(OSError):
    """An image file is missing or cannot be decoded."""


def read_rgb(path) -> np.ndarray:
    """Reads an image file as [H, W, 3] uint8 RGB (grayscale is replicated to 3 channels)."""
    import cv2

    path = Path(path)
    if not path.is_file():
        raise ImageReadError(f"image not found: {path}")
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise ImageReadError(f"cannot decode image {path} ({path.stat().st_size} bytes): not an image "
                             "format OpenCV reads, or a truncated file")
    return np.ascontiguousarray(img[:, :, ::-1])
