"""The metrics of the video-depth and scene-flow literature, beside the paper's (:mod:`dynadepth.metrics.errors`).

- **Scale and shift in disparity** (Video Depth Anything, DepthCrafter): one (a, b) per sequence minimising
  sum (a / d + b - 1 / d*)^2 over every valid pixel of the sequence; the depth scored is 1 / (a / d + b),
  within the evaluation's range (at most max_depth, as those works clip their aligned predictions): a
  negative shift, which a few very near pixels pull the fit to, would otherwise send the far pixels to
  1e6.
  Scored with Abs Rel (= L1 rel, mean |d - d*| / d*) and delta < 1.25 (max(d / d*, d* / d) < 1.25).
- **TAE**, the temporal alignment error: each frame's depth lifted with the exact camera and moved into the
  next frame (and the next into the previous), its z there compared with that frame's depth at the landing
  position (bilinear): Abs Rel over the static pixels visible in both, averaged over the 2 (N - 1) pairs.
- **Scene flow** (FlowNet3D's): EPE3D, the mean end-point error |S - S*|; Acc3DS, the share of points with
  error < 0.05 or relative error |S - S*| / |S*| < 5%; Acc3DR, < 0.1 or < 10%; Outliers3D, > 0.3 or > 10%.
  In scene units, and in units of the sequence's scale (its median true depth) for sequences of any size.
- Cameras: ATE after a Sim(3) alignment and RPE (translation, rotation) are in
  :func:`dynadepth.prepare.cameras.trajectory_errors`.
"""

from __future__ import annotations

import numpy as np

from dynadepth.io.errors import UsageError
from dynadepth.metrics.temporal import pair_disagreement


def _valid(pred: np.ndarray, gt: np.ndarray, max_depth: float) -> np.ndarray:
    return np.isfinite(gt) & (gt > 0) & (gt <= max_depth) & np.isfinite(pred) & (pred > 0)


def fit_scale_shift_disparity(pred: np.ndarray, gt: np.ndarray, max_depth: float = 80.0) -> tuple[float, float]:
    """(a, b) of the least-squares fit a / pred + b = 1 / gt over every valid pixel of (N, H, W) depths."""
    sums = np.zeros((2, 2))
    rhs = np.zeros(2)
    for p, g in zip(pred, gt, strict=True):
        valid = _valid(p, g, max_depth)
        x = 1.0 / p[valid].astype(np.float64)
        y = 1.0 / g[valid].astype(np.float64)
        sums += np.array([[x @ x, x.sum()], [x.sum(), x.size]])
        rhs += np.array([x @ y, y.sum()])
    if sums[1, 1] < 2:
        raise UsageError("fewer than two valid pixels to fit a scale and shift")
    a, b = np.linalg.solve(sums, rhs)
    return float(a), float(b)


def align_scale_shift_disparity(pred: np.ndarray, a: float, b: float, max_depth: float = 80.0) -> np.ndarray:
    """Depth 1 / (a / pred + b) (float64), the aligned disparity at least 1 / max_depth (a far or negative
    fit is scored as the evaluation's farthest depth)."""
    return 1.0 / np.maximum(a / pred.astype(np.float64) + b, 1.0 / max_depth)


def abs_rel_delta1(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None,
                   max_depth: float = 80.0) -> dict:
    """Abs Rel and delta < 1.25 of aligned depth over the valid pixels (within ``mask``), pooled."""
    valid = _valid(pred, gt, max_depth) if mask is None else _valid(pred, gt, max_depth) & mask
    p, g = pred[valid].astype(np.float64), gt[valid].astype(np.float64)
    if p.size == 0:
        return {"abs_rel": None, "delta1": None, "count": 0}
    return {"abs_rel": float(np.mean(np.abs(p - g) / g)), "delta1": float(np.mean(np.maximum(p / g, g / p) < 1.25)),
            "count": int(p.size)}


def mask_agreement(estimated: np.ndarray, truth: np.ndarray) -> dict:
    """Moving-region masks against the truth's, over every pixel of every frame: precision (the share of
    pixels marked moving that move), recall (the share of moving pixels marked) and IoU. None where a share
    has nothing to count (no pixel marked, or none moving)."""
    if estimated.shape != truth.shape:
        raise UsageError(f"masks of shape {estimated.shape} against truth of shape {truth.shape}")
    est, true = estimated.astype(bool), truth.astype(bool)
    both, marked, moving, either = (est & true).sum(), est.sum(), true.sum(), (est | true).sum()
    return {"precision": float(both / marked) if marked else None, "recall": float(both / moving) if moving else None,
            "iou": float(both / either) if either else None}


def temporal_alignment_error(depth: np.ndarray, K: np.ndarray, world_from_cam: np.ndarray, flows: dict,
                             moving: np.ndarray | None = None) -> float | None:
    """TAE of (N, H, W) depth (module docstring): ``flows[(i, j)]`` = (exact flow (H, W, 2), visible (H, W))
    for j = i + 1 and i - 1; K (N, 3, 3), world_from_cam (N, 4, 4); ``moving`` (N, H, W) kept out."""
    per_pair = [pair_alignment_error(depth, K, world_from_cam, a, b, flows[(a, b)][0], flows[(a, b)][1], moving)
                for i in range(len(depth) - 1) for a, b in ((i, i + 1), (i + 1, i)) if (a, b) in flows]
    scored = [e for e in per_pair if e is not None]
    return float(np.mean(scored)) if scored else None


def pair_alignment_error(depth: np.ndarray, K: np.ndarray, world_from_cam: np.ndarray, a: int, b: int,
                         flow: np.ndarray, visible: np.ndarray, moving: np.ndarray | None = None) -> float | None:
    """One pair's term of the TAE: the mean relative disagreement of frame a's depth moved along ``flow`` into
    camera b with frame b's depth there, over a's visible, valid and (with ``moving``) static pixels; None
    where none is left."""
    valid = visible & (depth[a] > 0) & np.isfinite(depth[a])
    if moving is not None:
        valid &= ~moving[a]
    values = pair_disagreement(depth[a], depth[b], K[a], K[b], world_from_cam[a], world_from_cam[b], flow, valid)
    return float(values.mean()) if values.size else None


THRESHOLDS = {"acc3d_strict": (0.05, 0.05), "acc3d_relaxed": (0.1, 0.1), "outliers3d": (0.3, 0.1)}
"""name -> (absolute error bound, relative error bound) of the scene-flow accuracies."""


class SceneFlowAccuracy:
    """EPE3D, Acc3DS, Acc3DR and Outliers3D of scene flow over moving pixels, added a frame at a time, in
    scene units and divided by ``scale`` (the sequence's median true depth)."""

    def __init__(self, scale: float = 1.0) -> None:
        self.scale = scale
        self.count = 0
        self.sums = {"epe3d": 0.0, "epe3d_scaled": 0.0}
        self.hits = {f"{name}{suffix}": 0 for name in THRESHOLDS for suffix in ("", "_scaled")}

    def add(self, pred: np.ndarray, truth: np.ndarray, moving: np.ndarray) -> None:
        ok = moving & np.all(np.isfinite(truth), axis=-1) & np.all(np.isfinite(pred), axis=-1)
        error = np.linalg.norm((pred - truth)[ok].astype(np.float64), axis=-1)
        relative = error / np.maximum(np.linalg.norm(truth[ok].astype(np.float64), axis=-1), 1e-12)
        self.count += int(error.size)
        for suffix, err in (("", error), ("_scaled", error / self.scale)):
            self.sums[f"epe3d{suffix}"] += float(err.sum())
            for name, (absolute, rel) in THRESHOLDS.items():
                if name == "outliers3d":
                    self.hits[name + suffix] += int(np.count_nonzero((err > absolute) | (relative > rel)))
                else:
                    self.hits[name + suffix] += int(np.count_nonzero((err < absolute) | (relative < rel)))

    def result(self) -> dict:
        if not self.count:
            return {}
        return ({k: v / self.count for k, v in self.sums.items()} | {k: v / self.count for k, v in self.hits.items()}
                | {"count": self.count, "scale": self.scale})
