"""`dynadepth export WS --format ...`: a finished workspace's results in the formats other tools read.

Everything goes to WS/out/ unless ``-o`` says otherwise:

- ``exr``: depth_exr/frame_0001.exr, float32 z-depth in channel ``Z``;
- ``png16``: depth_png16/frame_0001.png, 16-bit linear depth, and depth_png16/scale.json giving the
  depth of one step (depth = value x depth_per_unit; 0 = no depth);
- ``ply``: points/frame_0001.ply, each frame's pixels unprojected with its camera into world
  coordinates, coloured by the frame (every ``stride``-th pixel);
- ``scene-flow``: scene_flow.npz, ``scene_flow`` (N - 1, H, W, 3) S_{i->i+1} in world units and
  ``names``;
- ``colmap`` / ``tum`` / ``json``: the cameras (as ``dynadepth export cameras``).

Units are the workspace's: the cameras' translation after the scale stage (the prior's units; metres
when the prior is metric). With ``clean_edges`` depth is first cleaned along depth edges
(:func:`clean_depth_edges`, paper Sec. 5.4).
"""

from __future__ import annotations

import dataclasses
import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import ndimage

from dynadepth.geometry import np_project, np_unproject
from dynadepth.io.atomic import atomic_write_json, save_npz
from dynadepth.io.errors import MissingInput, UsageError
from dynadepth.io.formats import write_exr, write_ply
from dynadepth.io.images import read_image, write_png16
from dynadepth.prepare.cameras import export as export_cameras
from dynadepth.prepare.cameras import load_json
from dynadepth.prepare.workspace import WorkspaceLayout

log = logging.getLogger(__name__)

FORMATS = ("exr", "png16", "ply", "scene-flow", "colmap", "tum", "json")


@dataclass
class Results:
    """A finished workspace's frames, depth, cameras and scene flow (the trimmed, trained range)."""

    names: list[str]
    images: np.ndarray  # (N, H, W, 3) uint8
    depth: np.ndarray  # (N, H, W) float32
    K: np.ndarray  # (N, 3, 3)
    world_from_cam: np.ndarray  # (N, 4, 4)
    scene_flow: np.ndarray | None  # (N - 1, H, W, 3) S_{i->i+1}, world units


def load_results(ws: str | Path) -> Results:
    ws = Path(ws)
    layout = WorkspaceLayout(ws)
    depth_dir = layout.depth_dir
    if not depth_dir.is_dir() or not any(depth_dir.glob("*.npz")):
        raise MissingInput(f"{depth_dir}: no depth yet; finish `dynadepth run INPUT -o {ws}` first")
    names = sorted(p.stem for p in depth_dir.glob("*.npz"))
    cams = load_json(layout.scaled_cameras_file)
    index = {n: i for i, n in enumerate(cams.names)}
    missing = [n for n in names if n not in index]
    if missing:
        raise UsageError(f"{layout.scaled_cameras_file}: no camera for {', '.join(missing[:5])}; rerun the workspace")
    keep = [index[n] for n in names]
    depth = np.stack([np.load(depth_dir / f"{n}.npz")["depth"] for n in names]).astype(np.float32)
    images = np.stack([read_image(layout.frames_dir / f"{n}.png") for n in names])
    if images.dtype != np.uint8:
        images = np.rint(np.clip(images, 0, 1) * 255).astype(np.uint8)
    flows = [layout.scene_flow_dir / f"{n}.npz" for n in names[:-1]]
    scene_flow = np.stack([np.load(p)["scene_flow"] for p in flows]) if flows and all(p.is_file() for p in flows) \
        else None
    return Results(names, images, depth, cams.K[keep], cams.world_from_cam[keep], scene_flow)


def world_points(depth: np.ndarray, K: np.ndarray, world_from_cam: np.ndarray) -> np.ndarray:
    """(H, W, 3) world coordinates of every pixel centre at its z-depth: X = R (D K^-1 x~) + t."""
    return np_unproject(depth, K, world_from_cam)


def projected_scene_flow(scene_flow: np.ndarray, depth: np.ndarray, K: np.ndarray,
                         world_from_cam: np.ndarray) -> np.ndarray:
    """(H, W, 2) image motion of each pixel's scene flow alone (camera held still), in pixels."""
    X = world_points(depth, K, world_from_cam)
    return np_project(X + scene_flow, K, world_from_cam)[0] - np_project(X, K, world_from_cam)[0]


def clean_depth_edges(depth: np.ndarray, moving: np.ndarray | None = None, radius: int = 1,
                      edge_threshold: float = 0.2, image: np.ndarray | None = None,
                      colour_sigma: float = 0.1, distance_sigma: float = 2.0) -> np.ndarray:
    """Sharpen one frame's depth edges (paper Sec. 5.4).

    Depth discontinuities are the pixels whose 3x3 neighbourhood spans more than ``edge_threshold``
    in log depth (0.2: a 22% jump; smooth surfaces changing by less than ~10% per pixel, such as
    floors seen at a grazing angle, stay below it); a band of ``radius`` more pixels around them takes
    the depth of a pixel outside the band, so a blurred step becomes a clean step and pixels away from
    edges keep their values. Without ``image`` each band pixel takes the nearest outside pixel's depth
    (the step falls at the blurred edge's middle). With ``image`` (H, W, 3) or (H, W), uint8 or float
    in [0, 1], the frame itself, each band pixel takes the depth of the outside pixel that looks most
    like it (least |colour difference|^2 / colour_sigma^2 + distance^2 / distance_sigma^2, RGB in
    [0, 1]) within a window reaching across the band (up to 10 pixels), so the step falls where the
    colours change, at the object's true outline, wherever inside the blur that lies; band pixels with
    no outside pixel that near take the nearest one's. With ``moving`` (H, W) bool, moving and static
    regions are separated first, each opened (eroded then dilated by ``radius``) so that thin slivers
    join their surroundings, and band pixels take the depth of an interior pixel of their own region.

    The region split helps only with good masks: on the room benchmark (seed 0), moving regions
    thresholded from our projected scene flow (IoU 0.77 with the true moving objects) made the cleaned
    depth worse than no split (L1 rel 0.083 vs 0.080; raw 0.084), true masks better (0.079). So the
    CLI uses depth discontinuities and the frame's colours (README, "export").
    """
    structure = np.ones((3, 3), bool)
    log_depth = np.log(np.maximum(depth, 1e-9))
    spread = ndimage.maximum_filter(log_depth, size=3) - ndimage.minimum_filter(log_depth, size=3)
    band = spread > edge_threshold
    if radius > 0 and band.any():
        band = ndimage.binary_dilation(band, structure, radius)
    if moving is None:
        regions = [np.ones(depth.shape, bool)]
    else:
        region = ndimage.binary_dilation(ndimage.binary_erosion(moving, structure, radius, border_value=1),
                                         structure, radius) if radius > 0 else moving.astype(bool)
        regions = [region, ~region]
    colour = None if image is None else _unit_colour(image, depth.shape)
    out = depth.copy()
    for mask in regions:
        interior = mask & ~band
        todo = mask & band
        if not interior.any() or not todo.any():
            continue
        distance, (iy, ix) = ndimage.distance_transform_edt(~interior, return_indices=True)
        if colour is not None:
            found, value = _most_alike(depth, colour, interior, todo, distance[todo], colour_sigma, distance_sigma)
            out[todo] = np.where(found, value, out[todo])
            todo[todo] = ~found
        out[todo] = depth[iy[todo], ix[todo]]
    return out


def _unit_colour(image: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """``image`` as float32 (H, W, C) in [0, 1]; refuses one of another size than the depth."""
    colour = np.asarray(image)
    colour = colour[..., None] if colour.ndim == 2 else colour
    if colour.shape[:2] != tuple(shape):
        raise UsageError(f"image of {colour.shape[1]}x{colour.shape[0]} for a depth map of {shape[1]}x{shape[0]}: "
                         "pass the frame the depth belongs to")
    if np.issubdtype(colour.dtype, np.integer):
        return colour.astype(np.float32) / float(np.iinfo(colour.dtype).max)
    return colour.astype(np.float32)


def _most_alike(depth: np.ndarray, colour: np.ndarray, interior: np.ndarray, todo: np.ndarray, near: np.ndarray,
                colour_sigma: float, distance_sigma: float, widest: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """For each ``todo`` pixel, the depth of the ``interior`` pixel of least colour^2 / colour_sigma^2 +
    distance^2 / distance_sigma^2 within a square window that reaches across the widest band: twice
    the largest distance ``near`` (per ``todo`` pixel) from a band pixel to the interior, plus one (at
    most ``widest``). Returns (found, depth), each for the ``todo`` pixels in row-major order."""
    half = int(min(2 * np.ceil(near.max()) + 1, widest))
    ys, xs = np.nonzero(todo)
    inside = np.pad(interior, half, constant_values=False)
    colours = np.pad(colour, ((half, half), (half, half), (0, 0)), mode="edge")
    depths = np.pad(depth, half, mode="edge")
    own = colour[ys, xs]
    best = np.full(len(ys), np.inf, np.float32)
    value = depth[ys, xs].copy()
    for dy in range(-half, half + 1):
        for dx in range(-half, half + 1):
            qy, qx = ys + half + dy, xs + half + dx
            cost = (((own - colours[qy, qx]) ** 2).sum(-1) / colour_sigma ** 2
                    + (dy * dy + dx * dx) / distance_sigma ** 2)
            better = inside[qy, qx] & (cost < best)
            best[better] = cost[better]
            value[better] = depths[qy[better], qx[better]]
    return np.isfinite(best), value


def clean_results(results: Results) -> Results:
    """``results`` with every frame's depth passed through :func:`clean_depth_edges`, guided by its frame."""
    pairs = zip(results.depth, results.images, strict=True)
    return dataclasses.replace(results, depth=np.stack([clean_depth_edges(d, image=image) for d, image in pairs]))


def export(ws: str | Path, fmt: str, out: str | Path | None = None, clean_edges: bool = False,
           stride: int = 1) -> Path:
    """Write one format (module docstring); returns the file or folder written."""
    ws = Path(ws)
    if fmt not in FORMATS:
        raise UsageError(f"`format={fmt}`: use one of {', '.join(FORMATS)}")
    if fmt in ("colmap", "tum", "json"):
        return _export_cameras(ws, fmt, out)
    results = load_results(ws)
    if clean_edges:
        results = clean_results(results)
    depth = results.depth
    root = Path(out) if out else ws / "out"
    if fmt == "exr":
        target = root / "depth_exr"
        for name, d in zip(results.names, depth, strict=True):
            write_exr(target / f"{name}.exr", d)
    elif fmt == "png16":
        target = root / "depth_png16"
        unit = float(np.max(depth)) / 65535.0
        for name, d in zip(results.names, depth, strict=True):
            write_png16(target / f"{name}.png", np.clip(np.rint(d / unit), 0, 65535).astype(np.uint16))
        atomic_write_json(target / "scale.json", {"depth_per_unit": unit, "note": "depth = value * depth_per_unit, "
                                                  "in the workspace's units (cameras.json); 0 = no depth"})
    elif fmt == "ply":
        if stride < 1:
            raise UsageError(f"`stride={stride}`: must be at least 1")
        target = root / "points"
        for i, name in enumerate(results.names):
            X = world_points(depth[i], results.K[i], results.world_from_cam[i])[::stride, ::stride]
            write_ply(target / f"{name}.ply", X.reshape(-1, 3), results.images[i][::stride, ::stride].reshape(-1, 3))
    else:
        if results.scene_flow is None:
            raise MissingInput(f"{ws / 'scene_flow'}: no scene flow in this workspace; rerun its optimize stage")
        target = root / "scene_flow.npz"
        save_npz(target, scene_flow=results.scene_flow.astype(np.float32), names=np.array(results.names[:-1]))
    log.info("export: wrote %s (%s)", target, fmt)
    return target


def _export_cameras(ws: Path, fmt: str, out: str | Path | None) -> Path:
    layout = WorkspaceLayout(ws)
    path = layout.cameras_file
    if not path.is_file():
        raise MissingInput(f"{path}: no cameras yet; run `dynadepth run INPUT -o {ws} --until cameras` (or "
                           "`--until scale` for cameras in the depth's units)")
    if path != layout.scaled_cameras_file:
        log.warning("export: %s holds the cameras stage's cameras, in their own units (SfM's scale): the scale "
                    "stage brings them to the depth's units (`until=scale`)", path)
    cams = load_json(path)
    default = {"colmap": "colmap", "tum": "cameras_tum.txt", "json": "cameras.json"}[fmt]
    target = Path(out) if out else ws / "export" / default
    times = None
    frames_json = layout.frames_file
    if frames_json.is_file():
        times = [r["time"] for r in json.loads(frames_json.read_text())["frames"]][: len(cams)]
    return export_cameras(cams, fmt, target, times)
