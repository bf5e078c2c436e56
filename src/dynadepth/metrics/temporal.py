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

from dynadepth.geometry import np_project, np_unproject_points


def pair_disagreement(depth_i: np.ndarray, depth_j: np.ndarray, K_i: np.ndarray, K_j: np.ndarray,
                      world_from_cam_i: np.ndarray, world_from_cam_j: np.ndarray, flow: np.ndarray,
                      valid: np.ndarray) -> np.ndarray:
    """Relative disagreement (1-D, one value per used pixel) between frame i's depth moved to j and D_j."""
    from scipy.ndimage import map_coordinates

    ys, xs = np.nonzero(valid)
    if len(xs) == 0:
        return np.zeros(0)
    z = depth_i[ys, xs].astype(np.float64)
    points = np_unproject_points(np.stack([xs, ys], axis=-1), z, K_i, world_from_cam_i)
    z_j = np_project(points, K_j, world_from_cam_j)[1]
    tx = xs + flow[ys, xs, 0].astype(np.float64)
    ty = ys + flow[ys, xs, 1].astype(np.float64)
    target = map_coordinates(depth_j.astype(np.float64), [ty, tx], order=1, mode="nearest")
    keep = (z_j > 0) & (target > 0)
    return np.abs(z_j[keep] - target[keep]) / target[keep]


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


def temporal_error(depth: np.ndarray, gt: np.ndarray, flows: list, regions: dict[str, np.ndarray],
                   max_depth: float = 80.0) -> dict[str, float | None]:
    """Against ground truth: how wrongly the depth changes from each frame to the next (README, "Evaluation").

    For frame i, its ground-truth flow v to frame i + 1 and each pixel x visible in both, the depth's
    change along the flow, log D_{i+1}(x + v) - log D_i(x) (target pixel rounded), is compared with the
    ground truth's change at the same pixels; the score is the mean absolute difference over every
    (frame, pixel) of the region. It is scale-free (one scale per sequence cancels), 0 for a depth video
    that changes exactly as the truth does, and it penalises flicker on moving objects as much as on the
    static scene: a prior whose scale jitters by 5% from frame to frame scores about 0.05 everywhere.

    Args:
        depth, gt: (N, H, W) predicted and true depth.
        flows: N - 1 entries (flow (H, W, 2) from i to i + 1, visible (H, W) bool) or None to skip a frame.
        regions: name -> (N, H, W) bool; pixels of frame i are counted in the regions they belong to.
    """
    sums = {name: 0.0 for name in regions}
    counts = {name: 0 for name in regions}
    height, width = depth.shape[1:]
    ys, xs = np.mgrid[0:height, 0:width]
    for i, entry in enumerate(flows):
        if entry is None:
            continue
        flow, visible = entry
        tx = np.rint(xs + flow[..., 0]).astype(int)
        ty = np.rint(ys + flow[..., 1]).astype(int)
        inside = visible & (tx >= 0) & (tx < width) & (ty >= 0) & (ty < height)
        tx, ty = np.clip(tx, 0, width - 1), np.clip(ty, 0, height - 1)
        d0, d1 = depth[i], depth[i + 1][ty, tx]
        g0, g1 = gt[i], gt[i + 1][ty, tx]
        ok = inside & (d0 > 0) & (d1 > 0) & (g0 > 0) & (g1 > 0) & (g0 <= max_depth) & (g1 <= max_depth)
        ok &= np.isfinite(d0) & np.isfinite(d1) & np.isfinite(g0) & np.isfinite(g1)
        error = np.zeros(depth.shape[1:])
        error[ok] = np.abs(np.log(d1[ok] / d0[ok]) - np.log(g1[ok] / g0[ok]))
        for name, mask in regions.items():
            use = ok & mask[i]
            sums[name] += float(error[use].sum())
            counts[name] += int(use.sum())
    return {name: (sums[name] / counts[name] if counts[name] else None) for name in regions}
