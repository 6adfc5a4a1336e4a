"""The working resolution: SfM and the dense stage compute on images no larger than a configured long side
(`sfm.max_image_size_px`, `dense.max_image_size_px`), whatever the camera's size, so that their memory and
time follow the working size. The originals in images/ are never resized, and what recon writes for users
(sfm/model, frames.csv) stays at the original size (recon.colmap scales the model back).

- `working_size(width, height, max_side)`: the long side becomes `max_side` and the other side
  `round(scale x side)` (half away from zero, as COLMAP's Camera.Rescale); 0 or an image no larger than
  `max_side` keeps its size. Both directions of the scaling use the per-axis ratios of the rounded sizes.
- `read_image(path, size)`: the image at that size. A JPEG whose sides are multiples of 2, 4 or 8 is
  decoded at 1/2, 1/4 or 1/8 scale by libjpeg's scaled IDCT (OpenCV's IMREAD_REDUCED_*; each reduced pixel
  covers exactly k x k original pixels) when that is still no smaller than the target, then area-averaged
  to the target: a 20 MP photo needed at 2000 px is never held at full size. Otherwise the image is decoded
  whole and area-averaged. EXIF orientation is ignored throughout: pixels stay in the stored image's grid,
  where the keypoints and the intrinsics are.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
from PIL import Image

from aerial_common.errors import InputFileError

_REDUCED = {
    2: cv2.IMREAD_REDUCED_COLOR_2,
    4: cv2.IMREAD_REDUCED_COLOR_4,
    8: cv2.IMREAD_REDUCED_COLOR_8,
}
_REDUCED_GREY = {
    2: cv2.IMREAD_REDUCED_GRAYSCALE_2,
    4: cv2.IMREAD_REDUCED_GRAYSCALE_4,
    8: cv2.IMREAD_REDUCED_GRAYSCALE_8,
}


def working_size(width: int, height: int, max_side: int) -> tuple[int, int]:
    """(width, height) of the working image for an image of `width` x `height` (see the module docstring)."""
    if max_side <= 0 or max(width, height) <= max_side:
        return int(width), int(height)
    scale = max_side / max(width, height)
    return max(1, math.floor(width * scale + 0.5)), max(1, math.floor(height * scale + 0.5))


def needs_resize(width: int, height: int, max_side: int) -> bool:
    return working_size(width, height, max_side) != (width, height)


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) from the file's header, without decoding the pixels."""
    try:
        with Image.open(path) as im:
            return int(im.width), int(im.height)
    except (OSError, ValueError) as exc:
        raise InputFileError(f"{path}: missing or not a readable image ({exc})") from exc


def _reduction(width: int, height: int, size: tuple[int, int]) -> int:
    """The largest libjpeg reduction k (8, 4, 2) that divides both sides and stays no smaller than `size`."""
    for k in (8, 4, 2):
        if width % k == 0 and height % k == 0 and width // k >= size[0] and height // k >= size[1]:
            return k
    return 1


def read_image(path: Path, size: tuple[int, int] | None = None, grey: bool = False) -> np.ndarray:
    """The image at `path` as OpenCV reads it (BGR(A) or grey, 8 or 16 bit; `grey`: 8-bit grey), area-
    averaged to `size` = (width, height) when given and different from the file's."""
    path = Path(path)
    flags = cv2.IMREAD_GRAYSCALE | cv2.IMREAD_IGNORE_ORIENTATION if grey else cv2.IMREAD_UNCHANGED
    if size is not None:
        width, height = image_size(path)
        if (width, height) != tuple(size):
            k = _reduction(width, height, size) if path.suffix.lower() in (".jpg", ".jpeg") else 1
            if k > 1:
                flags = (_REDUCED_GREY if grey else _REDUCED)[k] | cv2.IMREAD_IGNORE_ORIENTATION
            img = cv2.imread(str(path), flags)
            if img is None:
                raise InputFileError(f"{path}: missing or not an image OpenCV can read")
            if (img.shape[1], img.shape[0]) != (width // k, height // k):
                raise InputFileError(f"{path}: decoded {img.shape[1]}x{img.shape[0]}, expected "
                                     f"{width // k}x{height // k}")  # fmt: skip
            return cv2.resize(img, tuple(size), interpolation=cv2.INTER_AREA)
    img = cv2.imread(str(path), flags)
    if img is None:
        raise InputFileError(f"{path}: missing or not an image OpenCV can read")
    return img
