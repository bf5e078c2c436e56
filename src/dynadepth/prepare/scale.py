"""The scale stage's algorithms: bring the cameras to the prior's scale (paper Sec. 3.2).

s = mean over frames of median(D_prior / D_sparse) over each frame's sparse points; every camera
translation is multiplied by s, so that the prior's depth and the cameras agree before training.
Sparse points are the SfM reconstruction's (WS/sfm/sparse/) or, for cameras that came with no points
(``gt``, a FILE), static pixels triangulated from the flow between the frame and a distant one.

A relative depth network (Depth Anything, MiDaS, DPT; any prior given as disparity) predicts disparity
up to a scale AND a shift, and both change from frame to frame; a scale alone cannot undo a shift (it
bends depth: far things come out too near). For such priors each frame's disparity is first aligned to
its static sparse points, 1 / D_sparse = a_i / D_prior + b_i, by a robust least-squares fit
(:func:`align_disparity`); metric priors keep the scale alone.
"""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np

from dynadepth.geometry import np_pixel_rays, np_project
from dynadepth.io.errors import UsageError
from dynadepth.io.flow_files import load_flow
from dynadepth.prepare.cameras import Cameras

log = logging.getLogger(__name__)


def triangulate_from_flow(flow: np.ndarray, valid: np.ndarray, K_i: np.ndarray, T_i: np.ndarray, K_j: np.ndarray,
                          T_j: np.ndarray, rng: np.random.Generator, count: int = 1500,
                          min_angle_deg: float = 1.0, max_error_px: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Sparse (uv, depth in frame i) from flow i -> j and the two cameras (world_from_cam), by midpoint
    triangulation, keeping points with enough parallax that reproject within ``max_error_px``."""
    w = flow.shape[1]
    idx = np.flatnonzero(valid.ravel())
    if len(idx) == 0:
        return np.zeros((0, 2), np.float32), np.zeros(0, np.float32)
    idx = rng.choice(idx, size=min(count, len(idx)), replace=False)
    ys, xs = np.divmod(idx, w)
    p = np.stack([xs, ys], axis=1).astype(np.float64)
    q = p + flow.reshape(-1, 2)[idx].astype(np.float64)
    ray_i = T_i[:3, :3] @ np_pixel_rays(p, K_i).T  # world directions (3, N)
    ray_j = T_j[:3, :3] @ np_pixel_rays(q, K_j).T
    ci, cj = T_i[:3, 3], T_j[:3, 3]
    # Closest points of the two rays: solve [ri, -rj] [a, b]^T = cj - ci per point.
    d = cj - ci
    a11 = np.sum(ray_i * ray_i, 0)
    a12 = -np.sum(ray_i * ray_j, 0)
    a22 = np.sum(ray_j * ray_j, 0)
    b1, b2 = ray_i.T @ d, -(ray_j.T @ d)
    det = a11 * a22 - a12 ** 2
    ok = np.abs(det) > 1e-12
    a = np.where(ok, (b1 * a22 - a12 * b2) / np.where(ok, det, 1), 0)
    b = np.where(ok, (a11 * b2 - a12 * b1) / np.where(ok, det, 1), 0)
    X = ci[:, None] + ray_i * a
    cos = np.sum(ray_i * ray_j, 0) / np.sqrt(a11 * a22)
    angle = np.degrees(np.arccos(np.clip(cos, -1, 1)))
    # ray_i has unit camera-z, so a is the depth in frame i.
    err = np.linalg.norm(np_project(X.T, K_j, T_j)[0] - q, axis=1)
    keep = ok & (a > 0) & (b > 0) & (angle > min_angle_deg) & (err < max_error_px)
    return p[keep].astype(np.float32), a[keep].astype(np.float32)


def sample_depth(depth: np.ndarray, uv: np.ndarray) -> np.ndarray:
    h, w = depth.shape
    u = np.clip(np.rint(uv[:, 0]).astype(int), 0, w - 1)
    v = np.clip(np.rint(uv[:, 1]).astype(int), 0, h - 1)
    return depth[v, u]


def static_points(sparse: list[tuple[np.ndarray, np.ndarray] | None], moving: np.ndarray | None,
                  min_points: int) -> list[tuple[int, tuple[np.ndarray, np.ndarray]]]:
    """(frame, (uv, depth)) of each frame's sparse points outside the motion masks, for the frames that keep
    at least ``min_points`` of them."""
    out = []
    for i, entry in enumerate(sparse):
        if entry is None:
            continue
        uv, d = entry
        if moving is not None and len(uv):
            keep = ~sample_depth(moving[i].astype(np.float32), uv).astype(bool)
            uv, d = uv[keep], d[keep]
        if len(d) >= min_points:
            out.append((i, (uv, d)))
    return out


ALIGN_MIN_POINTS = 20
"""Frames with fewer static sparse points than this take the (a, b) of the nearest frame fitted."""

ALIGN_CLAMP = 1e-3
"""Aligned disparity below this fraction of the frame's 99th percentile is clamped (as the priors' own)."""


def fit_scale_shift(x: np.ndarray, y: np.ndarray, iterations: int = 6) -> tuple[float, float, float]:
    """Robust y = a x + b, with errors in both x (the prior) and y (the sparse points).

    Inliers are found by least squares refitted on the points within 3 robust sigmas (MAD) of the line,
    a few times; the line is then the reduced-major-axis fit of the inliers (slope sign(r) std(y) / std(x),
    through the means). Least squares of y on x shrinks the slope toward 0 by the prior's own error (on the
    synthetic room's simulated prior to a quarter of the true one, flattening the depth); the reduced major
    axis does not. A non-positive correlation gives a = 0 (no fit). Returns a, b and the share of inliers.
    """
    keep = np.ones(len(x), bool)
    for _ in range(iterations):
        A = np.stack([x[keep], np.ones(keep.sum())], axis=1)
        (a, b), *_ = np.linalg.lstsq(A, y[keep], rcond=None)
        residual = np.abs(a * x + b - y)
        sigma = 1.4826 * np.median(residual[keep]) + 1e-12 * np.median(np.abs(y))
        new = residual <= 3 * sigma
        if new.sum() < 3 or np.array_equal(new, keep):
            break
        keep = new
    xk, yk = x[keep], y[keep]
    r = float(np.corrcoef(xk, yk)[0, 1]) if np.std(xk) > 0 and np.std(yk) > 0 else 0.0
    if not r > 0:
        return 0.0, 0.0, float(keep.mean())
    a = float(np.std(yk) / np.std(xk))
    return a, float(yk.mean() - a * xk.mean()), float(keep.mean())


def align_disparity(prior: np.ndarray, sparse: list[tuple[np.ndarray, np.ndarray] | None],
                    moving: np.ndarray | None = None, min_points: int = ALIGN_MIN_POINTS) -> tuple[np.ndarray, dict]:
    """Each frame's prior disparity aligned to its static sparse points in scale and shift (module doc).

    Returns the aligned depth (N, H, W), in the sparse points' units, and a record: per frame a, b, the
    points used and the share kept as inliers, or the frame whose fit it borrowed."""
    fits: dict[int, tuple[float, float, int, float]] = {}
    for i, (uv, d) in static_points(sparse, moving, min_points):
        a, b, inliers = fit_scale_shift(1.0 / sample_depth(prior[i], uv).astype(np.float64), 1.0 / d.astype(np.float64))
        if a > 0:
            fits[i] = (a, b, len(d), inliers)
    if not fits:
        raise UsageError("scale: no frame has enough static sparse points to align the prior's disparity; "
                         "use `prior_alignment=scale`, or cameras with more points")
    fitted = np.array(sorted(fits))
    aligned = np.empty_like(prior, dtype=np.float32)
    record = {}
    for i in range(len(prior)):
        source = i if i in fits else int(fitted[np.argmin(np.abs(fitted - i))])
        a, b, count, inliers = fits[source]
        disparity = a / prior[i].astype(np.float64) + b
        floor = ALIGN_CLAMP * np.percentile(disparity, 99)
        aligned[i] = (1.0 / np.maximum(disparity, max(floor, 1e-12))).astype(np.float32)
        record[str(i)] = {"a": a, "b": b, "points": count, "inliers": round(inliers, 4)} if source == i else \
            {"a": a, "b": b, "from_frame": source}
    # the prior's own disparity offset, -b / a, relative to its median disparity
    shift = [abs(fits[i][1] / fits[i][0]) / np.median(1.0 / prior[i]) for i in fits]
    log.info("scale: prior disparity aligned in scale and shift on %d of %d frames (its offset / its median "
             "%.1f%% over frames, %d borrowed from a neighbour)", len(fits), len(prior), 100 * float(np.median(shift)),
             len(prior) - len(fits))
    return aligned, record


def calibrate(prior: np.ndarray, sparse: list[tuple[np.ndarray, np.ndarray] | None],
              moving: np.ndarray | None = None, min_points: int = 10) -> dict:
    """s = mean_i median(D_prior / D_sparse) over frames with at least ``min_points`` static points."""
    per_frame = {}
    for i, (uv, d) in static_points(sparse, moving, min_points):
        per_frame[i] = float(np.median(sample_depth(prior[i], uv) / d))
    if not per_frame:
        raise UsageError("scale: no frame has enough sparse points to calibrate the scale; the cameras may have "
                         "too little translation (try `cameras=sfm`, or check the camera file)")
    values = np.array(list(per_frame.values()))
    s = float(values.mean())
    log.info("scale: s = %.4g from %d frames (per-frame spread %.1f%%)", s, len(values), 100 * values.std() / s)
    return {"scale": s, "per_frame": {str(k): v for k, v in per_frame.items()}, "frames_used": len(per_frame)}


CHAIN_HOPS = 8
"""At most this many flow fields are chained into one track when a frame's widest flow pair has too little parallax."""
MIN_POINTS = 10
"""Triangulated points a frame needs to count in the calibration (calibrate's minimum)."""


def triangulated_points(flow_dir: Path, cams: Cameras, moving: np.ndarray | None) -> list:
    """Each frame's static pixels triangulated with the farthest frame joined to it by flow; where that
    pair's parallax leaves too few points (a slow camera, a long clip sampled densely), with a farther
    frame reached by chaining flow fields (:func:`_chained`)."""
    rng = np.random.default_rng(0)
    n = len(cams)
    out = []
    for i in range(n):
        entry, step = None, 0
        for k in (8, 6, 4, 2, 1):
            for j in (i + k, i - k):
                pair = load_flow(flow_dir, i, j) if 0 <= j < n else None
                if pair is not None:
                    flow, valid = pair
                    if moving is not None:
                        valid = valid & ~moving[i]
                    entry = triangulate_from_flow(flow, valid, cams.K[i], cams.world_from_cam[i], cams.K[j],
                                                  cams.world_from_cam[j], rng)
                    step = j - i
                    break
            if entry is not None:
                break
        if entry is not None and len(entry[1]) < MIN_POINTS:
            entry = _chained(flow_dir, cams, moving, i, step, np.random.default_rng((0, i))) or entry
        out.append(entry)
    return out


def _chained(flow_dir: Path, cams: Cameras, moving: np.ndarray | None, i: int, step: int,
             rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray] | None:
    """Frame i's static pixels followed through the flow fields i -> i + step -> i + 2 step -> ... (each
    sampled bilinearly where the track has got to; a track ends where a field is not valid or leaves the
    frame or meets a moving region) and triangulated with the farthest frame that gives MIN_POINTS points,
    or the frame that gives the most; None when no chain of two fields or more exists."""
    n = len(cams)
    first = load_flow(flow_dir, i, i + step)
    if first is None:
        return None
    flow, valid = first
    valid = valid & (~moving[i] if moving is not None else True)
    h, w = valid.shape
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    target = np.stack([xs, ys], axis=-1) + flow
    best = None
    j = i + step
    for _ in range(CHAIN_HOPS - 1):
        nxt = load_flow(flow_dir, j, j + step) if 0 <= j + step < n else None
        if nxt is None:
            break
        inside = (target[..., 0] >= 0) & (target[..., 0] <= w - 1) & (target[..., 1] >= 0) & (target[..., 1] <= h - 1)
        map_x, map_y = target[..., 0].astype(np.float32), target[..., 1].astype(np.float32)
        moved = cv2.remap(nxt[0], map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        ok = cv2.remap(nxt[1].astype(np.uint8), map_x, map_y, cv2.INTER_NEAREST,
                              borderMode=cv2.BORDER_CONSTANT, borderValue=0).astype(bool)
        if moving is not None:
            ok &= ~cv2.remap(moving[j].astype(np.uint8), map_x, map_y, cv2.INTER_NEAREST,
                                    borderMode=cv2.BORDER_CONSTANT, borderValue=1).astype(bool)
        valid = valid & inside & ok
        target = target + moved
        j += step
        entry = triangulate_from_flow(target - np.stack([xs, ys], axis=-1), valid, cams.K[i], cams.world_from_cam[i],
                                      cams.K[j], cams.world_from_cam[j], rng)
        if best is None or len(entry[1]) > len(best[1]):
            best = entry
        if len(entry[1]) >= MIN_POINTS * 10:
            break
    return best
