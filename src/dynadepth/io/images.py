"""Image files: 8-bit RGB and masks, 16-bit PNG. All writes are atomic."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from PIL import Image

from dynadepth.io.atomic import atomic_path
from dynadepth.io.errors import FormatError, MissingInput, UsageError


def to_uint8(image: np.ndarray) -> np.ndarray:
    """Float image in [0, 1] (or uint8) -> uint8, rounding to nearest."""
    image = np.asarray(image)
    if image.dtype == np.uint8:
        return image
    return np.clip(np.rint(image * 255.0), 0, 255).astype(np.uint8)


def write_image(path: str | Path, image: np.ndarray) -> None:
    """Write an (H, W, 3) RGB or (H, W) gray image, float in [0, 1] or uint8, as 8-bit PNG/JPEG."""
    with atomic_path(path) as tmp:
        Image.fromarray(to_uint8(image)).save(tmp, format=_pil_format(path))


def _pil_format(path: str | Path) -> str:
    suffix = Path(path).suffix.lower()
    return {".png": "PNG", ".jpg": "JPEG", ".jpeg": "JPEG"}.get(suffix, "PNG")


PIL_ERRORS = (OSError, ValueError, SyntaxError, Image.DecompressionBombError)
"""What Pillow raises on a damaged or hostile file (a broken PNG chunk is a SyntaxError, a truncated header a
ValueError): each becomes a FormatError naming the file."""


def read_image(path: str | Path) -> np.ndarray:
    """Read an image file as (H, W, 3) uint8 RGB."""
    path = Path(path)
    if not path.is_file():
        raise MissingInput(f"{path}: no such image file")
    try:
        with Image.open(path) as im:
            return np.asarray(im.convert("RGB"))
    except PIL_ERRORS as exc:
        raise FormatError(path, f"cannot decode image ({exc})", "the file is corrupt or not an image") from exc


def read_mask(path: str | Path) -> np.ndarray:
    """Read a mask image as (H, W) bool: True where the pixel value is above half range."""
    path = Path(path)
    if not path.is_file():
        raise MissingInput(f"{path}: no such mask file")
    try:
        with Image.open(path) as im:
            return np.asarray(im.convert("L")) > 127
    except PIL_ERRORS as exc:
        raise FormatError(path, f"cannot decode the mask ({exc})", "the file is corrupt or not an image") from exc


MASK_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
"""Image files a user's mask folder may hold."""


def resize_nearest(array: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(H, W[, C]) array resized to ``size`` (H', W') by the nearest source pixel, pixel centres aligned
    (the frames' own resize is centre-aligned too): 8 -> 4 rows picks rows 1, 3, 5, 7. For depth, masks and
    flow that must not be blended. OpenCV's INTER_NEAREST is corner-aligned (rows 0, 2, 4, 6: half a
    source pixel up-left); INTER_NEAREST_EXACT is not. Booleans come back boolean."""
    if array.shape[:2] == tuple(size):
        return array
    if array.dtype == bool:
        return cv2.resize(array.astype(np.uint8), size[::-1], interpolation=cv2.INTER_NEAREST_EXACT) > 0
    return cv2.resize(array, size[::-1], interpolation=cv2.INTER_NEAREST_EXACT)


def read_user_mask(path: str | Path, size: tuple[int, int], meaning: str) -> np.ndarray:
    """A user's 8-bit mask image as (H, W) bool at ``size`` (nearest-neighbour): True above half range;
    ``meaning`` (e.g. "white = moving") completes the error's hint."""
    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise FormatError(path, "cannot decode the mask image", f"masks are 8-bit images, {meaning}")
    return resize_nearest(image, size) > 127


def write_png16(path: str | Path, image: np.ndarray) -> None:
    """Write an (H, W) uint16 array as a 16-bit grayscale PNG."""
    image = np.asarray(image)
    if image.dtype != np.uint16 or image.ndim != 2:
        raise UsageError(f"{path}: need (H, W) uint16, got {image.dtype} {image.shape}")
    with atomic_path(path) as tmp:
        if not cv2.imwrite(str(tmp), image):
            raise OSError(f"{path}: OpenCV could not write the 16-bit PNG")


def read_png16(path: str | Path) -> np.ndarray:
    """Read a 16-bit grayscale PNG as (H, W) uint16."""
    path = Path(path)
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise FormatError(path, "cannot decode PNG", "the file is missing, corrupt or not a PNG")
    if image.dtype != np.uint16 or image.ndim != 2:
        raise FormatError(path, f"expected a 16-bit single-channel PNG, got {image.dtype} {image.shape}")
    return image
