"""The cameras stage (WS/cameras.json, WS/sfm/): a translating camera's poses and intrinsics from SfM
(with automatic masks a second pass triangulating again with sharper masks, then refined with the flow's
tracks), a turning or standing camera's
from the flow's homographies (no SfM), or imported (the input's ground truth, a cameras.json, a COLMAP
model, a TUM trajectory). Frames not registered at the ends of the clip are trimmed."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from dynadepth.io.errors import FormatError, MissingInput, UsageError
from dynadepth.prepare import cameras as cam_io
from dynadepth.prepare import masks as mask_io
from dynadepth.prepare import priors
from dynadepth.prepare.refine import refine_cameras
from dynadepth.prepare.rotation import rotation_cameras
from dynadepth.prepare.sfm import refit_sfm, run_sfm
from dynadepth.prepare.workspace import content_digest
from dynadepth.runtime import colmap_threads, colmap_workers
from dynadepth.stages.base import Run, Stage
from dynadepth.stages.masks import camera_motion_record, self_calibrated

log = logging.getLogger(__name__)

def settings(run: Run) -> dict:
    options = run.options
    out = {"cameras": options.cameras, "intrinsics": options.intrinsics}
    if options.cameras == "sfm":
        out["refine"] = options.refine_cameras  # with the flow's tracks (prepare/refine.py)
    if options.cameras not in ("sfm", "gt") and Path(options.cameras).exists():
        out["content"] = content_digest(Path(options.cameras))
    return out


def after(run: Run) -> tuple[str, ...]:
    """SfM reads the prior (the masks' refinement) unless the prior comes after it."""
    reads_prior = not run.prior_after_cameras and run.options.cameras == "sfm"
    return ("frames", "masks") + (("prior",) if reads_prior else ())


def compute(run: Run) -> None:
    options, names, meta = run.options, run.names, run.meta
    h, w = run.size
    if options.cameras == "sfm":
        cams = _sfm_cameras(run)
    elif options.cameras == "gt":
        stems = [Path(r["source_file"]).stem for r in meta["frames"]]
        cams = cam_io.load_sintel_cameras(run.source, stems, names).resized(h, w)
    else:
        cams = _imported(run, Path(options.cameras)).resized(h, w)
    registered = int(cams.registered.sum())
    first, last = cam_io.registered_range(cams)
    if first > 0 or last < len(names):
        log.warning("cameras: frames %s-%s are not registered at the ends of the clip and are trimmed",
                    ", ".join(names[:first]) or "-", ", ".join(names[last:]) or "-")
    cams.extra = {"trim": [first, last], "registered_count": registered} | (
        {"camera_motion": cams.extra["camera_motion"]} if "camera_motion" in cams.extra else {})
    cams.names = list(names)
    cams.save(run.ws.path("sfm", "cameras_raw.json"))
    cams.save(run.ws.path("cameras.json"))


def _imported(run: Run, path: Path) -> cam_io.Cameras:
    """--cameras FILE: a COLMAP model folder, a cameras.json or a TUM trajectory, one camera per frame."""
    names, meta = run.names, run.meta
    if not path.exists():
        raise MissingInput(f"--cameras {path}: no such file or folder (sfm, gt, a cameras.json, a "
                                "COLMAP model folder or a TUM trajectory)")
    if path.is_dir():
        stems = [Path(r["source_file"]).stem for r in meta["frames"] if r.get("source_file")]
        cams = cam_io.load_colmap(path, names, stems if len(stems) == len(names) else None)
    elif path.suffix.lower() == ".json":
        cams = cam_io.load_json(path)
    else:
        K = cam_io.parse_intrinsics(run.options.intrinsics)
        cams = cam_io.load_tum(path, names, [_timestamp(r) for r in meta["frames"]], K,
                               tuple(meta["original_size"]))
    if len(cams) != len(names):
        raise FormatError(path, f"{len(cams)} cameras for {len(names)} frames",
                          "give one camera per selected frame (check --start/--end/--stride)")
    return cams


def _timestamp(record: dict) -> float:
    stem = Path(record.get("source_file") or "").stem
    try:
        return float(stem)
    except ValueError:
        return float(record["time"])


def _sfm_cameras(run: Run) -> cam_io.Cameras:
    """Translating cameras: two passes when the masks are automatic: SfM with the first masks, masks
    refined with those poses, the points triangulated again with the refined masks from those poses and
    adjusted (prepare/sfm.py: refit_sfm); then the poses refined with the flow's
    tracks (prepare/refine.py). Rotating or static cameras: prepare/rotation.py (no SfM)."""
    ws, names, size, gaps, K_hint = run.ws, run.names, run.size, run.gaps, run.K_hint
    masks = mask_io.read_masks(ws.path("masks"), names)
    motion = camera_motion_record(ws)["camera_motion"]
    if motion["kind"] != "translating":
        return _rotation_cameras(run, masks, motion)
    focal = None
    if K_hint is None:
        K_guess = self_calibrated(ws, names, size, gaps, masks)
        focal = None if K_guess is None else float(K_guess[0, 0])
    cams = run_sfm(ws.path("frames"), names, masks, ws.path("sfm"), size, K=K_hint, focal=focal,
                   threads=colmap_threads(), parallel=colmap_workers())
    if not run.options.masks:
        masks = _refine_masks(run, masks, cams)
        log.info("sfm: second pass with the refined masks, from the first pass's poses")
        cams = refit_sfm(ws.path("frames"), names, masks, ws.path("sfm"), size, K=K_hint, threads=colmap_threads(),
                         parallel=colmap_workers())
    if run.options.refine_cameras:
        cams = refine_cameras(ws.path("sfm"), names, ws.path("flow"), masks, gaps, K_hint is None, cams)
    cams.extra["camera_motion"] = motion
    return cams


def _rotation_cameras(run: Run, masks: np.ndarray, motion: dict) -> cam_io.Cameras:
    if run.prior_after_cameras:
        raise UsageError(f"{run.ws.root}: the camera "
                         f"{'only turns' if motion['kind'] == 'rotating' else 'stands still'}"
                         " (see WS/masks/camera_motion.json), so SfM has no parallax to triangulate and --prior sfm "
                         "has no points to densify; use a depth network prior (the default hf prior, or "
                         "--prior onnx:FILE), or --camera-motion translating if the camera does travel")
    log.info("cameras: a %s camera: focal length and rotations from the flow's homographies, no SfM", motion["kind"])
    prior = priors.load_prior(run.ws, run.names, aligned=False)
    cams, record = rotation_cameras(run.ws.path("flow"), run.names, run.size, masks, run.gaps, motion["kind"],
                                    run.K_hint, prior)
    cams.extra["camera_motion"] = motion | {"fit": record}
    return cams


def _refine_masks(run: Run, masks: np.ndarray, cams: cam_io.Cameras) -> np.ndarray:
    """The automatic masks sharpened with the first SfM pass's poses (written to WS/sfm/masks)."""
    ws, names = run.ws, run.names
    prior = None if run.prior_after_cameras else priors.load_prior(ws, names, aligned=False)
    poses = list(zip(cams.K, cams.world_from_cam, strict=True))
    refined = mask_io.motion_masks(ws.path("flow"), len(names), run.size, run.gaps, prior=prior, K=cams.K[0],
                                   cameras=poses)
    overlay = mask_io.read_overlay(ws.root)
    if overlay is not None:
        refined |= overlay
    if refined.mean() > 1.2 * masks.mean() + 0.02:
        # Poses too poor to sharpen the masks (typically a wrong focal length): keep the first masks.
        log.info("masks: refinement with the first poses marks %.1f%% moving (was %.1f%%); keeping the first masks",
                 100 * refined.mean(), 100 * masks.mean())
        refined = masks
    else:
        log.info("masks refined with the first poses: %.1f%% moving (was %.1f%%)", 100 * refined.mean(),
                 100 * masks.mean())
    mask_io.write_masks(ws.path("sfm", "masks"), names, refined)
    return refined


STAGE = Stage("cameras", settings, after, compute, version=3)  # 3: the second pass triangulates from the first's poses
