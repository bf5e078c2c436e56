"""Spatial noise of a depth video without ground truth: how much log depth bends where the image is flat.

A surface the image shows without texture (a wall, a floor, a table top) is, in most scenes, smooth in depth
too; a depth map whose log depth still bends there from pixel to pixel is noisy (blotches, a grid's seams).
The measure is the mean absolute 4-neighbour Laplacian of log depth,
|log D(x-1, y) + log D(x+1, y) + log D(x, y-1) + log D(x, y+1) - 4 log D(x, y)|, over the interior pixels
whose grey level differs from each of its four neighbours' by less than ``flat`` (intensity in [0, 1]) and,
when masks are given, that are not moving. It is scale-free (log depth), 0 for a depth whose log is
linear in the pixel coordinates, and 8 a for a +-a checkerboard on log depth.

At ``scale`` s > 1 the same is measured on s x s blocks: log depth and the image averaged over each block, a
block moving where any of its pixels is. Blotches a few pixels wide (a fine deformation grid or a coarse
decoder following the flow's errors) bend little from one pixel to the next and show at s = 4 or 8.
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


def _blocks(a: np.ndarray, scale: int) -> np.ndarray:
    """Mean of each ``scale`` x ``scale`` block of an (H, W, ...) array (rows and columns past the last whole
    block dropped)."""
    h, w = a.shape[0] // scale * scale, a.shape[1] // scale * scale
    a = a[:h, :w]
    return a.reshape(h // scale, scale, w // scale, scale, *a.shape[2:]).mean(axis=(1, 3))


def log_depth_roughness(depth: np.ndarray, images: np.ndarray, moving: np.ndarray | None = None,
                        flat: float = FLAT, scale: int = 1) -> float | None:
    """Mean |Laplacian of log depth| over the flat, static interior pixels of every frame (module docstring).

    Args:
        depth: (N, H, W) positive depth.
        images: (N, H, W, 3) or (N, H, W) frames, uint8 or float in [0, 1].
        moving: (N, H, W) bool, True on moving pixels (left out), or None.
        flat: the image flatness threshold.
        scale: side of the blocks measured (1: pixels).

    Returns None where no pixel qualifies.
    """
    if scale < 1:
        raise ValueError(f"scale={scale}: use a block side of 1 or more pixels")
    total, count = 0.0, 0
    for i in range(len(depth)):
        log_depth = np.log(np.maximum(depth[i].astype(np.float64), 1e-12))
        image = _grey(images[i])
        still = None if moving is None else ~moving[i].astype(bool)
        if scale > 1:
            log_depth, image = _blocks(log_depth, scale), _blocks(image, scale)
            still = None if still is None else _blocks(still.astype(np.float64), scale) == 1.0
        centre, *around = _neighbours(log_depth)
        use = flat_pixels(image, flat)
        if still is not None:
            use &= still[1:-1, 1:-1]
        laplacian = np.abs(sum(around) - 4.0 * centre)
        total += float(laplacian[use].sum())
        count += int(use.sum())
    return total / count if count else None
