"""Focal self-calibration from the flow: one focal length for the clip (principal point at the centre,
square pixels) when no ``--intrinsics`` are given. The masks stage's parallax test and SfM's starting
guess both take it from here; rotating cameras measure theirs from homographies instead
(:func:`dynadepth.prepare.camera_motion.rotation_focal`)."""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np

from dynadepth.io.flow_files import load_flow
from dynadepth.prepare.cameras import intrinsics_matrix

log = logging.getLogger(__name__)


def estimate_focal(flow_dir: Path, n: int, size: tuple[int, int], masks: np.ndarray | None,
                   gaps: tuple[int, ...], seed: int = 0) -> float | None:
    """Self-calibrate one focal length (principal point at the centre, square pixels) from the flow.

    Fundamental matrices are fitted by RANSAC to the static pixels' flow of wide pairs; the focal
    length f is the one that makes K^T F K most like an essential matrix (two equal singular values),
    in the median over pairs. COLMAP's default guess (1.2 x the longest side) can be far enough off for
    short video baselines that the mapper fails; this start lands within a few percent.
    """
    height, width = size
    rng = np.random.default_rng(seed)
    ys, xs = np.mgrid[0:height, 0:width]
    p = np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.float64)
    wide = [k for k in gaps if k >= 4] or [max(gaps)]  # short gaps have too little parallax
    fundamentals = []
    for k in wide:
        for i in range(0, n - k):
            pair = load_flow(flow_dir, i, i + k)
            if pair is None:
                continue
            flow, valid = pair
            keep = valid if masks is None else valid & ~masks[i]
            idx = np.flatnonzero(keep.ravel())
            if len(idx) < 100:
                continue
            idx = rng.choice(idx, size=min(3000, len(idx)), replace=False)
            F, _ = cv2.findFundamentalMat(p[idx], p[idx] + flow.reshape(-1, 2)[idx], cv2.FM_RANSAC, 0.5, 0.999)
            if F is not None and F.shape == (3, 3):
                fundamentals.append(F)
    if len(fundamentals) < 3:
        log.warning("sfm: too few wide pairs to self-calibrate the focal length; COLMAP's default guess is used")
        return None
    candidates = np.geomspace(0.3, 3.0, 240) * max(height, width)
    cx, cy = (width - 1) / 2, (height - 1) / 2
    costs = []
    for f in candidates:
        K = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1]])
        s = np.linalg.svd(np.einsum("ji,njk,kl->nil", K, np.array(fundamentals), K), compute_uv=False)
        costs.append((s[:, 0] - s[:, 1]) / (s[:, 0] + s[:, 1]))
    # Each pair's best focal length, then the median over pairs: single pairs are often ill-conditioned
    # (forward motion, little parallax) but rarely in the same direction.
    focal = float(np.median(candidates[np.argmin(np.array(costs), axis=0)]))
    log.info("sfm: self-calibrated focal length %.1f px (%.0f degrees horizontal field of view) from %d pairs",
             focal, np.degrees(2 * np.arctan(width / 2 / focal)), len(fundamentals))
    return focal


def self_calibrated(flow_dir: Path, names: list[str], size: tuple[int, int], gaps: tuple[int, ...],
                    masks: np.ndarray | None) -> np.ndarray | None:
    """Intrinsics from :func:`estimate_focal` (principal point at the centre), or None."""
    focal = estimate_focal(flow_dir, len(names), size, masks, gaps)
    if focal is None:
        return None
    return intrinsics_matrix(focal, focal, (size[1] - 1) / 2, (size[0] - 1) / 2)
