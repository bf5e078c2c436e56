"""Temporal consistency of a depth video, without ground-truth depth.

For frames i and j = i + k, every pixel x of frame i that is static (outside the motion masks) and
visible in j (flow valid) is lifted with its depth D_i(x) and camera i, moved into camera j, and its
depth there, z_ij(x), is compared with frame j's own depth at the flow's target,
D_j(x + v_ij(x)) (bilinear): the disagreement is |z_ij - D_j| / D_j. A depth video that is
geometrically consistent with its cameras gives ~0 (up to flow error); a single-frame prior that
flickers or is distorted differently in each frame gives much more. Reported over all (pair, pixel)
samples: the median, the mean of the disagreement clipped at 1 (flow failures and depth edges give a
few huge values that would otherwise dominate a plain mean), and the fraction above 5%.
"""

from __future__ import annotations

import numpy as np


def pair_disagreement(depth_i: np.ndarray, depth_j: np.ndarray, K_i: np.ndarray, K_j: np.ndarray,
                      world_from_cam_i: np.ndarray, world_from_cam_j: np.ndarray, flow: np.ndarray,
                      valid: np.ndarray) -> np.ndarray:
    """Relative disagreement (1-D, one value per used pixel) between frame i's depth moved to j and D_j."""
    from scipy.ndimage import map_coordinates

    ys, xs = np.nonzero(valid)
    if len(xs) == 0:
        return np.zeros(0)
    z = depth_i[ys, xs].astype(np.float64)
    rays = np.linalg.inv(K_i) @ np.stack([xs, ys, np.ones_like(xs)]).astype(np.float64)
    points = world_from_cam_i[:3, :3] @ (rays * z) + world_from_cam_i[:3, 3:4]
    cam_from_world_j = np.linalg.inv(world_from_cam_j)
    in_j = cam_from_world_j[:3, :3] @ points + cam_from_world_j[:3, 3:4]
    tx = xs + flow[ys, xs, 0].astype(np.float64)
    ty = ys + flow[ys, xs, 1].astype(np.float64)
    target = map_coordinates(depth_j.astype(np.float64), [ty, tx], order=1, mode="nearest")
    keep = (in_j[2] > 0) & (target > 0)
    return np.abs(in_j[2][keep] - target[keep]) / target[keep]


def temporal_consistency(depth: np.ndarray, K: np.ndarray, world_from_cam: np.ndarray, flows: dict,
                         moving: np.ndarray | None = None, gaps: tuple[int, ...] = (1,)) -> dict:
    """Relative disagreement over static, visible pixels of the pairs (i, i + k), k in gaps (module doc).

    ``flows`` maps (i, j) to (flow (H, W, 2), valid (H, W) bool); missing pairs are skipped.
    """
    values = []
    for k in gaps:
        for i in range(len(depth) - k):
            pair = flows.get((i, i + k))
            if pair is None:
                continue
            flow, valid = pair
            if moving is not None:
                valid = valid & ~moving[i]
            values.append(pair_disagreement(depth[i], depth[i + k], K[i], K[i + k], world_from_cam[i],
                                            world_from_cam[i + k], flow, valid))
    if not values or not sum(len(v) for v in values):
        return {"mean": None, "median": None, "above_5pct": None, "count": 0}
    allv = np.concatenate(values)
    return {"mean": float(np.minimum(allv, 1.0).mean()), "median": float(np.median(allv)),
            "above_5pct": float(np.mean(allv > 0.05)), "count": int(allv.size)}
