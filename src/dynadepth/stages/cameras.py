"""The cameras stage (WS/sfm/cameras_raw.json, WS/sfm/): the poses and intrinsics of every frame from the
--cameras source (:mod:`dynadepth.prepare.camera_sources`: computed by SfM or from the flow's homographies,
a Sintel-layout folder's, or imported). Frames not registered at the ends of the clip are trimmed. The scale
stage brings them to the prior's units in WS/cameras.json."""

from __future__ import annotations

import logging

from dynadepth.prepare import cameras as cam_io
from dynadepth.prepare import masks as mask_io
from dynadepth.prepare.camera_sources import CameraContext
from dynadepth.stages.base import Run, Stage

log = logging.getLogger(__name__)

def settings(run: Run) -> dict:
    options = run.options
    source, arg = options.camera_spec
    return {"cameras": options.cameras, "intrinsics": options.intrinsics} | source.settings(
        arg, options.refine_cameras)


def after(run: Run) -> tuple[str, ...]:
    """A source that reads the prior (SfM's mask refinement) comes after it, unless the prior comes after it."""
    reads_prior = not run.prior_after_cameras and run.options.camera_spec[0].reads_prior
    return ("frames", "masks") + (("prior",) if reads_prior else ())


def context(run: Run) -> CameraContext:
    options = run.options
    return CameraContext(run.ws, run.names, run.meta, run.size, run.gaps, run.K_hint, options.intrinsics, run.source,
                         masks_given=bool(options.masks), refine=options.refine_cameras,
                         prior_after_cameras=run.prior_after_cameras)


def compute(run: Run) -> None:
    names = run.names
    source, arg = run.options.camera_spec
    cams = source.compute(arg, context(run))
    registered = int(cams.registered.sum())
    first, last = cam_io.registered_range(cams)
    if first > 0 or last < len(names):
        log.warning("cameras: frames %s-%s are not registered at the ends of the clip and are trimmed",
                    ", ".join(names[:first]) or "-", ", ".join(names[last:]) or "-")
    refined = (run.ws.sfm_dir / "masks")  # SfM's second pass sharpened the masks stage's: the run's masks from here on
    masks = "sfm/masks" if mask_io.covers(refined, names) else "masks"
    cams.extra = {"trim": [first, last], "registered_count": registered, mask_io.MASKS_KEY: masks} | (
        {"camera_motion": cams.extra["camera_motion"]} if "camera_motion" in cams.extra else {})
    cams.names = list(names)
    cams.save(run.ws.raw_cameras_file)


STAGE = Stage("cameras", settings, after, compute, version=3)  # 3: the second pass triangulates from the first's poses
