"""The masks stage: moving regions (given, or the flow's epipolar and parallax tests), burnt-in overlays
(merged into the masks: neither fits a static 3D point, and WS/masks/overlay.png keeps them apart) and
what the camera does (WS/masks/camera_motion.json)."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from dynadepth.io.atomic import atomic_write_json
from dynadepth.io.images import write_image
from dynadepth.prepare import camera_motion, priors
from dynadepth.prepare import masks as mask_io
from dynadepth.prepare.calibration import self_calibrated
from dynadepth.prepare.workspace import content_digest
from dynadepth.stages.base import Run, Stage

log = logging.getLogger(__name__)

def settings(run: Run) -> dict:
    options = run.options
    out = {"masks": str(Path(options.masks).resolve()) if options.masks else "auto",
           "intrinsics": options.intrinsics, "overlay": options.overlay_mask,
           "camera_motion": options.camera_motion}
    if options.masks and Path(options.masks).is_dir():
        out["content"] = content_digest(Path(options.masks))
    if options.overlay_mask not in ("auto", "none") and Path(options.overlay_mask).is_file():
        out["overlay_content"] = content_digest(Path(options.overlay_mask))
    return out


def after(run: Run) -> tuple[str, ...]:
    """The parallax test reads the prior, except when it comes after the cameras or masks are given."""
    reads_prior = not run.prior_after_cameras and not run.options.masks
    return ("frames", "flow") + (("prior",) if reads_prior else ())


def compute(run: Run) -> None:
    options, ws, names, gaps = run.options, run.ws, run.names, run.gaps
    size, flow = run.size, ws.flow_dir
    if options.overlay_mask == "none":
        overlay, overlay_record = np.zeros(size, bool), {"method": "none", "fraction": 0.0}
    elif options.overlay_mask == "auto":
        overlay, overlay_record = camera_motion.detect_overlay(run.frames, flow, gaps)
    else:
        overlay = camera_motion.read_overlay_mask(Path(options.overlay_mask), size)
        overlay_record = {"method": str(Path(options.overlay_mask).resolve()), "fraction": float(overlay.mean())}
    if options.masks:
        masks = mask_io.read_user_masks(Path(options.masks), names, run.sources, size)
    else:
        masks = mask_io.motion_masks(flow, len(names), size, gaps)
    motion = camera_motion.classify_camera_motion(flow, len(names), size, masks | overlay, gaps)
    if options.camera_motion != "auto":
        if motion["kind"] != options.camera_motion:
            log.info("camera motion: the flow looks %s; `camera_motion=%s` is followed", motion["kind"],
                     options.camera_motion)
        motion |= {"measured": motion["kind"], "kind": options.camera_motion}
    log.info("camera motion: %s (%s)", motion["kind"], ", ".join(
        f"{k} {v:.3g}" if isinstance(v, float) else f"{k} {v}" for k, v in motion.items() if k != "kind"))
    if not options.masks and not run.prior_after_cameras and motion["kind"] == "translating":
        # the parallax test needs a translation to compare the flow's parallax with the prior's
        K = run.K_hint if run.K_hint is not None else self_calibrated(flow, names, size, gaps, masks)
        if K is not None:
            prior = priors.load_prior(ws, names, aligned=False)
            masks = mask_io.motion_masks(flow, len(names), size, gaps, prior=prior, K=K)
    moving = float(masks.mean())
    masks |= overlay
    mask_io.write_masks(ws.masks_dir, names, masks)
    write_image(ws.masks_dir / mask_io.OVERLAY_FILE, overlay.astype(np.uint8) * 255)
    atomic_write_json(ws.masks_dir / camera_motion.RECORD_FILE, {"camera_motion": motion, "overlay": overlay_record})
    log.info("masks: %.1f%% of pixels marked moving, %.2f%% overlay", 100 * moving, 100 * overlay.mean())


STAGE = Stage("masks", settings, after, compute, version=3)  # 3: coarser parallax scale search
