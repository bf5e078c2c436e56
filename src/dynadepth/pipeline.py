"""The stage orchestrator: INPUT -> frames -> flow -> prior -> masks -> cameras -> scale -> optimize.

Each stage (a module of :mod:`dynadepth.stages`) writes into the workspace (atomically, item by item)
and records a fingerprint in WS/stages.json (:mod:`dynadepth.prepare.workspace`): a finished stage whose
settings and inputs did not change is skipped, an interrupted one continues. This module resolves the
options' defaults once, orders the stages (the ``sfm`` prior needs the cameras, so with it the prior
stage runs after the cameras stage) and stops after ``--until``.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import time
from pathlib import Path

from dynadepth.config import TrainConfig
from dynadepth.io.errors import UsageError
from dynadepth.model.motion import motion_kind
from dynadepth.optimize.depth_models import parse_depth_model
from dynadepth.optimize.inputs import ClipInputs, load_workspace
from dynadepth.prepare import camera_motion, camera_sources, priors
from dynadepth.prepare import cameras as cam_io
from dynadepth.prepare import flow as flow_io
from dynadepth.prepare import flow_estimators as flows
from dynadepth.prepare.frames import input_kind
from dynadepth.prepare.workspace import STAGES, Workspace, expected_bytes, locked, remove_temporary_files
from dynadepth.progress import log_to_file
from dynadepth.stages import cameras, flow, frames, masks, optimize, prior, scale
from dynadepth.stages.base import ResolvedOptions, Run, RunOptions, Stage

__all__ = ["RunOptions", "resolve_options", "run", "stage_order", "training_inputs"]

log = logging.getLogger(__name__)


def stage_order(options: ResolvedOptions) -> list[Stage]:
    """The stages in the order they run."""
    if options.prior_spec[0].after_cameras:  # the sfm prior densifies the cameras' sparse points
        return [frames.STAGE, flow.STAGE, masks.STAGE, cameras.STAGE, prior.STAGE, scale.STAGE, optimize.STAGE]
    return [frames.STAGE, flow.STAGE, prior.STAGE, masks.STAGE, cameras.STAGE, scale.STAGE, optimize.STAGE]


def resolve_options(options: RunOptions, source: Path) -> ResolvedOptions:
    """Every default filled in for this kind of input, checked before any stage runs."""
    kind = input_kind(source)
    sintel = kind == "sintel"
    out = ResolvedOptions(**{f.name: getattr(options, f.name) for f in dataclasses.fields(RunOptions)})
    out.cameras = options.cameras or camera_sources.default_cameras(sintel)
    out.flow = options.flow or ("gt" if sintel else "dis")
    if options.prior is None:
        out.prior = "simulated" if sintel and (source / "prior").is_dir() else priors.DEFAULT_VIDEO_PRIOR
    if options.gt is None and sintel and (source / "depth").is_dir():
        out.gt = str(source)
    if options.masks is None and sintel and (source / "dynamic_mask").is_dir():
        out.masks = str(source / "dynamic_mask")  # a Sintel-layout folder's motion masks
    if options.camera_motion not in ("auto", *camera_motion.KINDS[:2]):
        raise UsageError(f"`camera_motion={options.camera_motion}`: use auto, translating or rotating")
    if options.until is not None and options.until not in STAGES:
        raise UsageError(f"`until={options.until}`: unknown stage; stages: {', '.join(STAGES)}")
    if not sintel:
        needs = ([f"`cameras={out.cameras}`"] * out.camera_spec[0].needs_sintel
                 + [f"`flow={out.flow}`"] * out.flow_spec.kind.from_input
                 + [f"`prior={out.prior}`"] * out.prior_spec[0].needs_sintel)
        if needs:
            raise UsageError(f"{source}: {' and '.join(needs)} {'needs' if len(needs) == 1 else 'need'} a "
                             "Sintel-layout folder (with clean/ and camdata_left/, as `dynadepth synth` writes)")
    if out.until != "frames":  # nothing is computed for a flow or prior that cannot run
        flows.check_available(out.flow)
        flows.refinement(out.flow, out.flow_refine)
    if out.until not in ("frames", "flow"):
        priors.check_available(out.prior)
    return out


def _lens(options: ResolvedOptions) -> None:
    """The lens the frames are undistorted with: --intrinsics with distortion terms, or the camera of a
    COLMAP model given as --cameras."""
    distortion = cam_io.parse_distortion(options.intrinsics)
    K = cam_io.parse_intrinsics(options.intrinsics)
    if distortion is not None and K is not None:
        options.selection.undistort = (K, distortion)
    elif options.intrinsics is None:
        source, arg = options.camera_spec
        lens = source.lens(arg)
        if lens is not None:
            log.info("cameras: %s has a %s camera with distortion %s: the frames are undistorted with it",
                     options.cameras, lens.model, ", ".join(f"{v:.4g}" for v in lens.distortion))
            options.selection.undistort = (lens.K, lens.distortion)
            options.selection.undistort_size = lens.size


def run(input_path: str | Path, workspace: str | Path, config: TrainConfig, preset: str = "fast",
        resume: bool = True, require_checkpoint: bool = False, options: RunOptions | None = None) -> dict:
    """Run every stage for a video file, an image folder or a Sintel-layout folder.

    Returns the metrics when ground truth is available (and writes WS/metrics.json), else {}.
    With ``resume`` an existing checkpoint is continued (bit-for-bit); with ``require_checkpoint`` its
    absence is an error.
    """
    start = time.perf_counter()
    source = Path(input_path)
    options = resolve_options(options or RunOptions(), source)
    if options.until in (None, "optimize"):  # the models the optimize stage builds, before any stage runs
        motion_kind(config.motion.model)
        parse_depth_model(config.depth.model).check(options.prior)
    root = Path(workspace)
    with locked(root), log_to_file(root / "run.log"):
        remove_temporary_files(root)
        return _run_locked(source, Workspace(root, force=options.force or (None if resume else "optimize")),
                           config, preset, require_checkpoint, options, start)


def _run_locked(source: Path, ws: Workspace, config: TrainConfig, preset: str, require_checkpoint: bool,
                options: ResolvedOptions, start: float) -> dict:
    """The stages of :func:`run` in a workspace it holds the lock of."""
    log.info("run: %s -> %s (preset %s, flow %s, prior %s, cameras %s)", source, ws.root, preset, options.flow,
             options.prior, options.cameras)
    _lens(options)
    state = Run(ws, source, options, config, preset, require_checkpoint, start)
    for stage in stage_order(options):
        notes = stage.notes(state) if stage.notes else None
        with ws.stage(stage.name, stage.fingerprinted(state), after=stage.after(state), notes=notes) as todo:
            if todo:
                stage.compute(state)
        if stage.name == "frames":
            n, (height, width) = len(state.meta["frames"]), state.size
            ws.expected_bytes = expected_bytes(n, height, width, 2 * len(flow_io.frame_pairs(n, state.gaps)))
            ws.check_space()
        if stage.name == options.until:
            break
    if options.until not in (None, "optimize"):
        return {}
    if state.metrics is not None:
        return state.metrics
    metrics_path = ws.metrics_file  # the optimize stage was up to date
    return json.loads(metrics_path.read_text()) if metrics_path.is_file() else {}


def training_inputs(input_path: str | Path, workspace: str | Path, config: TrainConfig,
                    gt: str | None = None) -> ClipInputs:
    """The clip as a run trains on it: every stage up to the scale stage into ``workspace`` (reused while
    its settings hold), then the one loader, :func:`dynadepth.optimize.inputs.load_workspace`."""
    run(input_path, workspace, config, options=RunOptions(until="scale"))
    return load_workspace(Workspace(workspace), config.schedule.gaps, gt=gt)
