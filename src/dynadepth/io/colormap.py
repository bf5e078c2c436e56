"""Colour maps for depth and flow. Inputs are numpy arrays; outputs (H, W, 3) uint8 RGB."""

from __future__ import annotations

import cv2
import numpy as np


def colorize_depth(depth: np.ndarray, near: float | None = None, far: float | None = None) -> np.ndarray:
    """Turbo-coloured disparity of a depth map: near is red, far is blue, invalid is black.

    ``near``/``far`` fix the range (use the same for every frame of a video so colours mean the same
    depth); by default the 2nd and 98th percentiles of this map.
    """
    depth = np.asarray(depth, np.float64)
    valid = np.isfinite(depth) & (depth > 0)
    if not np.any(valid):
        return np.zeros((*depth.shape, 3), np.uint8)
    near = float(np.percentile(depth[valid], 2)) if near is None else near
    far = float(np.percentile(depth[valid], 98)) if far is None else far
    disparity = np.where(valid, 1.0 / np.where(valid, depth, 1.0), 0.0)
    lo, hi = 1.0 / max(far, 1e-12), 1.0 / max(near, 1e-12)
    level = np.clip((disparity - lo) / max(hi - lo, 1e-12), 0.0, 1.0)
    bgr = cv2.applyColorMap(np.rint(level * 255).astype(np.uint8), cv2.COLORMAP_TURBO)
    rgb = bgr[..., ::-1].copy()
    rgb[~valid] = 0
    return rgb


def colorize_flow(flow: np.ndarray, max_magnitude: float | None = None) -> np.ndarray:
    """Flow (H, W, 2) coloured by direction (hue), saturation by magnitude, white for zero motion.

    ``max_magnitude`` sets full saturation (default: the 99th percentile of the magnitudes).
    """
    flow = np.nan_to_num(np.asarray(flow, np.float64))
    magnitude = np.hypot(flow[..., 0], flow[..., 1])
    if max_magnitude is None:
        max_magnitude = float(np.percentile(magnitude, 99)) if magnitude.size else 1.0
    saturation = np.clip(magnitude / max(max_magnitude, 1e-9), 0.0, 1.0)
    hue = (np.degrees(np.arctan2(-flow[..., 1], flow[..., 0])) % 360.0) / 2.0  # OpenCV hue is 0..180
    hsv = np.stack([hue, saturation * 255.0, np.full_like(hue, 255.0)], axis=-1).astype(np.uint8)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
