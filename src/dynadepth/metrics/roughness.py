"""Spatial noise of a depth video without ground truth: how much log depth bends where the image is flat.

A surface the image shows without texture (a wall, a floor, a table top) is, in most scenes, smooth in depth
too; a depth map whose log depth still bends there from pixel to pixel is noisy (blotches, a grid's seams).
The measure is the mean absolute 4-neighbour Laplacian of log depth,
|log D(x-1, y) + log D(x+1, y) + log D(x, y-1) + log D(x, y+1) - 4 log D(x, y)|, over the interior pixels
whose grey level differs from each of its four neighbours' by less than ``flat`` (intensity in [0, 1]) and,
when masks are given, that are not moving. It is scale-free (log depth), 0 for a depth whose log is
linear in the pixel coordinates, and 8 a for a +-a checkerboard on log depth.
"""

from __future__ import annotations

import numpy as np

FLAT = 0.02
"""Largest grey-level difference to a neighbour ([0, 1] units) of a pixel counted as flat in the image."""


def _grey(image: np.ndarray) -> np.ndarray:
    """(H, W) intensity in [0, 1] of an (H, W, 3) or (H, W) image, uint8 or float in [0, 1]."""
    image = image.astype(np.float64) / (255.0 if image.dtype == np.uint8 else 1.0)
    return image @ np.array([0.299, 0.587, 0.114]) if image.ndim == 3 else image


def _neighbours(a: np.ndarray) -> tuple[np.ndarray, ...]:
    """The interior of ``a`` (H - 2, W - 2) and its left, right, upper and lower neighbours."""
    return a[1:-1, 1:-1], a[1:-1, :-2], a[1:-1, 2:], a[:-2, 1:-1], a[2:, 1:-1]


def flat_pixels(image: np.ndarray, flat: float = FLAT) -> np.ndarray:
    """(H - 2, W - 2) bool: interior pixels whose grey level is within ``flat`` of each of its 4 neighbours."""
    centre, *around = _neighbours(_grey(image))
    return np.logical_and.reduce([np.abs(n - centre) < flat for n in around])


def log_depth_roughness(depth: np.ndarray, images: np.ndarray, moving: np.ndarray | None = None,
                        flat: float = FLAT) -> float | None:
    """Mean |Laplacian of log depth| over the flat, static interior pixels of every frame (module docstring).

    Args:
        depth: (N, H, W) positive depth.
        images: (N, H, W, 3) or (N, H, W) frames, uint8 or float in [0, 1].
        moving: (N, H, W) bool, True on moving pixels (left out), or None.
        flat: the image flatness threshold.

    Returns None where no pixel qualifies.
    """
    total, count = 0.0, 0
    for i in range(len(depth)):
        centre, *around = _neighbours(np.log(np.maximum(depth[i].astype(np.float64), 1e-12)))
        use = flat_pixels(images[i], flat)
        if moving is not None:
            use &= ~moving[i][1:-1, 1:-1]
        laplacian = np.abs(sum(around) - 4.0 * centre)
        total += float(laplacian[use].sum())
        count += int(use.sum())
    return total / count if count else None
