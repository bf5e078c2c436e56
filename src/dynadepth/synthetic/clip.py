"""Render a scene into a clip held in memory, and write it as a Sintel-layout folder."""

from __future__ import annotations

import logging
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from dynadepth.io.atomic import atomic_write_json, save_npy, save_npz
from dynadepth.io.colormap import colorize_depth, colorize_flow
from dynadepth.io.errors import CannotRun
from dynadepth.io.images import to_uint8, write_image
from dynadepth.io.sintel import (
    EXACT_FLOW_DIR,
    EXACT_SCENE_FLOW_DIR,
    EXACT_SCENE_FLOW_GAPS,
    frame_name,
    pair_file,
    write_cam,
    write_dpt,
    write_flo,
)
from dynadepth.io.video import write_video
from dynadepth.progress import Progress
from dynadepth.synthetic.prior import PriorConfig, simulate_prior
from dynadepth.synthetic.render import MitsubaRenderer
from dynadepth.synthetic.scene import Scene, logo_overlay

log = logging.getLogger(__name__)


EXACT_FLOW_GAPS = (1, 2, 4, 6, 8)
"""Frame gaps of the exact flow a synthetic folder holds, both directions (``synth --flow-gaps``): the
training's and the motion masks' gaps at stride 1."""

@dataclass
class SyntheticClip:
    """A rendered scene with its ground truth, all (N, ...) numpy arrays over the N frames.

    ``flow(i, j)`` and ``scene_flow(i, j)`` give exact correspondences between any two frames.
    """

    scene: Scene
    rgb: np.ndarray  # (N, H, W, 3) float32 in [0, 1]
    depth: np.ndarray  # (N, H, W) float32 z-depth
    K: np.ndarray  # (N, 3, 3) float64
    world_from_cam: np.ndarray  # (N, 4, 4) float64
    dynamic_mask: np.ndarray  # (N, H, W) bool
    object_index: np.ndarray  # (N, H, W) int16, -1 where no surface
    prior: np.ndarray  # (N, H, W) float32, the SIMULATED single-frame prior
    prior_info: dict = field(default_factory=dict)
    render_seconds: float = 0.0
    overlay_mask: np.ndarray | None = None  # (H, W) bool: pixels of a burnt-in logo (scene.logo), else None
    render_info: dict = field(default_factory=dict)  # the renderer and its settings
    _adjacent_flow: dict = field(default_factory=dict, repr=False)

    @property
    def frames(self) -> int:
        return len(self.rgb)

    def flow(self, i: int, j: int) -> tuple[np.ndarray, np.ndarray]:
        """Exact flow i -> j (H, W, 2) and target visibility (H, W) bool; see Scene.flow (adjacent pairs,
        written twice to a Sintel folder, are computed once)."""
        if abs(i - j) != 1:
            return self.scene.flow(i, j)
        if (i, j) not in self._adjacent_flow:
            self._adjacent_flow[(i, j)] = self.scene.flow(i, j)
        return self._adjacent_flow[(i, j)]

    def scene_flow(self, i: int, j: int) -> np.ndarray:
        """Exact world-space scene flow S_{i->j} (H, W, 3) of frame i's pixels."""
        return self.scene.scene_flow(i, j)

    def meta(self) -> dict:
        return self.scene.describe() | {"prior": self.prior_info, "render": self.render_info}


def _progress(iterable, desc: str, total: int):
    return tqdm(iterable, desc=desc, total=total, disable=not sys.stderr.isatty(), leave=False)


PHOTOREAL_SPP = 8
"""Path-tracing samples per pixel of a physically rendered frame (then denoised)."""


def render_clip(scene: Scene, prior_config: PriorConfig | None = None, spp: int = PHOTOREAL_SPP,
                denoise: bool = True) -> SyntheticClip:
    """Render every frame of ``scene`` with ground truth and the simulated prior: a scene whose objects all
    have materials with Mitsuba (``spp`` samples per pixel, denoised), any other with the ray caster."""
    start = time.perf_counter()
    n = scene.frames
    if scene.photoreal:
        renderer = MitsubaRenderer(scene, spp=spp, denoise=denoise)
        paint = renderer.render
        info = {"renderer": "mitsuba", "variant": renderer.mi.variant(), "spp": spp, "max_depth": renderer.max_depth,
                "denoise": "oidn" if denoise else None}
    else:
        paint, info = scene.render_rgb, {"renderer": "raycast", "supersample": scene.supersample}
    frames = []
    with Progress(f"render {scene.name}", n, "frames", log) as bar:
        for i in range(n):
            frames.append(paint(i))
            bar.update()
    rgb = np.stack(frames)
    if scene.photoreal:
        info["exposure"] = renderer.exposure
    overlay = None
    if scene.logo:
        overlay, colour = logo_overlay(scene.height, scene.width)
        rgb[:, overlay] = colour[overlay]
    depth = np.stack([scene.depth(i) for i in range(n)])
    object_index = np.stack([scene.truth(i).object_index for i in range(n)]).astype(np.int16)
    if np.any(object_index < 0):
        raise CannotRun(f"scene {scene.name}: {int((object_index < 0).sum())} pixels see no surface")
    dynamic = np.stack([scene.dynamic_mask(i) for i in range(n)])
    # the prior errs per moving thing: the limbs of one figure together
    prior, prior_info = simulate_prior(depth, scene.group_of[object_index], scene.moving_objects, scene.seed,
                                       prior_config)
    clip = SyntheticClip(
        scene=scene, rgb=rgb, depth=depth.astype(np.float32), K=np.repeat(scene.K[None], n, axis=0),
        world_from_cam=np.stack([scene.world_from_cam(i) for i in range(n)]), dynamic_mask=dynamic,
        object_index=object_index, prior=prior, prior_info=prior_info,
        render_seconds=time.perf_counter() - start, overlay_mask=overlay, render_info=info)
    log.info("rendered %s: %d frames %dx%d in %.1f s", scene.name, n, scene.height, scene.width,
             clip.render_seconds)
    return clip


def write_sintel_folder(clip: SyntheticClip, out_dir: str | Path, previews: bool = False,
                        flow_gaps: tuple[int, ...] = EXACT_FLOW_GAPS) -> Path:
    """Write the clip in MPI Sintel layout (see README.md), every file atomically.

    clean/ depth/ camdata_left/ flow/ (i -> i+1, N - 1 files) occlusions/ (255: not visible in i+1)
    dynamic_mask/ prior/ (simulated, .npy float32 depth) video.mp4 meta.json (overlay_mask.png: a burnt-in
    logo's pixels, 255, when the scene has one), and with ``previews``
    a preview/ folder of colour-mapped depth, prior and flow. Beyond MPI Sintel's layout, what runs with
    ``--flow gt`` and their scoring read: exact_flow/ (every pair i <-> i + k, k in ``flow_gaps``) and
    exact_scene_flow/ (i -> i + k, k in EXACT_SCENE_FLOW_GAPS), named by :func:`dynadepth.io.sintel.pair_file`.
    """
    out = Path(out_dir)
    n = clip.frames
    near, far = float(np.percentile(clip.depth, 1)), float(np.percentile(clip.depth, 99))
    for i in _progress(range(n), "write", n):
        name = frame_name(i)
        write_image(out / "clean" / f"{name}.png", clip.rgb[i])
        write_dpt(out / "depth" / f"{name}.dpt", clip.depth[i])
        cam_from_world = np.linalg.inv(clip.world_from_cam[i])
        write_cam(out / "camdata_left" / f"{name}.cam", clip.K[i], cam_from_world)
        write_image(out / "dynamic_mask" / f"{name}.png", clip.dynamic_mask[i].astype(np.uint8) * 255)
        save_npy(out / "prior" / f"{name}.npy", clip.prior[i])
        if i + 1 < n:
            flow, visible = clip.flow(i, i + 1)
            write_flo(out / "flow" / f"{name}.flo", flow)
            write_image(out / "occlusions" / f"{name}.png", (~visible).astype(np.uint8) * 255)
            if previews:
                write_image(out / "preview" / f"flow_{name}.png", colorize_flow(flow))
        if previews:
            write_image(out / "preview" / f"depth_{name}.png", colorize_depth(clip.depth[i], near, far))
            write_image(out / "preview" / f"prior_{name}.png", colorize_depth(clip.prior[i], near, far))
    if previews:
        write_image(out / "preview" / "overview.png", overview_image(clip, near, far))
    write_exact_flow(clip, out, flow_gaps)
    if clip.overlay_mask is not None:
        write_image(out / "overlay_mask.png", clip.overlay_mask.astype(np.uint8) * 255)
    write_video(out / "video.mp4", to_uint8(clip.rgb), fps=clip.scene.fps)
    atomic_write_json(out / "meta.json", clip.meta())
    log.info("wrote %s", out)
    return out


def write_exact_flow(clip: SyntheticClip, out: Path, gaps: tuple[int, ...]) -> None:
    """exact_flow/ for every pair at ``gaps`` both ways and exact_scene_flow/ at EXACT_SCENE_FLOW_GAPS (float32)."""
    n = clip.frames
    pairs = [(i, i + k) for k in sorted(set(gaps)) for i in range(n - k)]
    with Progress(f"exact flow {clip.scene.name}", len(pairs), "pairs", log) as bar:
        for i, j in pairs:
            for a, b in ((i, j), (j, i)):
                flow, visible = clip.flow(a, b)
                save_npz(pair_file(out / EXACT_FLOW_DIR, a, b), flow=flow.astype(np.float32), visible=visible)
            bar.update()
    for k in EXACT_SCENE_FLOW_GAPS:
        for i in range(n - k):
            save_npz(pair_file(out / EXACT_SCENE_FLOW_DIR, i, i + k),
                     scene_flow=clip.scene_flow(i, i + k).astype(np.float32))


def overview_image(clip: SyntheticClip, near: float, far: float, rows: int = 4) -> np.ndarray:
    """A contact sheet: for a few frames, colour | depth | simulated prior | flow | dynamic mask."""
    n = clip.frames
    picks = np.unique(np.linspace(0, n - 2 if n > 1 else 0, min(rows, n)).round().astype(int))
    lines = []
    for i in picks:
        flow = clip.flow(i, i + 1)[0] if i + 1 < n else np.zeros((*clip.depth.shape[1:], 2))
        mask = np.repeat(clip.dynamic_mask[i][..., None] * 255, 3, axis=2).astype(np.uint8)
        tiles = [to_uint8(clip.rgb[i]), colorize_depth(clip.depth[i], near, far),
                 colorize_depth(clip.prior[i], near, far), colorize_flow(flow), mask]
        lines.append(np.concatenate(tiles, axis=1))
    return np.concatenate(lines, axis=0)
