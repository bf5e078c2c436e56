"""Cameras for clips that turn more than they travel: pans, tilts, a tripod, a hand-held follow shot.

SfM needs parallax to triangulate, and a camera that only turns gives none; but its flow between any two
frames is a homography, H_ij = K R_j^T R_i K^-1 (R the camera-to-world rotations), which fixes the focal
length and the rotations without any depth. The path (chosen by :mod:`dynadepth.prepare.camera_motion`):

1. Static correspondences (outside the motion and overlay masks) from the flow of every computed pair,
   filtered by a RANSAC fundamental matrix (the moving pixels that escaped the masks).
2. A focal start from the widest pairs' homographies (camera_motion.rotation_focal: the focal length that makes
   K^-1 H K most like a rotation), or the one given with ``--intrinsics`` (then held); when the camera
   turns too little to measure it (under about a degree), a guess of 1.2 x the longest side, held too.
3. Rotation-only bundle adjustment: one shared focal length and every frame's rotation, minimising the
   robust (soft L1) reprojection error of all correspondences through the pure-rotation homographies.
4. The small translation, if any, with the depth prior held: pixels are lifted with the prior's depth
   (so the translation is in the prior's units, scale 1), and rotations, centres and the focal length
   are adjusted together (depth-aware bundle adjustment). A pure pan gives centres near zero.

Every frame gets a camera (nothing is interpolated). The method then runs on these cameras: where there
is no parallax, depth is the prior made consistent from frame to frame by L_disp; where some exists, it
is used.
"""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import lil_matrix
from scipy.spatial.transform import Rotation

from dynadepth.io.errors import UsageError
from dynadepth.prepare.camera_motion import centred_K, nearest_rotation, rotation_focal, static_correspondences
from dynadepth.prepare.cameras import Cameras

log = logging.getLogger(__name__)

SAMPLES_PER_PAIR = 150
"""Static correspondences drawn from each pair's flow for the bundle adjustments."""


def _correspondences(flow_dir: Path, n: int, gaps: tuple[int, ...], masks: np.ndarray | None,
                     size: tuple[int, int], seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    threshold = max(0.5, 0.003 * max(size))
    pi, pj, ps, qs, homographies = [], [], [], [], {}
    for k in sorted(g for g in gaps if g <= 8):
        for i in range(n - k):
            corr = static_correspondences(flow_dir, i, i + k, masks, rng, count=4 * SAMPLES_PER_PAIR)
            if corr is None:
                continue
            p, q = corr
            H, _ = cv2.findHomography(p, q, cv2.RANSAC, threshold)
            F, inliers = cv2.findFundamentalMat(p, q, cv2.FM_RANSAC, 2 * threshold, 0.999)
            keep = inliers.ravel().astype(bool) if F is not None and F.shape == (3, 3) else np.ones(len(p), bool)
            idx = np.flatnonzero(keep)[:SAMPLES_PER_PAIR]
            if H is not None:
                homographies[(i, i + k)] = H
            pi.append(np.full(len(idx), i))
            pj.append(np.full(len(idx), i + k))
            ps.append(p[idx])
            qs.append(q[idx])
    if not ps:
        raise UsageError(f"{flow_dir}: no frame pair has enough static flow to estimate a turning camera")
    return {"i": np.concatenate(pi), "j": np.concatenate(pj), "p": np.concatenate(ps), "q": np.concatenate(qs),
            "homographies": homographies}


def _initial_rotations(n: int, homographies: dict, K: np.ndarray) -> np.ndarray:
    """world_from_cam rotations chained from the neighbouring pairs' homographies (R_0 = identity)."""
    K_inv = np.linalg.inv(K)
    R = np.repeat(np.eye(3)[None], n, axis=0)
    for i in range(1, n):
        step = None
        for k in (1, 2, 4, 8):
            if (i - k, i) in homographies:
                step = (i - k, nearest_rotation(K_inv @ homographies[(i - k, i)] @ K))  # R_i^T R_{i-k}
                break
        if step is None:
            R[i] = R[i - 1]
        else:
            R[i] = R[step[0]] @ step[1].T
    return R


class _Problem:
    """Reprojection residuals of the correspondences for rotations (+ centres) and a shared focal length
    (fx; fy = ``aspect`` fx, the given intrinsics' ratio, else square pixels)."""

    def __init__(self, corr: dict, n: int, centre: tuple[float, float], depth: np.ndarray | None,
                 hold_focal: float | None, aspect: float = 1.0):
        self.corr, self.n, self.centre, self.hold, self.aspect = corr, n, centre, hold_focal, aspect
        self.depth = depth  # (M,) prior depth at p, or None for rotation only

    def unpack(self, x: np.ndarray):
        n = self.n
        rotvecs = np.concatenate([np.zeros((1, 3)), x[:3 * (n - 1)].reshape(n - 1, 3)])
        offset = 3 * (n - 1)
        if self.depth is not None:
            centres = np.concatenate([np.zeros((1, 3)), x[offset:offset + 3 * (n - 1)].reshape(n - 1, 3)])
            offset += 3 * (n - 1)
        else:
            centres = np.zeros((n, 3))
        f = self.hold if self.hold is not None else float(np.exp(x[offset]))
        return Rotation.from_rotvec(rotvecs).as_matrix(), centres, f

    def residuals(self, x: np.ndarray) -> np.ndarray:
        R, c, f = self.unpack(x)
        cx, cy = self.centre
        i, j, p, q = self.corr["i"], self.corr["j"], self.corr["p"], self.corr["q"]
        fy = f * self.aspect
        rays = np.stack([(p[:, 0] - cx) / f, (p[:, 1] - cy) / fy, np.ones(len(p))], axis=1)
        if self.depth is None:
            world = np.einsum("mab,mb->ma", R[i], rays)
        else:
            world = np.einsum("mab,mb->ma", R[i], rays * self.depth[:, None]) + c[i] - c[j]
        cam = np.einsum("mba,mb->ma", R[j], world)
        z = np.maximum(cam[:, 2], 1e-6)
        pred = np.stack([f * cam[:, 0] / z + cx, fy * cam[:, 1] / z + cy], axis=1)
        return (pred - q).ravel()

    def sparsity(self) -> lil_matrix:
        n, m = self.n, len(self.corr["i"])
        blocks = 2 if self.depth is not None else 1
        cols = blocks * 3 * (n - 1) + (0 if self.hold is not None else 1)
        A = lil_matrix((2 * m, cols), dtype=np.int8)
        rows = np.arange(m)
        for frames in (self.corr["i"], self.corr["j"]):
            for block in range(blocks):
                for axis in range(3):
                    sel = frames > 0
                    col = block * 3 * (n - 1) + 3 * (frames[sel] - 1) + axis
                    A[2 * rows[sel], col] = 1
                    A[2 * rows[sel] + 1, col] = 1
        if self.hold is None:
            A[:, cols - 1] = 1
        return A

    def solve(self, x0: np.ndarray) -> tuple[np.ndarray, float]:
        """The adjusted parameters and the final robust cost (:meth:`cost`)."""
        result = least_squares(self.residuals, x0, jac_sparsity=self.sparsity(), loss="soft_l1", f_scale=1.0,
                               x_scale="jac", max_nfev=60, method="trf")
        return result.x, float(result.cost)

    def cost(self, x: np.ndarray) -> float:
        """The robust cost at ``x`` as least_squares counts it: half the sum of soft-L1 of the squared
        residuals (px^2), 2 (sqrt(1 + r^2) - 1) each."""
        r2 = self.residuals(x) ** 2
        return float(0.5 * np.sum(2.0 * (np.sqrt(1.0 + r2) - 1.0)))


def _reprojection(problem: _Problem, x: np.ndarray) -> float:
    r = problem.residuals(x).reshape(-1, 2)
    return float(np.median(np.linalg.norm(r, axis=1)))


def rotation_cameras(flow_dir: Path, names: list[str], size: tuple[int, int], masks: np.ndarray | None,
                     gaps: tuple[int, ...], kind: str, K_hint: np.ndarray | None = None,
                     prior: np.ndarray | None = None) -> tuple[Cameras, dict]:
    """Cameras of a rotating (or static) camera clip, every frame posed, and a record of the fit."""
    n = len(names)
    h, w = size
    corr = _correspondences(flow_dir, n, gaps, masks, size)
    widest = max((j - i for i, j in corr["homographies"]), default=0)
    wide_h = [H for (i, j), H in corr["homographies"].items() if j - i == widest]
    record: dict = {"path": "rotation", "correspondences": len(corr["p"])}
    f0: float | None
    if K_hint is not None:
        hold, f0, record["focal_from"] = float(K_hint[0, 0]), float(K_hint[0, 0]), "--intrinsics"
    else:
        hold = None
        f0 = rotation_focal(wide_h, size) if kind == "rotating" else None
        record["focal_from"] = "homographies"
        if f0 is None:
            # Held: what cannot measure the focal length cannot fit it either (a free one fits the flow's
            # noise: a tripod judged rotating, its denoised frames flickering, ran from 538 px to 24 px).
            f0 = hold = 1.2 * max(h, w)
            record["focal_from"] = "a guess (1.2 x the longest side): the camera turns too little to measure it"
            log.warning("cameras: the camera turns too little to measure the focal length; guessing %.0f px "
                        "(give `intrinsics=fx,fy,cx,cy` if known)", f0)
    R0 = _initial_rotations(n, corr["homographies"], centred_K(f0, size) if K_hint is None else K_hint)
    x = np.concatenate([Rotation.from_matrix(R0[1:]).as_rotvec().ravel()] + ([] if hold else [[np.log(f0)]]))
    centre = ((w - 1) / 2, (h - 1) / 2) if K_hint is None else (float(K_hint[0, 2]), float(K_hint[1, 2]))
    aspect = 1.0 if K_hint is None else float(K_hint[1, 1] / K_hint[0, 0])
    rotation_only = _Problem(corr, n, centre, None, hold, aspect)
    x, _ = rotation_only.solve(x)
    R, _, f = rotation_only.unpack(x)
    record |= {"focal_start": f0,
               "rotation_only": {"focal": f, "median_reprojection_px": _reprojection(rotation_only, x)}}
    log.info("cameras: rotation-only adjustment: focal %.1f px, median reprojection error %.2f px", f,
             record["rotation_only"]["median_reprojection_px"])
    centres = np.zeros((n, 3))
    if prior is not None and kind == "rotating":
        ij = np.clip(np.round(corr["p"]).astype(int), 0, [w - 1, h - 1])
        depth = prior[corr["i"], ij[:, 1], ij[:, 0]].astype(np.float64)
        good = np.isfinite(depth) & (depth > 0)
        sub = {key: (value[good] if isinstance(value, np.ndarray) else value) for key, value in corr.items()}
        aware = _Problem(sub, n, centre, depth[good], hold, aspect)
        x2 = np.concatenate([x[:3 * (n - 1)], np.zeros(3 * (n - 1))] + ([] if hold else [x[-1:]]))
        x2, cost2 = aware.solve(x2)
        # Keep the translation only when it pays for its 3 (N - 1) parameters (BIC: a pure pan's centres
        # would otherwise fit the prior's depth errors), both costs over the same correspondences: those
        # the prior has a depth for.
        cost = _Problem(sub, n, centre, None, hold, aspect).cost(x)
        residuals = 2 * int(good.sum())
        penalty = 0.5 * (2 * cost / residuals) * 3 * (n - 1) * np.log(residuals)
        R2, centres2, f2 = aware.unpack(x2)
        path = float(np.linalg.norm(np.diff(centres2, axis=0), axis=1).sum())
        median_depth = float(np.median(depth[good]))
        kept = cost - cost2 > penalty
        record["depth_aware"] = {"focal": f2, "median_reprojection_px": _reprojection(aware, x2),
                                 "path_length": path, "path_over_median_depth": path / max(median_depth, 1e-9),
                                 "cost_drop": cost - cost2, "bic_penalty": penalty, "translation_kept": bool(kept)}
        log.info("cameras: depth-aware adjustment (prior held): focal %.1f px, camera path %.3g (%.2f%% of the "
                 "prior's median depth), median reprojection error %.2f px; the translation %s", f2, path,
                 100 * path / max(median_depth, 1e-9), record["depth_aware"]["median_reprojection_px"],
                 "is kept" if kept else "does not pay for its parameters (BIC) and is dropped: a pure rotation")
        if kept:
            R, centres, f = R2, centres2, f2
    poses = np.repeat(np.eye(4)[None], n, axis=0)
    poses[:, :3, :3] = R
    poses[:, :3, 3] = centres
    K = np.repeat((K_hint if K_hint is not None else centred_K(f, size))[None], n, axis=0)
    turn = np.degrees(np.arccos(np.clip((np.trace(R[0].T @ R[-1]) - 1) / 2, -1, 1)))
    record |= {"focal": f, "turn_deg_first_to_last": float(turn)}
    return Cameras(K, poses, list(names), w, h, source="rotation"), record
