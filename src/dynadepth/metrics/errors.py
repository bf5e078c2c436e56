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

from dynadepth.io.errors import UsageError
from dynadepth.metrics.field import SceneFlowAccuracy

METRIC_NAMES = ("l1_rel", "log_rmse", "rmse", "delta1")
REGIONS = ("full", "dynamic", "static")


def _valid(pred: np.ndarray, gt: np.ndarray, max_depth: float) -> np.ndarray:
    return np.isfinite(gt) & (gt > 0) & (gt <= max_depth) & np.isfinite(pred) & (pred > 0)


def depth_errors(pred: np.ndarray, gt: np.ndarray) -> dict[str, float | int | None]:
    """Metrics over paired 1-D arrays of positive depths. Empty input gives None values, count 0."""
    sums = ErrorSums()
    sums.add(pred, gt)
    return sums.result()


class ErrorSums:
    """:func:`depth_errors` over pixels added a batch at a time (float64 sums), so that a long clip is
    scored without float64 copies of all of it."""

    def __init__(self) -> None:
        self.l1 = self.log_sq = self.sq = 0.0
        self.within = self.count = 0

    def add(self, pred: np.ndarray, gt: np.ndarray) -> None:
        pred = np.asarray(pred, np.float64).ravel()
        gt = np.asarray(gt, np.float64).ravel()
        if pred.size == 0:
            return
        self.l1 += float(np.sum(np.abs(pred - gt) / gt))
        self.log_sq += float(np.sum((np.log(pred) - np.log(gt)) ** 2))
        self.sq += float(np.sum((pred - gt) ** 2))
        self.within += int(np.count_nonzero(np.maximum(pred / gt, gt / pred) < 1.25))
        self.count += int(pred.size)

    def result(self) -> dict[str, float | int | None]:
        if not self.count:
            return {name: None for name in METRIC_NAMES} | {"count": 0}
        n = self.count
        return {"l1_rel": self.l1 / n, "log_rmse": math.sqrt(self.log_sq / n), "rmse": math.sqrt(self.sq / n),
                "delta1": self.within / n, "count": n}


CHUNK_FRAMES = 16
"""Frames scored at a time by :func:`evaluate_sequence`."""


def sequence_scale(pred: np.ndarray, gt: np.ndarray, max_depth: float = 80.0) -> float:
    """The single scale s minimising the median error of s * pred against gt: median(gt / pred)."""
    ratios = [(g[v].astype(np.float64) / p[v]) for p, g in _chunks(pred, gt) for v in [_valid(p, g, max_depth)]]
    pooled = np.concatenate(ratios) if ratios else np.empty(0)
    if pooled.size == 0:
        raise UsageError("no valid pixels to fit a scale (all ground truth missing or beyond max_depth)")
    return float(np.median(pooled))


def _chunks(*arrays: np.ndarray):
    """The arrays CHUNK_FRAMES frames (first axis) at a time."""
    n = len(arrays[0])
    for start in range(0, n, CHUNK_FRAMES):
        yield tuple(a[start:start + CHUNK_FRAMES] for a in arrays)


def evaluate_sequence(pred: np.ndarray, gt: np.ndarray, dynamic_mask: np.ndarray | None = None,
                      scale: float | str = "median", max_depth: float = 80.0) -> dict:
    """Evaluate a clip's depth against ground truth.

    Args:
        pred: (N, H, W) predicted depth (any positive scale): an array, or any object with a shape whose
            slices along the first axis are arrays (read CHUNK_FRAMES frames at a time).
        gt: (N, H, W) ground-truth depth.
        dynamic_mask: (N, H, W) bool, True on moving surfaces; without it only "full" is filled.
        scale: one factor applied to every frame of ``pred``, or "median" (see module docstring).
        max_depth: ground truth beyond this is excluded.

    Returns:
        {"full": {...}, "dynamic": {...}, "static": {...}, "scale": s, "max_depth": ...}, each region
        {"l1_rel", "log_rmse", "rmse", "delta1", "count"}.
    """
    pred, gt = (a if hasattr(a, "shape") else np.asarray(a) for a in (pred, gt))  # arrays, or read a slice at a time
    if tuple(pred.shape) != tuple(gt.shape):
        raise ValueError(f"prediction shape {pred.shape} differs from ground truth shape {gt.shape}")
    if dynamic_mask is not None:
        dynamic_mask = np.asarray(dynamic_mask, bool)
        if dynamic_mask.shape != gt.shape:
            raise ValueError(f"dynamic mask shape {dynamic_mask.shape} differs from depth shape {gt.shape}")
    s = sequence_scale(pred, gt, max_depth) if scale == "median" else float(scale)
    sums = {name: ErrorSums() for name in (REGIONS if dynamic_mask is not None else ("full",))}
    masks = dynamic_mask if dynamic_mask is not None else np.zeros(gt.shape[:1], bool)
    for p, g, m in _chunks(pred, gt, masks):
        scaled, g = p.astype(np.float64) * s, g.astype(np.float64)
        valid = _valid(scaled, g, max_depth)
        regions = {"full": valid}
        if dynamic_mask is not None:
            regions |= {"dynamic": valid & m, "static": valid & ~m}
        for name, mask in regions.items():
            sums[name].add(scaled[mask], g[mask])
    result: dict = {name: sums[name].result() if name in sums else depth_errors(np.empty(0), np.empty(0))
                    for name in REGIONS}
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


def scene_flow_cell(score: dict) -> str:
    """One gap's scene-flow score as a table cell, 'static, moving / true motion', or '-' where moving
    pixels were not scored."""
    if score.get("moving") is None:
        return "-"
    return f"{score['static']:.4f}, {score['moving_relative']:.2f}"


class SceneFlowScore:
    """:func:`scene_flow_errors` over frames added one (or a batch) at a time: sums and counts, so that a
    long clip is scored without holding its scene flow; with the field's EPE3D, Acc3DS, Acc3DR and
    Outliers3D on moving pixels beside them (:class:`~dynadepth.metrics.field.SceneFlowAccuracy`, its
    scaled errors in units of ``scale``, the sequence's median true depth)."""

    def __init__(self, scale: float = 1.0) -> None:
        self.static = self.moving = self.magnitude = 0.0
        self.n_static = self.n_moving = 0
        self.accuracy = SceneFlowAccuracy(scale)

    def add(self, pred: np.ndarray, truth: np.ndarray, moving: np.ndarray) -> None:
        error = np.linalg.norm(pred - truth, axis=-1)
        ok = np.all(np.isfinite(truth), axis=-1) & np.all(np.isfinite(pred), axis=-1)
        static, sel = ok & ~moving, ok & moving
        self.static += float(error[static].sum(dtype=np.float64))
        self.n_static += int(static.sum())
        self.moving += float(error[sel].sum(dtype=np.float64))
        self.magnitude += float(np.linalg.norm(truth, axis=-1)[sel].sum(dtype=np.float64))
        self.n_moving += int(sel.sum())
        self.accuracy.add(pred, truth, moving)

    def result(self) -> dict:
        out: dict = {"static": self.static / self.n_static if self.n_static else None}
        if self.n_moving:
            magnitude, error = self.magnitude / self.n_moving, self.moving / self.n_moving
            out |= {"moving": error, "moving_relative": error / max(magnitude, 1e-12), "true_motion": magnitude}
            out |= {key: value for key, value in self.accuracy.result().items() if key != "count"}
        return out
