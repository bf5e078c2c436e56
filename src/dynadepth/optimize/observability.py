"""Which moving objects' distances the flow and cameras determine: trajectory triangulation per object.

A point moving at a constant velocity, seen along rays from cameras that translate, is fixed by the rays
alone: X(t) = P + t V = C_t + lambda_t r_t is linear in (P, V, lambda_t), 3 equations a frame for 6 + 1
unknowns, so frames i, i + 1, ..., i + 8 (the flow's gaps) over-determine it. Two things stop it: the
point does not move at a constant velocity (an acceleration, a bounce, an object carried with a wobbling
camera), and then the best line misses the rays by pixels; or the camera does not translate (a tripod, a
pan), and then the depths are free along a scale (the fit's covariance is unbounded). Either way L_prior
(constant velocity) has nothing right to pull the object towards, yet pulls; where neither holds, its
pull is towards the object's true distance.

:func:`observability_map` fits every moving pixel's track (a sample of each object's pixels) by weighted
least squares, rows scaled to pixels, and rates each connected object of each frame by the median fit
error (px) and the median standard deviation of its log depth for the flow's noise level (that of the
same fit on static pixels, where the truth is V = 0 and the fit still frees it). Both under their bounds:
observable (1), else not (0). Static pixels are 1.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from dynadepth.optimize.inputs import ClipInputs

log = logging.getLogger(__name__)

FIT_ERROR_PX = 0.5
"""Largest median error (px) of an object's constant-velocity fit for it to count as observable (or 3x the
static pixels' own fit error, where the flow is noisier)."""

LOG_DEPTH_STD = 0.5
"""Largest median standard deviation of an object's triangulated log depth, at the flow's noise level (at
least 0.1 px), for it to count as observable."""

SAMPLE = 256
"""Pixels of each object (and of each frame's static scene) fitted."""

MIN_OBSERVATIONS = 5
"""Frames a track must be seen in: three fit it exactly, with no error left to judge; four leave two degrees
of freedom, and a swerving cube's fit came within the bound there (0.27 px)."""


@dataclass
class TrackFit:
    """Constant-velocity fits of P tracks."""

    depth: np.ndarray  # (P, T) triangulated depth along each observation's ray (camera z)
    error_px: np.ndarray  # (P,) root-mean-square distance of the fitted line from the rays, in pixels
    log_depth_std: np.ndarray  # (P,) standard deviation of the mean log depth for 1 px of noise a ray


def fit_tracks(uv: np.ndarray, times: np.ndarray, seen: np.ndarray, K: np.ndarray,
               world_from_cam: np.ndarray) -> TrackFit:
    """Fit X(t) = P + t V to P tracks: ``uv`` (P, T, 2) pixel positions at ``times`` (T,) in frames,
    ``seen`` (P, T) which observations exist, ``K`` (T, 3, 3) and ``world_from_cam`` (T, 4, 4) their
    cameras. A track seen fewer than MIN_OBSERVATIONS times gets an infinite error."""
    P, T = seen.shape
    rays = np.stack([(uv[..., 0] - K[None, :, 0, 2]) / K[None, :, 0, 0],
                     (uv[..., 1] - K[None, :, 1, 2]) / K[None, :, 1, 1], np.ones((P, T))], -1)  # camera, z = 1
    rays = np.einsum("tij,ptj->pti", world_from_cam[:, :3, :3], rays)
    centres = world_from_cam[:, :3, 3]
    unknowns = 6 + T
    A = np.zeros((P, T, 3, unknowns))
    A[:, :, :, :3] = np.eye(3)
    A[:, :, :, 3:6] = times[None, :, None, None] * np.eye(3)
    for t in range(T):
        A[:, t, :, 6 + t] = -rays[:, t]
    A = A.reshape(P, 3 * T, unknowns)
    b = np.broadcast_to(centres[None], (P, T, 3)).reshape(P, 3 * T)
    focal = K[:, 0, 0]

    # an unseen observation's depth has no row: a unit row of its own holds it at 0
    held = np.zeros((P, T, unknowns))
    held[:, np.arange(T), 6 + np.arange(T)] = ~seen

    def solve(row_weight: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The least-squares solution (the smallest one where a scale is free) and its covariance for unit
        noise a row, by SVD: a free scale shows as a vanishing singular value and a huge spread."""
        Aw = np.concatenate([A * row_weight[..., None], held], 1)
        bw = np.concatenate([b * row_weight, np.zeros((P, T))], 1)
        u, sv, vt = np.linalg.svd(Aw, full_matrices=False)
        top = sv[:, :1]
        inverse = np.where(sv > 1e-12 * top, 1 / np.maximum(sv, 1e-300), 0.0)
        x = np.einsum("pji,pj,pkj,pk->pi", vt, inverse, u, bw)
        spread = 1 / np.maximum(sv, 1e-15 * top) ** 2
        return x, np.einsum("pji,pj,pjk->pik", vt, spread, vt)

    rows_seen = np.repeat(seen.astype(float), 3, axis=1)
    first, _ = solve(rows_seen)
    # rays that meet only at or behind the cameras (cameras that stand still: the smallest solution puts
    # every point at the camera) fix no depth
    nearest = np.where(seen, first[:, 6:], np.inf).min(1)
    free = nearest <= 1e-9 * (1 + np.abs(centres).max())
    depth = np.where(free[:, None], 1.0, np.abs(first[:, 6:]))
    depth = np.maximum(depth, 0.1 * np.median(depth, axis=1, keepdims=True) + 1e-9)
    weight = rows_seen * np.repeat(focal[None] / depth, 3, axis=1)  # a row's unit: one pixel at its depth
    x, covariance = solve(weight)
    residual = (np.einsum("prc,pc->pr", A, x) - b) * weight
    count = seen.sum(1)
    dof = np.maximum(3 * count - (6 + count), 1)
    error = np.sqrt((residual ** 2).sum(1) / dof)
    error[count < MIN_OBSERVATIONS] = np.inf
    fitted = np.maximum(np.abs(x[:, 6:]), 1e-9)
    J = np.zeros((P, unknowns))
    J[:, 6:] = seen / fitted / np.maximum(count, 1)[:, None]  # d mean(log depth) / d depths
    std = np.sqrt(np.abs(np.einsum("pi,pij,pj->p", J, covariance, J)))
    std[free] = np.inf
    return TrackFit(x[:, 6:], error, std)


def _tracks(inputs: ClipInputs, i: int, ys: np.ndarray, xs: np.ndarray, gaps: tuple[int, ...]):
    """The pixels (ys, xs) of frame i followed by the flow from i to i + k for every gap k: positions
    (P, T, 2), times (T,), seen (P, T) and the frames' indices."""
    positions = [np.stack([xs, ys], 1).astype(np.float64)]
    seen = [np.ones(len(ys), bool)]
    frames = [i]
    for k in gaps:
        if (i, i + k) not in inputs.flows:
            continue
        flow = inputs.flows[(i, i + k)].cpu().numpy()
        valid = inputs.valid[(i, i + k)].cpu().numpy()
        positions.append(positions[0] + flow[ys, xs])
        seen.append(valid[ys, xs])
        frames.append(i + k)
    return np.stack(positions, 1), np.array(frames, float) - i, np.stack(seen, 1), frames


def observability_map(inputs: ClipInputs, moving: np.ndarray, gaps: tuple[int, ...] = (1, 2, 4, 6, 8),
                      seed: int = 0, min_pixels: int = 20) -> np.ndarray:
    """(N, H, W) float32: 1 on static pixels and on the moving objects (connected regions of ``moving``,
    (N, H, W) bool) whose constant-velocity fit is within FIT_ERROR_PX and LOG_DEPTH_STD, 0 on the others.
    A frame too near the clip's end for MIN_OBSERVATIONS takes the last rated frame's map."""
    rng = np.random.default_rng(seed)
    K = inputs.K.cpu().double().numpy()
    poses = inputs.world_from_cam.cpu().double().numpy()
    out = np.ones(moving.shape, np.float32)
    rated = -1
    counts = [0, 0]
    for i in range(len(moving)):
        if not moving[i].any():
            continue
        if sum((i, i + k) in inputs.flows for k in gaps) + 1 < MIN_OBSERVATIONS:
            if rated >= 0:
                out[i][moving[i]] = out[rated][moving[i]]
            continue
        rated = i
        ys, xs = np.nonzero(~moving[i])
        pick = rng.choice(len(ys), min(SAMPLE, len(ys)), replace=False)
        uv, times, seen, frames = _tracks(inputs, i, ys[pick], xs[pick], gaps)
        static = fit_tracks(uv, times, seen, K[frames], poses[frames])
        finite = static.error_px[np.isfinite(static.error_px)]
        noise = float(np.median(finite)) if len(finite) else 0.0
        error_bound = max(FIT_ERROR_PX, 3 * noise)
        labels, objects = ndimage.label(moving[i])
        for o in range(1, objects + 1):
            ys, xs = np.nonzero(labels == o)
            if len(ys) < min_pixels:
                out[i][labels == o] = 0.0
                continue
            pick = rng.choice(len(ys), min(SAMPLE, len(ys)), replace=False)
            uv, times, seen, frames = _tracks(inputs, i, ys[pick], xs[pick], gaps)
            fit = fit_tracks(uv, times, seen, K[frames], poses[frames])
            error = float(np.median(fit.error_px))
            std = float(np.median(fit.log_depth_std)) * max(noise, 0.1)
            observable = error <= error_bound and std <= LOG_DEPTH_STD
            out[i][labels == o] = float(observable)
            counts[observable] += 1
            log.debug("observability: frame %d object %d (%d px): fit %.3f px, log-depth std %.4f: %s", i, o,
                      len(ys), error, std, "observable" if observable else "not observable")
    log.info("observability: %d of %d moving objects' distances fixed by the flow and cameras (frame by frame)",
             counts[1], sum(counts))
    return out


__all__ = ["TrackFit", "fit_tracks", "observability_map"]
