"""Depth maps as networks and files give them (numpy): relative disparity turned into depth, and the check
every prior passes (finite, positive)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dynadepth.io.errors import FormatError, UsageError

CLAMP = 1e-3
"""Disparity below this fraction of the frame's 99th percentile is clamped (sky, far background); the
torch path of the pretrained networks (model/pretrained.py) uses the same constant."""


def disparity_to_depth(disparity: np.ndarray) -> np.ndarray:
    """Relative disparity -> positive depth, clamping near-zero and negative disparity."""
    top = float(np.percentile(disparity, 99))
    if not np.isfinite(top) or top <= 0:
        raise UsageError("the disparity map has no positive values")
    return (1.0 / np.maximum(disparity, CLAMP * top)).astype(np.float32)


def check_depth(depth: np.ndarray, where: Path | str) -> np.ndarray:
    if not np.all(np.isfinite(depth)):
        raise FormatError(where, f"the prior has {int((~np.isfinite(depth)).sum())} NaN or inf values",
                          "recompute it, or use another `prior`")
    if np.any(depth <= 0):
        raise FormatError(where, "the prior has zero or negative depth",
                          "if the file holds disparity use `prior_kind=disparity`")
    return depth
