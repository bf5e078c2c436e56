"""The masks stage's algorithms: where things move, WS/masks/frame_0001.png (255 = moving, 0 = static).

From ``--masks DIR`` when given (any image per frame, white = moving; resized to the working size),
otherwise an automatic motion segmentation from the optical flow and the epipolar geometry: for each
frame the dominant camera motion is fitted to its flow towards neighbouring frames (a fundamental matrix
by RANSAC, or a homography when the camera mostly rotates), and pixels whose flow disagrees with it are
marked, cleaned and dilated. Burnt-in overlays (logos, borders: :mod:`dynadepth.prepare.camera_motion`)
are merged into every frame's mask and kept apart in WS/masks/overlay.png. Once SfM poses exist the
masks are refined with the known epipolar geometry (:func:`refine_with_cameras`). The masks keep moving
content out of SfM's features and, with ``--static-mask``, feed L_static.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import cv2
import numpy as np

from dynadepth.geometry import np_pixel_rays
from dynadepth.io.errors import FormatError, MissingInput
from dynadepth.io.flow_files import require_flow
from dynadepth.io.images import MASK_SUFFIXES, read_mask, read_user_mask, write_image
from dynadepth.prepare.flow import vector_length
from dynadepth.prepare.workspace import cameras_path

log = logging.getLogger(__name__)


def read_user_masks(folder: Path, names: list[str], source_indices: list[int], size: tuple[int, int]) -> np.ndarray:
    """Masks from a user folder, one image per frame: by frame name, else by position in sorted order."""
    if not folder.is_dir():
        raise MissingInput(f"`masks={folder}`: no such folder (one mask image per frame, white = moving)")
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in MASK_SUFFIXES)
    by_stem = {p.stem: p for p in files}
    chosen = []
    for k, name in enumerate(names):
        if name in by_stem:
            chosen.append(by_stem[name])
        elif len(files) > source_indices[k]:
            chosen.append(files[source_indices[k]])
        else:
            raise FormatError(folder, f"no mask for frame {name} ({len(files)} mask files)",
                              "give one mask per input frame, named like the frames or in the same order")
    return np.stack([read_user_mask(path, size, "white = moving") for path in chosen])


def _partners(i: int, n: int, gaps: tuple[int, ...], folder: Path) -> list[int]:
    out = []
    for k in (4, 2, 8, 1):
        for j in (i + k, i - k):
            if k in gaps and 0 <= j < n and (folder / f"{i:04d}_{j:04d}.npz").is_file():
                out.append(j)
    return out[:2]


def sampson_distance(F: np.ndarray, p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """First-order geometric distance (pixels) of correspondences p -> q to the epipolar geometry F."""
    ph = np.concatenate([p, np.ones((len(p), 1))], axis=1)
    qh = np.concatenate([q, np.ones((len(q), 1))], axis=1)
    Fp, Ftq = ph @ F.T, qh @ F
    num = np.sum(qh * Fp, axis=1)
    den = Fp[:, 0] ** 2 + Fp[:, 1] ** 2 + Ftq[:, 0] ** 2 + Ftq[:, 1] ** 2
    return np.abs(num) / np.sqrt(np.maximum(den, 1e-12))


def residual_to_camera_motion(flow: np.ndarray, valid: np.ndarray, rng: np.random.Generator,
                              F: np.ndarray | None = None) -> np.ndarray:
    """(H, W) pixels of disagreement between the flow and the dominant (or the given) camera motion."""
    h, w = flow.shape[:2]
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    p = np.stack([xs.ravel(), ys.ravel()], axis=1)
    q = p + flow.reshape(-1, 2).astype(np.float64)
    if F is not None:
        return sampson_distance(F, p, q).reshape(h, w)
    idx = np.flatnonzero(valid.ravel())
    if len(idx) < 50:
        return np.zeros((h, w))
    idx = rng.choice(idx, size=min(len(idx), 4000), replace=False)
    threshold = max(0.5, 0.003 * max(h, w))
    H, h_inliers = cv2.findHomography(p[idx], q[idx], cv2.RANSAC, threshold)
    F_fit, f_inliers = cv2.findFundamentalMat(p[idx], q[idx], cv2.FM_RANSAC, threshold, 0.999)
    n_h = int(h_inliers.sum()) if h_inliers is not None else 0
    n_f = int(f_inliers.sum()) if f_inliers is not None and F_fit is not None and F_fit.shape == (3, 3) else 0
    if H is not None and n_h >= 0.95 * n_f:  # the camera (mostly) rotates: a homography explains the flow
        mapped = cv2.perspectiveTransform(p[None], H)[0]
        return np.linalg.norm(mapped - q, axis=1).reshape(h, w)
    if n_f == 0:
        return np.zeros((h, w))
    return sampson_distance(F_fit[:3], p, q).reshape(h, w)


def parallax_residual(flow: np.ndarray, valid: np.ndarray, depth: np.ndarray, K: np.ndarray,
                      rng: np.random.Generator, pose: tuple[np.ndarray, np.ndarray] | None = None,
                      local_trend: bool = True) -> np.ndarray:
    """(H, W) disagreement of the flow with a static scene of the prior's depth, relative to the parallax.

    The relative camera motion (R, t) comes from ``pose`` (cam_j from cam_i) or from an essential matrix
    fitted to the flow by RANSAC; the prior depth's unknown scale is fitted robustly. Each pixel's
    residual is |x_flow - x_static| / (|x_static - x_infinity| + 1 px): the error of the flow's parallax
    relative to the parallax a static point would show. A wrong-but-smooth prior gives ~its relative
    error (0.2-0.3); things moving along their epipolar lines, which the epipolar test misses (toward the
    camera, away from it, or with it), give 1 or more.
    """
    h, w = flow.shape[:2]
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    p = np.stack([xs.ravel(), ys.ravel()], axis=1)
    q = p + flow.reshape(-1, 2).astype(np.float64)
    if pose is None:
        candidates = np.flatnonzero(valid.ravel())
        if len(candidates) < 50:
            return np.zeros((h, w))
        for _ in range(3):  # OpenCV's five-point solver can fail on a degenerate minimal sample: draw again
            idx = rng.choice(candidates, size=min(len(candidates), 4000), replace=False)
            try:
                E, inliers = cv2.findEssentialMat(p[idx], q[idx], K, cv2.RANSAC, 0.999, max(0.5, 0.003 * max(h, w)))
                break
            except cv2.error as exc:
                log.debug("essential matrix: %s; another sample", exc)
                E = None
        if E is None or E.shape != (3, 3):
            return np.zeros((h, w))
        _, R, t, _ = cv2.recoverPose(E, p[idx], q[idx], K, mask=inliers)
        t = t.ravel()
    else:
        R, t = pose
    rays = np_pixel_rays(p, K).T  # (3, HW), z = 1
    rotated = R @ rays
    z = depth.reshape(-1).astype(np.float64)

    def project(X: np.ndarray) -> np.ndarray:
        uvw = K @ X
        return (uvw[:2] / np.maximum(uvw[2:], 1e-9)).T

    at_infinity = project(rotated)
    keep = np.flatnonzero(valid.ravel())
    if len(keep) > 4000:
        keep = rng.choice(keep, size=4000, replace=False)

    def residual(scales: np.ndarray, idx: np.ndarray | slice) -> np.ndarray:
        """(S, P) residuals of the pixels ``idx`` at each of the prior's ``scales``, all scales at once."""
        X = rotated[:, idx][None] * (z[idx][None, None] * scales[:, None, None]) + t[:, None]  # (S, 3, P)
        uvw = K @ X
        static = uvw[:, :2] / np.maximum(uvw[:, 2:], 1e-9)  # (S, 2, P)
        static = np.swapaxes(static, -2, -1)  # (S, P, 2)
        return vector_length(q[idx] - static) / (vector_length(static - at_infinity[idx]) + 1.0)

    # The prior's scale relative to the translation's: a robust 1-D fit, coarse (steps of 12% over six
    # decades, on a quarter of the sample: it only finds the basin) then fine (steps of 1.1%, all of it).
    scales = np.geomspace(1e-3, 1e3, 121) * np.linalg.norm(t) / max(np.median(z), 1e-9)
    coarse = keep[:1000]
    best = scales[int(np.argmin(np.median(residual(scales, coarse), axis=1)))]
    fine = best * np.geomspace(0.8, 1.25, 41)
    scale = fine[int(np.argmin(np.median(residual(fine, keep), axis=1)))]
    if not local_trend:
        return residual(np.array([scale]), slice(None))[0].reshape(h, w)
    # The prior's errors are smooth; a mover is a compact region whose parallax ratio departs from its
    # surroundings'. Compare each pixel's log parallax ratio with a coarse robust trend of the ratio.
    static = project(rotated * (z * scale) + t[:, None])
    expected = static - at_infinity
    observed = q - at_infinity
    size = np.linalg.norm(expected, axis=1)
    along = np.sum(observed * expected, axis=1) / np.maximum(size ** 2, 1e-12)
    across = np.linalg.norm(observed - along[:, None] * expected, axis=1) / (size + 1.0)
    usable = valid.ravel() & (size > 0.5)
    log_ratio = np.log(np.clip(along, 0.05, 20.0))
    trend = _robust_trend(np.where(usable, log_ratio, np.nan).reshape(h, w))
    departure = np.where(usable, np.abs(log_ratio - trend.ravel()), 0.0) * size / (size + 1.0)
    return np.maximum(departure / np.log(1.6), across / 0.5).reshape(h, w) * PARALLAX_THRESHOLD


def _robust_trend(field: np.ndarray, cells: int = 8) -> np.ndarray:
    """A smooth robust trend of an (H, W) field with NaN holes: block medians, a 5x5 median over blocks
    (so that a compact region does not pull its own trend), bilinear back to full size."""
    h, w = field.shape
    bh, bw = max(1, h // cells), max(1, w // cells)
    rows, cols = -(-h // bh), -(-w // bw)
    padded = np.full((rows * bh, cols * bw), np.nan)
    padded[:h, :w] = field
    blocks = padded.reshape(rows, bh, cols, bw).transpose(0, 2, 1, 3).reshape(rows, cols, -1)
    with np.errstate(all="ignore"):
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            medians = np.nanmedian(blocks, axis=2)
            k = 2
            padded_m = np.pad(medians, k, mode="edge")
            windows = np.lib.stride_tricks.sliding_window_view(padded_m, (2 * k + 1, 2 * k + 1))
            smooth = np.nanmedian(windows.reshape(rows, cols, -1), axis=2)
    fill = np.nanmedian(field) if np.isfinite(field).any() else 0.0
    smooth = np.where(np.isfinite(smooth), smooth, fill)
    return cv2.resize(smooth.astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR)


def clean(mask: np.ndarray, dilate_fraction: float = 0.04, min_area_fraction: float = 0.002) -> np.ndarray:
    """Open away specks, drop tiny components, then dilate by a fraction of the image diagonal."""
    h, w = mask.shape
    m = cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    count, labels, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
    keep = np.zeros(count, bool)
    keep[1:] = stats[1:, cv2.CC_STAT_AREA] >= min_area_fraction * h * w
    m = keep[np.asarray(labels)].astype(np.uint8)
    r = max(1, round(float(dilate_fraction * np.hypot(h, w))))
    m = cv2.dilate(m, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1)))
    return m.astype(bool)


def _threshold(h: int, w: int) -> float:
    return max(1.0, 0.006 * max(h, w))


PARALLAX_THRESHOLD = 0.5
"""Relative parallax error above which a pixel counts as moving (a static pixel's is about the prior's
relative depth error)."""


def motion_masks(flow_dir: Path, n: int, size: tuple[int, int], gaps: tuple[int, ...], seed: int = 0,
                 prior: np.ndarray | None = None, K: np.ndarray | None = None,
                 cameras: list[tuple[np.ndarray, np.ndarray]] | None = None) -> np.ndarray:
    """(N, H, W) bool automatic motion masks.

    Always: the flow's distance to the dominant epipolar geometry (or homography), in pixels, averaged
    over two neighbouring frames. With a depth ``prior`` and intrinsics ``K`` also the parallax test of
    :func:`parallax_residual`, which sees motion along epipolar lines. With ``cameras``
    (K, world_from_cam per frame, e.g. from a first SfM pass) the known relative poses replace the fitted
    ones in both tests.
    """
    rng = np.random.default_rng(seed)
    h, w = size
    masks = np.zeros((n, h, w), bool)
    for i in range(n):
        epipolar, parallax = [], []
        for j in _partners(i, n, gaps, flow_dir):
            flow, valid = require_flow(flow_dir, i, j)
            F = None if cameras is None else fundamental(cameras[i], cameras[j])
            epipolar.append(np.where(valid, residual_to_camera_motion(flow, valid, rng, F), 0.0))
            if prior is not None and K is not None:
                pose = None
                if cameras is not None:
                    rel = np.linalg.inv(cameras[j][1]) @ cameras[i][1]
                    pose = (rel[:3, :3], rel[:3, 3])
                Ki = K if cameras is None else cameras[i][0]
                r = parallax_residual(flow, valid, prior[i], Ki, rng, pose)
                parallax.append(np.where(valid, r, 0.0))
        if epipolar:
            moving = np.mean(epipolar, axis=0) > _threshold(h, w)
            if parallax:
                moving |= np.mean(parallax, axis=0) > PARALLAX_THRESHOLD
            masks[i] = clean(moving)
    return masks


def fundamental(cam_i: tuple[np.ndarray, np.ndarray], cam_j: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """F with x_j^T F x_i = 0 for pixel coordinates, from (K, world_from_cam) of both frames."""
    (Ki, Ti), (Kj, Tj) = cam_i, cam_j
    rel = np.linalg.inv(Tj) @ Ti  # cam_j from cam_i
    R, t = rel[:3, :3], rel[:3, 3]
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    return np.linalg.inv(Kj).T @ tx @ R @ np.linalg.inv(Ki)


def write_masks(folder: Path, names: list[str], masks: np.ndarray) -> None:
    for name, mask in zip(names, masks, strict=True):
        write_image(folder / f"{name}.png", mask.astype(np.uint8) * 255)


def read_masks(folder: Path, names: list[str]) -> np.ndarray:
    return np.stack([read_mask(folder / f"{n}.png") for n in names])


MASKS_KEY = "masks"
"""The key of the cameras' JSON that names the folder of the masks they were made with (relative to WS)."""


def final_masks(root: Path, names: list[str]) -> np.ndarray | None:
    """A workspace's moving-region masks as the cameras and the training used them: the folder the cameras
    record (WS/sfm/masks where SfM's second pass refined the masks stage's, else WS/masks); for a workspace
    whose cameras record none, the refined masks where they exist, else the masks stage's. None when the
    folder does not cover every name."""
    recorded = _recorded_masks(root)
    for folder in [root / recorded] if recorded else [root / "sfm" / "masks", root / "masks"]:
        if covers(folder, names):
            return read_masks(folder, names)
    return None


def covers(folder: Path, names: list[str]) -> bool:
    """Whether ``folder`` holds a mask for every frame name."""
    return folder.is_dir() and all((folder / f"{n}.png").is_file() for n in names)


def _recorded_masks(root: Path) -> str | None:
    path = cameras_path(root)
    try:
        value = json.loads(path.read_text()).get(MASKS_KEY) if path.is_file() else None
    except (OSError, ValueError, AttributeError):
        return None
    return value if isinstance(value, str) and ".." not in Path(value).parts else None


OVERLAY_FILE = "overlay.png"
"""WS/masks/overlay.png: the clip's burnt-in overlay (255), one image for every frame."""


def read_overlay(root: Path) -> np.ndarray | None:
    """A workspace's overlay mask (H, W) bool, or None when the masks stage wrote none."""
    path = root / "masks" / OVERLAY_FILE
    return read_mask(path) if path.is_file() else None
