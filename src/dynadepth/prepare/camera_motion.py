"""What the camera does, and what in the frame is not part of the scene (the masks stage's second job).

**Overlays** (:func:`detect_overlay`): logos, timestamps, subtitles and black borders are burnt into
the image, so they keep zero flow and the same colour while the camera moves; they fit no static 3D
point. A pixel is an overlay when, over the pairs of one flow gap in which the camera clearly moves, its
flow stays below half a pixel in at least OVERLAY_STILL of them (the gap where that share is highest:
long gaps smear a small overlay's flow) and its colour stays within OVERLAY_STEADY of its median over
the clip; near-black steady regions touching the border (letterbox and pillarbox bars)
count too. Subjects a pan follows keep a small flow but not a fixed appearance, so they are not taken.
``--overlay-mask FILE`` gives the mask instead (one image, white = overlay), ``none`` turns it off.

**Camera motion** (:func:`classify_camera_motion`): for wide frame pairs the static pixels' flow is
fitted with a homography (a camera turning about its centre, or a plane) and with a fundamental matrix,
and the two are compared by Torr's GRIC (geometric robust information criterion: the robust residual
cost plus a penalty for the model's dimension and parameters). The clip is ``static`` when the flow
itself is below half a pixel in most pairs, ``rotating`` when the parallax left over by the homography,
accumulated over the clip, stays below LOW_PARALLAX_DEG where the homography wins in most pairs (a
dominant plane seen by a translating camera also favours the homography, with more parallax left), or
below VERY_LOW_PARALLAX_DEG where it does not; else ``translating``.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import cv2
import numpy as np
from scipy import ndimage

from dynadepth.io.errors import MissingInput
from dynadepth.io.flow_files import load_flow, pair_path, require_flow
from dynadepth.io.images import read_user_mask
from dynadepth.prepare.cameras import intrinsics_matrix
from dynadepth.prepare.masks import sampson_distance

log = logging.getLogger(__name__)

KINDS = ("translating", "rotating", "static")

RECORD_FILE = "camera_motion.json"
"""WS/masks/camera_motion.json: the camera-motion class with its evidence, and how overlays were found."""


def camera_motion_record(masks_dir: Path) -> dict:
    """The masks stage's camera-motion record in ``masks_dir`` ({"kind": "translating"} for a workspace
    without one)."""
    path = masks_dir / RECORD_FILE
    return json.loads(path.read_text()) if path.is_file() else {"camera_motion": {"kind": "translating"}}

OVERLAY_STILL = 0.85
"""Share of the camera-moving pairs in which an overlay pixel's flow stays below half a pixel."""

OVERLAY_STEADY = 16.0
"""Largest colour deviation (8-bit levels, 90th percentile over the frames) from the pixel's median."""

LOW_PARALLAX_DEG = 1.0
"""Parallax (degrees over the whole clip) below which a clip whose pairs a homography explains best is
treated as rotating. A homography also wins where one plane fills most of the frame while the camera
translates (the synthetic cube and walker scenes: their walls), so the parallax the homography leaves
decides too. The measure (the leftover's 90th percentile, per frame of gap, times the clip's length,
over the focal length) is rough; with exact flow, 32 frames: the pan 0.0, the near-pan 0.7, traffic 0.7
(the fundamental matrix wins), walker 1.5, room 4.4, cube 4.7 degrees; with DIS from the mp4, 48 frames:
the pan 0.3, the near-pan 0.4, the room 3.9; the TUM desk 3.0 (and no homography win)."""

VERY_LOW_PARALLAX_DEG = 0.5
"""Below this the clip is treated as rotating whichever model wins: SfM cannot start from so little."""


def _pairs(flow_dir: Path, n: int, gaps: tuple[int, ...], most: int = 40, widest: bool = True) -> list[tuple[int, int]]:
    """Up to ``most`` evenly spread pairs (i, i + k) of the widest gap <= 8 that has flow (``widest``), or
    of every such gap."""
    chosen = []
    for k in sorted((g for g in gaps if g <= 8), reverse=True) or sorted(gaps, reverse=True):
        pairs = [(i, i + k) for i in range(n - k) if pair_path(flow_dir, i, i + k).is_file()]
        if pairs:
            picks = np.unique(np.linspace(0, len(pairs) - 1, min(most, len(pairs))).round().astype(int))
            chosen += [pairs[p] for p in picks]
            if widest:
                break
    return chosen


def detect_overlay(frames: np.ndarray, flow_dir: Path, gaps: tuple[int, ...]) -> tuple[np.ndarray, dict]:
    """(H, W) bool mask of burnt-in overlays and a record of how it was found (see the module's text)."""
    n, h, w = frames.shape[:3]
    pairs = _pairs(flow_dir, n, gaps, most=24, widest=False)
    # Per gap: the share of its camera-moving pairs in which each pixel's flow stays still. Long gaps'
    # large displacements smear the flow across a small overlay's edges, so the best gap decides.
    counts: dict[int, list] = {}
    for i, j in pairs:
        flow, _ = require_flow(flow_dir, i, j)
        magnitude = np.linalg.norm(flow, axis=2)
        if np.median(magnitude) < 2.0:  # the camera barely moves here: zero flow says nothing
            continue
        entry = counts.setdefault(j - i, [np.zeros((h, w)), 0])
        entry[0] += magnitude < 0.5
        entry[1] += 1
    moving_pairs = sum(c for _, c in counts.values())
    usable = [s / c for s, c in counts.values() if c >= 3]
    still = np.max(usable, axis=0) if usable else np.zeros((h, w))
    record = {"method": "auto", "camera_moving_pairs": moving_pairs, "pairs": len(pairs)}
    if not usable or moving_pairs < max(3, 0.3 * len(pairs)):
        log.info("overlays: the camera moves too little to tell overlays from the scene; none marked")
        return np.zeros((h, w), bool), record | {"fraction": 0.0}
    picks = np.unique(np.linspace(0, n - 1, min(n, 48)).round().astype(int))
    sample = frames[picks].astype(np.float32)
    deviation = np.percentile(np.abs(sample - np.median(sample, axis=0)).max(axis=3), 90, axis=0)
    steady = deviation <= OVERLAY_STEADY
    overlay = steady & (still >= OVERLAY_STILL)
    dark = steady & (np.median(sample, axis=0).max(axis=2) < 20)
    labels, count = ndimage.label(dark)
    if count:
        edge = np.unique(np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]]))
        overlay |= np.isin(labels, edge[edge > 0])  # letterbox / pillarbox bars
    overlay = _clean_overlay(overlay)
    record["fraction"] = float(overlay.mean())
    log.info("overlays: %.2f%% of the frame is a burnt-in overlay (fixed in the image, zero flow)",
             100 * overlay.mean())
    return overlay, record


OVERLAY_HOLE = 0.02
"""Largest hole (share of the frame) inside an overlay that is filled as part of it: the inside of a
letter or a logo's frame, not the picture inside black bars on all four sides (an undistorted frame's
border)."""


def _clean_overlay(mask: np.ndarray) -> np.ndarray:
    """Close the gaps between letters, fill enclosed holes up to OVERLAY_HOLE of the frame, drop specks,
    grow by 2 px (compression halos and the flow's smearing across the overlay's edges)."""
    h, w = mask.shape
    m = cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_CLOSE, np.ones((5, 5), np.uint8)).astype(bool)
    holes, count = ndimage.label(ndimage.binary_fill_holes(m) & ~m)
    if count:
        m |= np.isin(holes, 1 + np.flatnonzero(np.bincount(holes.ravel())[1:] <= OVERLAY_HOLE * h * w))
    labels, count = ndimage.label(m)
    if count:
        areas = ndimage.sum(m, labels, np.arange(1, count + 1))
        m = np.isin(labels, 1 + np.flatnonzero(areas >= max(12, 2e-4 * h * w)))
    return cv2.dilate(m.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)


def read_overlay_mask(path: Path, size: tuple[int, int]) -> np.ndarray:
    """``--overlay-mask FILE``: one image for the whole clip, white = overlay, resized to the working size."""
    if not path.is_file():
        raise MissingInput(f"`overlay_mask={path}`: no such file (one image, white where a logo, timestamp "
                                "or border covers the frame; or 'auto' / 'none')")
    return read_user_mask(path, size, "white = overlay")


# -- camera motion ----------------------------------------------------------------------------------


def centred_K(f: float, size: tuple[int, int]) -> np.ndarray:
    h, w = size
    return intrinsics_matrix(f, f, (w - 1) / 2, (h - 1) / 2)


def nearest_rotation(M: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(M)
    return U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt


def rotation_focal(homographies: list[np.ndarray], size: tuple[int, int]) -> float | None:
    """The focal length (px, principal point at the centre) that makes K^-1 H K most like a rotation,
    the median of the pairs' own best; None when no pair turns enough to tell (under ~1 degree)."""
    h, w = size
    candidates = np.geomspace(0.25, 6.0, 300) * max(h, w)
    best = []
    for H in homographies:
        costs = []
        for f in candidates:
            K = centred_K(f, size)
            M = np.linalg.inv(K) @ H @ K
            det = np.linalg.det(M)
            if det <= 0:
                costs.append(np.inf)
                continue
            s = np.linalg.svd(M / np.cbrt(det), compute_uv=False)
            costs.append((s[0] - s[2]) / (s[0] + s[2]))
        costs_array = np.array(costs)
        k = int(np.argmin(costs_array))
        turn = np.degrees(np.arccos(np.clip((np.trace(nearest_rotation(
            np.linalg.inv(centred_K(candidates[k], size)) @ H @ centred_K(candidates[k], size))) - 1) / 2, -1, 1)))
        finite = costs_array[np.isfinite(costs_array)]
        if turn > 1.0 and 0 < k < len(candidates) - 1 and costs_array[k] < 0.5 * np.median(finite):
            best.append(candidates[k])
    if len(best) < 3:
        return None
    return float(np.median(best))


def gric(squared: np.ndarray, sigma: float, d: int, k: int, r: int = 4) -> float:
    """Torr's GRIC of a model of dimension ``d`` with ``k`` parameters, from squared residuals (px^2)."""
    n = len(squared)
    rho = np.minimum(squared / sigma ** 2, 2.0 * (r - d))
    return float(rho.sum() + np.log(r) * d * n + np.log(r * n) * k)


def static_correspondences(flow_dir: Path, i: int, j: int, masks: np.ndarray | None, rng: np.random.Generator,
                           count: int = 2000) -> tuple[np.ndarray, np.ndarray] | None:
    """Up to ``count`` random static pixels p of frame i (outside the masks, flow valid) and p + flow."""
    pair = load_flow(flow_dir, i, j)
    if pair is None:
        return None
    flow, valid = pair
    keep = valid if masks is None else valid & ~masks[i]
    idx = np.flatnonzero(keep.ravel())
    if len(idx) < 50:
        return None
    idx = rng.choice(idx, size=min(count, len(idx)), replace=False)
    w = valid.shape[1]
    p = np.stack([idx % w, idx // w], axis=1).astype(np.float64)
    return p, p + flow.reshape(-1, 2)[idx].astype(np.float64)


def classify_camera_motion(flow_dir: Path, n: int, size: tuple[int, int], masks: np.ndarray | None,
                           gaps: tuple[int, ...], seed: int = 0) -> dict:
    """``{"kind": translating | rotating | static, ...}`` with the evidence (see the module's text)."""
    rng = np.random.default_rng(seed)
    h, w = size
    threshold = max(0.5, 0.003 * max(h, w))
    pairs = _pairs(flow_dir, n, gaps, most=30)
    votes, still, leftover, homographies, used = 0, 0, [], [], []
    for i, j in pairs:
        corr = static_correspondences(flow_dir, i, j, masks, rng)
        if corr is None:
            continue
        p, q = corr
        magnitude = np.linalg.norm(q - p, axis=1)
        if np.median(magnitude) < 0.5:
            still += 1
            continue
        if np.median(magnitude) > 2.0:  # an overlay the masks missed fits a fundamental matrix, not the turn
            p, q = p[magnitude >= 0.5], q[magnitude >= 0.5]
        H, _ = cv2.findHomography(p, q, cv2.RANSAC, threshold)
        F, f_inliers = cv2.findFundamentalMat(p, q, cv2.FM_RANSAC, threshold, 0.999)
        if H is None or F is None or F.shape != (3, 3):
            continue
        e_h = np.linalg.norm(cv2.perspectiveTransform(p[None], H)[0] - q, axis=1)
        e_f = sampson_distance(F, p, q)
        sigma = max(0.1, 1.4826 * float(np.median(e_f)))
        if gric(e_h ** 2 / 2, sigma, 2, 8) < gric(e_f ** 2, sigma, 3, 7):
            votes += 1
        inliers = f_inliers.ravel().astype(bool)
        leftover.append(float(np.percentile(e_h[inliers], 90)) / (j - i))
        homographies.append(H)
        used.append((i, j))
    judged = len(used)
    record = {"pairs": len(pairs), "still_pairs": still, "homography_wins": votes, "judged_pairs": judged}
    if still >= 0.7 * max(1, still + judged):
        return record | {"kind": "static"}
    if not judged:
        log.warning("camera motion: no frame pair with enough static flow to judge; assuming a translating camera")
        return record | {"kind": "translating"}
    wins = votes >= 0.5 * judged
    focal = rotation_focal(homographies, size) if wins else None
    f = focal if focal is not None else 1.2 * max(h, w)
    parallax = float(np.degrees(np.median(leftover) * (n - 1) / f))
    low = parallax < LOW_PARALLAX_DEG if wins else parallax < VERY_LOW_PARALLAX_DEG
    kind = "rotating" if low else "translating"
    return record | {"kind": kind, "parallax_deg": parallax, "homography_focal": focal,
                     "parallax_px": float(np.median(leftover) * (n - 1))}
