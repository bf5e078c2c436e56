"""The simulated single-frame depth prior: a stand-in for a monocular depth network's output.

Synthetic scenes come with a prior, so that the method can be measured against exact ground truth without
any network's weights: a prior that makes the mistakes such networks make, seeded and documented. It is always labelled
"simulated" (meta.json, file names, logs). Applied to ground-truth depth D, in this order:

1. each moving object's depth is scaled by its own factor f, drawn in ``object_scale_range`` with
   |f - 1| >= ``object_scale_min_error`` and drifting slowly (a single-frame network misjudges how far
   a moving object is); after the steps below the object's median depth ratio is set back to exactly f;
2. a smooth multiplicative distortion exp(spatial_amplitude * n(x, t)) (amplitude 0.3), with n a
   low-frequency field normalised to zero mean and unit variance in every frame (a few plane waves of
   2-4 cycles across the image) whose phases drift;
3. to disparity 1/D, then a per-frame affine error a_i d + b_i with a_i ~ 1 + N(0, affine_scale_std),
   b_i ~ N(0, affine_shift_std * median disparity), independent from frame to frame (flicker);
4. a Gaussian blur of disparity (sigma ``edge_blur_sigma`` px), which smears depth edges;
5. per-pixel multiplicative noise (1 + N(0, noise_std)); disparity kept positive; back to depth.

``strength`` scales every error magnitude at once (0: the prior equals ground truth).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
from scipy.ndimage import gaussian_filter


@dataclass
class PriorConfig:
    """Parameters of the simulated prior's error model (defaults documented in README.md)."""

    strength: float = 1.0
    """Multiplies every error magnitude below (log-factors for the multiplicative ones)."""
    affine_scale_std: float = 0.1
    """Std of the per-frame disparity gain a_i around 1."""
    affine_shift_std: float = 0.05
    """Std of the per-frame disparity offset b_i, in units of the frame's median disparity."""
    spatial_amplitude: float = 0.3
    """Amplitude of the smooth log-depth distortion field n (unit variance). A first choice of 0.15 put the
    prior's static-region L1 rel at 0.14-0.16, below the 0.2-0.6 that a real network shows; 0.3 puts it at 0.25-0.3."""
    spatial_cycles: tuple[float, float] = (2.0, 4.0)
    """Range of the distortion's spatial frequency, in cycles across the image."""
    spatial_waves: int = 4
    """Number of plane waves summed into n."""
    spatial_drift: float = 0.01
    """Phase drift of each wave, in cycles per frame (slow: the distortion wanders over time)."""
    object_scale_range: tuple[float, float] = (0.7, 1.4)
    """Range of each moving object's depth factor."""
    object_scale_min_error: float = 0.22
    """Each object's factor f is drawn with |f - 1| >= this: the network is clearly wrong about it."""
    object_drift: float = 0.05
    """Amplitude of the slow drift of each object's log depth factor."""
    edge_blur_sigma: float = 1.5
    """Gaussian blur of disparity, in pixels."""
    noise_std: float = 0.02
    """Per-pixel multiplicative disparity noise."""

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}


def _draw_log_factor(rng: np.random.Generator, lo: float, hi: float, min_error: float) -> float:
    """log f, f uniform on [lo, 1 - min_error] U [1 + min_error, hi]: |f - 1| >= min_error."""
    low_band = (lo, min(1.0 - min_error, hi))
    high_band = (max(1.0 + min_error, lo), hi)
    widths = np.array([max(low_band[1] - low_band[0], 0.0), max(high_band[1] - high_band[0], 0.0)])
    if widths.sum() <= 0:
        return math.log(rng.uniform(lo, hi))
    band = low_band if rng.uniform() * widths.sum() < widths[0] else high_band
    return math.log(rng.uniform(*band))


def simulate_prior(depth: np.ndarray, object_index: np.ndarray, moving: np.ndarray, seed: int,
                   config: PriorConfig | None = None) -> tuple[np.ndarray, dict]:
    """Simulate a single-frame network's depth for a clip.

    Args:
        depth: (N, H, W) ground-truth z-depth.
        object_index: (N, H, W) int object index per pixel (-1: none).
        moving: (num_objects,) bool, which objects move.
        seed: seeds every random draw.
        config: the error model; defaults as documented.

    Returns:
        prior (N, H, W) float32 positive depth, and the per-frame parameters drawn (for meta.json).
    """
    config = config or PriorConfig()
    k = config.strength
    rng = np.random.default_rng([seed, 0x5EED])
    frames, height, width = depth.shape

    lo, hi = config.object_scale_range
    moving_ids = np.flatnonzero(moving)
    # the base factor leaves room for the drift, so that the factor stays inside [lo, hi] without clipping
    margin = math.exp(config.object_drift)
    object_base = {int(o): _draw_log_factor(rng, lo * margin, hi / margin, config.object_scale_min_error)
                   for o in moving_ids}
    object_period = {int(o): rng.uniform(0.5, 1.5) * max(frames, 8) for o in moving_ids}
    object_phase = {int(o): rng.uniform(0, 2 * math.pi) for o in moving_ids}

    waves = config.spatial_waves
    angle = rng.uniform(0, 2 * math.pi, waves)
    cycles = rng.uniform(*config.spatial_cycles, waves)
    phase0 = rng.uniform(0, 2 * math.pi, waves)
    drift = rng.choice([-1.0, 1.0], waves) * config.spatial_drift * rng.uniform(0.5, 1.0, waves)
    v, u = np.mgrid[0:height, 0:width]
    un, vn = u / width, v / height

    gains: np.ndarray = np.maximum(1.0 + k * config.affine_scale_std * rng.standard_normal(int(frames)), 0.3)
    shifts: np.ndarray = k * config.affine_shift_std * rng.standard_normal(int(frames))

    prior = np.empty_like(depth, dtype=np.float32)
    factors: dict[str, list[float]] = {name: [] for name in map(str, moving_ids)}
    for i in range(frames):
        log_depth = np.log(depth[i])
        for o in moving_ids:
            sel = object_index[i] == o
            log_factor = object_base[int(o)] + config.object_drift * math.sin(
                2 * math.pi * i / object_period[int(o)] + object_phase[int(o)])
            log_factor = float(np.clip(log_factor, math.log(lo), math.log(hi)))
            factors[str(o)].append(math.exp(k * log_factor))
            log_depth[sel] += k * log_factor
        field = np.zeros((height, width))
        for w in range(waves):
            field += np.cos(2 * math.pi * cycles[w] * (math.cos(angle[w]) * un + math.sin(angle[w]) * vn)
                            + phase0[w] + 2 * math.pi * drift[w] * i)
        field = (field - field.mean()) / max(float(field.std()), 1e-12)  # exactly unit variance per frame
        log_depth += k * config.spatial_amplitude * field
        disparity = np.exp(-log_depth)
        median = float(np.median(disparity))
        disparity = gains[i] * disparity + shifts[i] * median
        if config.edge_blur_sigma > 0 and k > 0:
            disparity = gaussian_filter(disparity, config.edge_blur_sigma * min(k, 1.0), mode="nearest")
        disparity *= 1.0 + k * config.noise_std * rng.standard_normal((height, width))
        disparity = np.maximum(disparity, 0.05 * median)
        frame_prior = 1.0 / disparity
        for o in moving_ids:  # the object is misjudged by its factor, whatever the other errors did there
            sel = object_index[i] == o
            if np.any(sel):
                frame_prior[sel] *= factors[str(o)][-1] / float(np.median(frame_prior[sel] / depth[i][sel]))
        prior[i] = frame_prior.astype(np.float32)

    info = {"label": "simulated", "seed": seed, "config": config.to_dict(),
            "disparity_gain": gains.tolist(), "disparity_shift_over_median": shifts.tolist(),
            "object_depth_factor": factors}
    return prior, info
