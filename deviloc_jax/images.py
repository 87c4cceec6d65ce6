"""Reading image files, with errors that name the problem (missing, empty, truncated,
undecodable)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .errors import DevilocError


class ImageReadError(DevilocError, OSError):
    """An image file is missing or cannot be decoded."""


def read_rgb(path) -> np.ndarray:
    """Reads an image file as [H, W, 3] uint8 RGB (grayscale is replicated to 3 channels).

    Raises ImageReadError for a missing, empty or undecodable file, and for a JPEG or PNG cut
    short (no end marker), which OpenCV would otherwise decode into a partly grey image."""
    return np.ascontiguousarray(_decode(path, colour=True)[:, :, ::-1])


def read_grey(path) -> np.ndarray:
    """Reads an image file as [H, W] uint8 grey, decoded as cv2.IMREAD_GRAYSCALE decodes it (what
    TopicFM's and DeViLoc's read_img_gray read: libpng and libjpeg convert colour to grey
    themselves, and differ from RGB2GRAY of the colour decode by a grey level in up to half the
    pixels). Raises ImageReadError as `read_rgb`."""
    return _decode(path, colour=False)


def image_dimensions(path) -> tuple[int, int]:
    """(width, height) of an image file; ImageReadError if it cannot be read."""
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ImageReadError(f"cannot read image {path}")
    return img.shape[1], img.shape[0]


def _decode(path, colour: bool) -> np.ndarray:
    import cv2

    path = Path(path)
    if not path.is_file():
        raise ImageReadError(f"image not found: {path}")
    data = path.read_bytes()
    if not data:
        raise ImageReadError(f"image {path} is an empty file")
    truncated = ((data[:2] == b"\xff\xd8" and b"\xff\xd9" not in data[-1024:])
                 or (data[:8] == b"\x89PNG\r\n\x1a\n" and b"IEND" not in data[-64:]))
    if truncated:
        raise ImageReadError(f"image {path} is truncated ({len(data)} bytes, no end-of-image marker): copy it again")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR if colour else cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise ImageReadError(f"cannot decode image {path} ({len(data)} bytes): not an image format OpenCV reads")
    return img
