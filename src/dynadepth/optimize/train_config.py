"""The one place a run's training config is resolved, in two steps:

1. :func:`requested_config` (before any stage, from the command line): the preset, what the preset
   changes for the kind of prior (its registry entry's ``adjustments``), the fields given (``--motion``,
   ``--depth-model``, ...), ``--set``, then what the preset changes for the depth model (its entry's
   ``adjustments``), except fields set by hand.
2. :func:`trained_config` (once the cameras exist): what an estimated flow changes
   (:data:`dynadepth.config.ESTIMATED_FLOW_ADJUSTMENTS`) and what a camera without parallax changes
   (:data:`dynadepth.config.CAMERA_MOTION_ADJUSTMENTS`), both except fields set by hand, then the clip's
   length (:meth:`TrainConfig.for_clip` over the trained frames).

The optimize stage fingerprints the result of step 2 and trains with exactly it; a clip trained in
segments gives each segment ``for_clip`` of its own length (the trainer's only change).
"""

from __future__ import annotations

import logging

from dynadepth.config import TrainConfig, camera_motion_adjustment, estimated_flow_adjustment, make_config
from dynadepth.optimize.depth_models import DEPTH_MODELS
from dynadepth.optimize.inputs import trained_range
from dynadepth.prepare import priors
from dynadepth.prepare.cameras import Cameras
from dynadepth.prepare.flow_estimators import parse_flow

log = logging.getLogger(__name__)


def prior_adjustment(preset: str, prior: str | None) -> dict:
    """What ``preset`` changes for ``prior`` (a --prior SPEC; its registry entry's adjustments); {} for most."""
    kind = priors.PRIORS.get((prior or "").partition(":")[0])
    return dict(kind.adjustments.get(preset, {})) if kind is not None else {}


def requested_config(preset: str = "fast", overrides: list[str] | None = None, prior: str | None = None,
                     **fields) -> TrainConfig:
    """The config a run is asked for (step 1 above)."""
    models = {name: dict(kind.adjustments.get(preset, {})) for name, kind in DEPTH_MODELS.items()}
    return make_config(preset, overrides, adjustments=prior_adjustment(preset, prior), model_adjustments=models,
                       **fields)


def trained_config(config: TrainConfig, cams: Cameras, fields_set: tuple[str, ...] = (), flow: str = "gt",
                   preset: str = "fast") -> TrainConfig:
    """The config the optimize stage fingerprints and trains with (step 2 above), for the cameras
    ``cams`` (WS/cameras.json) and the run's resolved ``flow`` (a --flow SPEC) under ``preset``."""
    if not parse_flow(flow).kind.from_input:
        config, changes = estimated_flow_adjustment(config, preset, fields_set)
        if changes:
            log.info("optimize: with an estimated flow (%s): %s (`set` overrides)", flow,
                     ", ".join(f"{k}={v}" for k, v in changes.items()))
    if cams.source == "rotation":
        kind = cams.extra.get("camera_motion", {}).get("kind", "rotating")
        config, changes = camera_motion_adjustment(config, kind, fields_set)
        if changes:
            log.info("optimize: a %s camera gives no parallax to place moving objects by: %s (`set` overrides)",
                     kind, ", ".join(f"{k}={v}" for k, v in changes.items()))
    return config.for_clip(len(trained_range(cams)))
