"""Depth metrics as the paper evaluates them (Sec. 5.2).

- L1 rel = mean |d - d*| / d*, log RMSE = sqrt(mean (log d - log d*)^2), RMSE = sqrt(mean (d - d*)^2),
  delta1 = fraction of pixels with max(d / d*, d* / d) < 1.25 (an extra column, not in the paper).
- Pixels with ground truth beyond ``max_depth`` (80 m), non-finite or non-positive are excluded.
- ONE scale per sequence, never per frame, so that temporal inconsistency shows in the numbers:
  either given (e.g. the inverse of the pre-processing calibration) or, with ``scale="median"``,
  the median of d* / d over every valid pixel of the whole sequence.
- Means are over all valid pixels of the sequence pooled together (frames with a large moving
  object weigh more in Dynamic), reported with the pixel count.
"""

from __future__ import annotations

import math

import numpy as np

METRIC_NAMES = ("l1_rel", "log_rmse", "rmse", "delta1")
REGIONS = ("full", "dynamic", "static")


def _valid(pred: np.ndarray, gt: np.ndarray, max_depth: float) -> np.ndarray:
    return np.isfinite(gt) & (gt > 0) & (gt <= max_depth) & np.isfinite(pred) & (pred > 0)


def depth_errors(pred: np.ndarray, gt: np.ndarray) -> dict[str, float | int | None]:
    """Metrics over paired 1-D arrays of positive depths. Empty input gives None values, count 0."""
    pred = np.asarray(pred, np.float64).ravel()
    gt = np.asarray(gt, np.float64).ravel()
    if pred.size == 0:
        return {name: None for name in METRIC_NAMES} | {"count": 0}
    ratio = np.maximum(pred / gt, gt / pred)
    return {
        "l1_rel": float(np.mean(np.abs(pred - gt) / gt)),
        "log_rmse": float(math.sqrt(np.mean((np.log(pred) - np.log(gt)) ** 2))),
        "rmse": float(math.sqrt(np.mean((pred - gt) ** 2))),
        "delta1": float(np.mean(ratio < 1.25)),
        "count": int(pred.size),
    }


def sequence_scale(pred: np.ndarray, gt: np.ndarray, max_depth: float = 80.0) -> float:
    """The single scale s minimising the median error of s * pred against gt: median(gt / pred)."""
    valid = _valid(pred, gt, max_depth)
    if not np.any(valid):
        raise ValueError("no valid pixels to fit a scale (all ground truth missing or beyond max_depth)")
    return float(np.median(gt[valid] / pred[valid]))


def evaluate_sequence(pred: np.ndarray, gt: np.ndarray, dynamic_mask: np.ndarray | None = None,
                      scale: float | str = "median", max_depth: float = 80.0) -> dict:
    """Evaluate a clip's depth against ground truth.

    Args:
        pred: (N, H, W) predicted depth (any positive scale).
        gt: (N, H, W) ground-truth depth.
        dynamic_mask: (N, H, W) bool, True on moving surfaces; without it only "full" is filled.
        scale: one factor applied to every frame of ``pred``, or "median" (see module docstring).
        max_depth: ground truth beyond this is excluded.

    Returns:
        {"full": {...}, "dynamic": {...}, "static": {...}, "scale": s, "max_depth": ...}, each region
        {"l1_rel", "log_rmse", "rmse", "delta1", "count"}.
    """
    pred = np.asarray(pred, np.float64)
    gt = np.asarray(gt, np.float64)
    if pred.shape != gt.shape:
        raise ValueError(f"prediction shape {pred.shape} differs from ground truth shape {gt.shape}")
    s = sequence_scale(pred, gt, max_depth) if scale == "median" else float(scale)
    scaled = pred * s
    valid = _valid(scaled, gt, max_depth)
    regions = {"full": valid}
    if dynamic_mask is not None:
        dynamic_mask = np.asarray(dynamic_mask, bool)
        if dynamic_mask.shape != gt.shape:
            raise ValueError(f"dynamic mask shape {dynamic_mask.shape} differs from depth shape {gt.shape}")
        regions["dynamic"] = valid & dynamic_mask
        regions["static"] = valid & ~dynamic_mask
    result: dict = {name: depth_errors(scaled[mask], gt[mask]) for name, mask in regions.items()}
    for name in REGIONS:
        result.setdefault(name, depth_errors(np.empty(0), np.empty(0)))
    result["scale"] = s
    result["max_depth"] = max_depth
    return result


def scene_flow_errors(pred: np.ndarray, truth: np.ndarray, moving: np.ndarray) -> dict:
    """3D end-point error of scene flow against the exact one, (N, H, W, 3) each, in scene units.

    ``static``: mean |S| on static pixels (the truth there is 0); ``moving``: mean |S - S_true| on moving
    pixels, and ``moving_relative``, that mean over the mean true motion |S_true| (1 = an error as large
    as the motion itself; a zero prediction scores exactly 1)."""
    score = SceneFlowScore()
    score.add(pred, truth, moving)
    return score.result()


class SceneFlowScore:
    """:func:`scene_flow_errors` over frames added one (or a batch) at a time: sums and counts, so that a
    long clip is scored without holding its scene flow."""

    def __init__(self) -> None:
        self.static = self.moving = self.magnitude = 0.0
        self.n_static = self.n_moving = 0

    def add(self, pred: np.ndarray, truth: np.ndarray, moving: np.ndarray) -> None:
        error = np.linalg.norm(pred - truth, axis=-1)
        ok = np.all(np.isfinite(truth), axis=-1) & np.all(np.isfinite(pred), axis=-1)
        static, sel = ok & ~moving, ok & moving
        self.static += float(error[static].sum(dtype=np.float64))
        self.n_static += int(static.sum())
        self.moving += float(error[sel].sum(dtype=np.float64))
        self.magnitude += float(np.linalg.norm(truth, axis=-1)[sel].sum(dtype=np.float64))
        self.n_moving += int(sel.sum())

    def result(self) -> dict:
        out: dict = {"static": self.static / self.n_static if self.n_static else None}
        if self.n_moving:
            magnitude, error = self.magnitude / self.n_moving, self.moving / self.n_moving
            out |= {"moving": error, "moving_relative": error / max(magnitude, 1e-12), "true_motion": magnitude}
        return out
