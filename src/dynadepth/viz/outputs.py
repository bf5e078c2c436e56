"""`dynadepth viz WS`: what a person looks at, written into WS/out/viz/ and linked from WS/report.html.

- ``depth.mp4`` (turbo-coloured depth, one colour range for the whole clip), ``disparity.mp4``
  (grey, white = near), ``side_by_side.mp4`` (input | prior | ours);
- ``xt_row_R.png``: for one image row R, the input, the prior and our depth stacked over time
  (time runs downwards; paper Figs. 1 and 6): flicker shows as zigzags, consistent depth as clean lines;
- ``reprojected.mp4``: every frame re-projected with our depth into the camera of a reference frame
  (z-buffered splatting; paper Fig. 1b): a consistent depth makes the static scene stand still;
- ``scene_flow.mp4`` and ``scene_flow/frame_0001.png``: optical flow | scene flow derived from the
  prior | our scene flow, the two scene flows projected to the image (camera held still), coloured by
  direction with saturation by magnitude, white for zero (paper Fig. 7), one magnitude scale for both;
- ``stills/frame_0001.png``: input | prior | ours for the first, middle and last frame (the report reads
  without playing a video);
- ``consistency.json``: per frame pair (i, i + 1), the median relative disagreement of the static scene's
  depth moved along the flow into the next camera (:mod:`dynadepth.metrics.temporal`), for the prior and
  for ours: how much each flickers, frame by frame; ``tae``: the temporal alignment error of each
  (:func:`dynadepth.metrics.field.temporal_alignment_error`: the static scene moved along the flow both ways,
  mean relative disagreement, along the clip's own cameras); ``roughness``: the spatial noise of each, at the
  pixels and (``roughness_blocks``) on blocks of 4 and 8 pixels.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from dynadepth.export import Results, load_results, projected_scene_flow, world_points
from dynadepth.io.atomic import atomic_write_json
from dynadepth.io.colormap import colorize_depth, colorize_flow
from dynadepth.io.errors import UsageError
from dynadepth.io.flow_files import load_flow
from dynadepth.io.images import write_image
from dynadepth.io.video import write_video
from dynadepth.metrics.field import pair_alignment_error
from dynadepth.metrics.roughness import log_depth_roughness
from dynadepth.metrics.temporal import pair_disagreement
from dynadepth.prepare.flow import sample
from dynadepth.prepare.masks import final_masks
from dynadepth.prepare.priors import starting_prior_folder
from dynadepth.prepare.workspace import WorkspaceLayout

log = logging.getLogger(__name__)

ROUGHNESS_BLOCKS = (4, 8)
"""Block sides (pixels) at which consistency.json also measures the spatial noise."""


def depth_range(depth: np.ndarray) -> tuple[float, float]:
    valid = depth[np.isfinite(depth) & (depth > 0)]
    return float(np.percentile(valid, 1)), float(np.percentile(valid, 99))


def grey_disparity(depth: np.ndarray, near: float, far: float) -> np.ndarray:
    disparity = 1.0 / np.maximum(depth, 1e-9)
    level = np.clip((disparity - 1 / far) / max(1 / near - 1 / far, 1e-12), 0, 1)
    return np.repeat(np.rint(level * 255).astype(np.uint8)[..., None], 3, axis=-1)


def side_by_side(tiles: list[np.ndarray], gap: int = 4) -> np.ndarray:
    """Images (H, W_k, 3) side by side, ``gap`` white pixels between them."""
    white = np.full((*tiles[0].shape[:-2], gap, 3), 255, np.uint8)
    parts = [part for tile in tiles for part in (tile, white)][:-1]
    return np.concatenate(parts, axis=-2)


def xt_slice(frames: np.ndarray, row: int) -> np.ndarray:
    """(N, W, 3): row ``row`` of every frame, frame 0 at the top."""
    if not 0 <= row < frames.shape[1]:
        raise UsageError(f"`row={row}`: the frames have rows 0-{frames.shape[1] - 1}")
    return frames[:, row]


def reproject(results: Results, reference: int, depth: np.ndarray | None = None) -> np.ndarray:
    """(N, H, W, 3) uint8: each frame's pixels moved with its depth into the reference camera (z-buffer);
    pixels nothing lands on are black."""
    depth = results.depth if depth is None else depth
    n, height, width = depth.shape
    K_ref = results.K[reference]
    ref_from_world = np.linalg.inv(results.world_from_cam[reference])
    out = np.zeros((n, height, width, 3), np.uint8)
    for i in range(n):
        X = world_points(depth[i], results.K[i], results.world_from_cam[i]).reshape(-1, 3)
        cam = X @ ref_from_world[:3, :3].T + ref_from_world[:3, 3]
        z = cam[:, 2]
        uv = cam @ K_ref.T
        safe = np.where(z > 1e-9, z, 1.0)
        u, v = np.rint(uv[:, 0] / safe).astype(int), np.rint(uv[:, 1] / safe).astype(int)
        keep = (z > 1e-9) & (u >= 0) & (u < width) & (v >= 0) & (v < height)
        index = v[keep] * width + u[keep]
        order = np.argsort(-z[keep])  # far first: nearer points overwrite them
        canvas = np.zeros((height * width, 3), np.uint8)
        canvas[index[order]] = results.images[i].reshape(-1, 3)[keep][order]
        out[i] = canvas.reshape(height, width, 3)
    return out


def prior_scene_flow(prior: np.ndarray, flow: np.ndarray, valid: np.ndarray, K_i: np.ndarray, T_i: np.ndarray,
                     K_j: np.ndarray, T_j: np.ndarray) -> np.ndarray:
    """(H, W, 3) scene flow i -> i+1 the prior implies with the optical flow: X_j(x + v) - X_i(x)
    (paper Sec. 5.1's analytic scene flow, from the prior's depths); 0 where the flow is unreliable."""
    height, width = prior[0].shape
    X_i = world_points(prior[0], K_i, T_i)
    X_j = world_points(prior[1], K_j, T_j)
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float32)
    target = sample(X_j.astype(np.float32), xs + flow[..., 0], ys + flow[..., 1])
    return np.where(valid[..., None], target - X_i, 0.0)


def static_consistency(ws: Path, results: Results, prior: np.ndarray | None, index: list[int]) -> dict:
    """Median relative disagreement per pair (i, i + 1) over static pixels the flow sees in both frames, for
    the prior (in the cameras' units: the scale stage calibrated the cameras to it) and ours; None where a
    pair has no flow or no static pixel. ``roughness``: the spatial noise of each
    (:func:`dynadepth.metrics.roughness.log_depth_roughness`, static pixels where the image is flat), and in
    ``roughness_blocks`` the same on blocks of 4 and 8 pixels (blotches a few pixels wide); ``tae``:
    the temporal alignment error of each along the flow both ways (None without flow)."""
    moving = final_masks(ws, results.names)
    out: dict = {"pairs": [[a, b] for a, b in zip(results.names[:-1], results.names[1:], strict=True)],
                 "prior": [], "ours": [],
                 "roughness": {key: None if depth is None else log_depth_roughness(depth, results.images, moving)
                               for key, depth in (("prior", prior), ("ours", results.depth))},
                 "roughness_blocks": {str(scale): {key: None if depth is None else
                                                   log_depth_roughness(depth, results.images, moving, scale=scale)
                                                   for key, depth in (("prior", prior), ("ours", results.depth))}
                                      for scale in ROUGHNESS_BLOCKS}}
    flow_dir = WorkspaceLayout(ws).flow_dir
    depths = {key: depth for key, depth in (("prior", prior), ("ours", results.depth)) if depth is not None}
    alignment: dict[str, list[float]] = {key: [] for key in depths}  # the TAE's per-pair terms
    for i in range(len(results.names) - 1):
        # each flow file read once (a long clip's flows do not fit in memory together)
        for a, b in ((i, i + 1), (i + 1, i)):
            pair = load_flow(flow_dir, index[a], index[b])
            if a < b:  # the per-pair median, forward pairs
                valid = None if pair is None else pair[1] & (True if moving is None else ~moving[i])
                for key in ("prior", "ours"):
                    if key not in depths or pair is None or valid is None or not valid.any():
                        out[key].append(None)
                        continue
                    depth = depths[key]
                    values = pair_disagreement(depth[i], depth[i + 1], results.K[i], results.K[i + 1],
                                               results.world_from_cam[i], results.world_from_cam[i + 1], pair[0],
                                               valid)
                    out[key].append(float(np.median(values)) if len(values) else None)
            if pair is None:
                continue
            for key, depth in depths.items():
                term = pair_alignment_error(depth, results.K, results.world_from_cam, a, b, pair[0], pair[1], moving)
                if term is not None:
                    alignment[key].append(term)
    out["tae"] = {key: float(np.mean(alignment[key])) if alignment.get(key) else None for key in ("prior", "ours")}
    return out


def _starting_prior(ws: Path, results: Results) -> np.ndarray | None:
    """(N, H, W) the prior training started from for the results' frames, or None where it is gone."""
    folder = starting_prior_folder(ws, results.names)
    prior_files = [folder / f"{name}.npy" for name in results.names]
    return np.stack([np.load(p) for p in prior_files]) if all(p.is_file() for p in prior_files) else None


def _flow_index(ws: Path, results: Results) -> list[int]:
    """The workspace's untrimmed frame index of each result frame (flow files use it; results are trimmed
    to the registered range)."""
    all_names = sorted(p.stem for p in WorkspaceLayout(ws).frames_dir.glob("frame_*.png"))
    return [all_names.index(name) for name in results.names]


def workspace_consistency(ws: str | Path) -> dict:
    """consistency.json's content (:func:`static_consistency`) of a finished workspace, without writing it."""
    ws = Path(ws)
    results = load_results(ws)
    return static_consistency(ws, results, _starting_prior(ws, results), _flow_index(ws, results))


def write_viz(ws: str | Path, row: int | None = None, reference: int | None = None) -> dict[str, Path]:
    """Write every output of the module docstring; returns name -> path."""
    ws = Path(ws)
    results = load_results(ws)
    out = ws / "out" / "viz"
    n, height, width = results.depth.shape
    near, far = depth_range(results.depth)
    prior = _starting_prior(ws, results)
    ours = np.stack([colorize_depth(d, near, far) for d in results.depth])
    prior_coloured = None if prior is None else np.stack([colorize_depth(p, near, far) for p in prior])
    written: dict[str, Path] = {}

    def video(name: str, frames: np.ndarray) -> None:
        path = out / f"{name}.mp4"
        write_video(path, frames)
        written[name] = path

    video("input", results.images)
    video("depth", ours)
    video("disparity", np.stack([grey_disparity(d, near, far) for d in results.depth]))
    panels = [p for p in (results.images, prior_coloured, ours) if p is not None]
    video("side_by_side", np.concatenate(panels, axis=2))
    row = height // 2 if row is None else row
    xt = side_by_side([xt_slice(panel, row) for panel in panels])
    xt = np.repeat(xt, max(1, 96 // n), axis=0) if n < 96 else xt  # short clips: taller rows to be readable
    write_image(out / f"xt_row_{row}.png", xt)
    written["xt"] = out / f"xt_row_{row}.png"
    for k, i in enumerate(sorted({0, n // 2, n - 1})):
        path = out / "stills" / f"{results.names[i]}.png"
        write_image(path, side_by_side([panel[i] for panel in panels]))
        written[f"still_{k}"] = path
    reference = n // 2 if reference is None else reference
    if not 0 <= reference < n:
        raise UsageError(f"`reference={reference}`: frames are 0-{n - 1}")
    video("reprojected", reproject(results, reference))
    index = _flow_index(ws, results)
    per_frame = static_consistency(ws, results, prior, index)
    atomic_write_json(out / "consistency.json", per_frame)
    written["consistency"] = out / "consistency.json"
    if results.scene_flow is not None:
        pictures, magnitudes = [], []
        for i in range(n - 1):
            ours_px = projected_scene_flow(results.scene_flow[i], results.depth[i], results.K[i],
                                           results.world_from_cam[i])
            pair = load_flow(WorkspaceLayout(ws).flow_dir, index[i], index[i + 1])
            optical = pair[0] if pair is not None else np.zeros((height, width, 2), np.float32)
            from_prior = np.zeros_like(ours_px)
            if prior is not None and pair is not None:
                S = prior_scene_flow(prior[i:i + 2], pair[0], pair[1], results.K[i], results.world_from_cam[i],
                                     results.K[i + 1], results.world_from_cam[i + 1])
                from_prior = projected_scene_flow(S, prior[i], results.K[i], results.world_from_cam[i])
            pictures.append((optical, from_prior, ours_px))
            magnitudes.append(np.linalg.norm(np.concatenate([from_prior, ours_px]), axis=-1).ravel())
        scale = float(np.percentile(np.concatenate(magnitudes), 99)) or 1.0
        frames = []
        for i, (optical, from_prior, ours_px) in enumerate(pictures):
            frame = side_by_side([colorize_flow(optical), colorize_flow(from_prior, scale),
                                  colorize_flow(ours_px, scale)])
            write_image(out / "scene_flow" / f"{results.names[i]}.png", frame)
            frames.append(frame)
        video("scene_flow", np.stack(frames))
    log.info("viz: wrote %d outputs to %s", len(written), out)
    return written
