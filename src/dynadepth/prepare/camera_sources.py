"""Where the cameras come from: the ``--cameras`` registry (:data:`CAMERA_SOURCES`) and each source's
computation.

- ``sfm``: computed from the frames. A translating camera gets pycolmap SfM with the moving regions
  masked (:mod:`dynadepth.prepare.sfm`; with automatic masks a second pass triangulates again with masks
  sharpened by the first pass's poses), then its poses refined with the flow's tracks
  (:mod:`dynadepth.prepare.refine`); a turning or standing camera gets its focal length and rotations from
  the flow's homographies (:mod:`dynadepth.prepare.rotation`, no SfM).
- ``gt``: a Sintel-layout folder's ``camdata_left/*.cam`` files.
- ``FILE``: imported, one camera per frame: a ``cameras.json``, a COLMAP model folder or a TUM trajectory.

Each source is a :class:`CameraSource`: its spec, what the cameras stage fingerprints for it, whether it
reads the prior, whether it needs a Sintel-layout input or undistorts the frames, and how it computes the
cameras from a :class:`CameraContext`. A new source is one more ``register_camera_source`` call.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dynadepth.io.errors import FormatError, MissingInput, UsageError
from dynadepth.prepare import cameras as cam_io
from dynadepth.prepare import masks as mask_io
from dynadepth.prepare import priors
from dynadepth.prepare.calibration import self_calibrated
from dynadepth.prepare.camera_motion import camera_motion_record
from dynadepth.prepare.refine import refine_cameras
from dynadepth.prepare.rotation import rotation_cameras
from dynadepth.prepare.sfm import refit_sfm, run_sfm
from dynadepth.prepare.workspace import Workspace, content_digest
from dynadepth.runtime import colmap_threads, colmap_workers

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class CameraContext:
    """What computing the cameras reads: the workspace (its frames, flow, masks and prior), the working
    frames' names and size, frames.json, the flow gaps, ``--intrinsics`` at the working size (``K_hint``)
    and as given, the input, and the options a source may follow."""

    ws: Workspace
    names: list[str]
    meta: dict
    size: tuple[int, int]
    gaps: tuple[int, ...]
    K_hint: np.ndarray | None
    intrinsics: str | None
    source: Path
    masks_given: bool = False  # --masks: the masks are the user's, so SfM's second pass has nothing to sharpen
    refine: bool = True  # --refine-cameras
    prior_after_cameras: bool = False  # the prior is computed after the cameras (it cannot be read)


@dataclass(frozen=True)
class CameraSource:
    """One ``--cameras`` choice: what the CLI, the checks before any stage, the cameras stage (its
    fingerprint, what it reads, its computation) and the undistortion of the frames need to know of it."""

    name: str  # what --cameras is, or starts with (before ':ARG')
    syntax: str  # as the help writes it: "sfm", "gt", "FILE"
    help: str
    compute: Callable[[str | None, CameraContext], cam_io.Cameras]
    """(ARG, ctx) -> one camera per working frame, at the working size."""
    settings: Callable[[str | None, bool], dict] = field(default=lambda arg, refine: {})
    """(ARG, --refine-cameras) -> what else the cameras stage's fingerprint holds for it."""
    reads_prior: bool = False  # its computation reads WS/prior/ (when the prior comes first)
    needs_sintel: bool = False  # it reads the input's Sintel-layout folders
    exact: bool = False  # the data's own cameras, in its ground truth's world frame (scene flow can be scored)
    lens: Callable[[str | None], cam_io.Lens | None] = field(default=lambda arg: None)
    """The lens the frames are undistorted with when no --intrinsics are given (a COLMAP camera's), or None."""


CAMERA_SOURCES: dict[str, CameraSource] = {}
"""Every --cameras choice by name; ``file`` takes any other value (a path) as its ARG."""

FILE = "file"


def register_camera_source(source: CameraSource) -> CameraSource:
    """Add a --cameras choice (a later one of the same name replaces it)."""
    CAMERA_SOURCES[source.name] = source
    return source


def camera_help() -> str:
    """The --cameras choices with what each is, for the CLI's help."""
    return "; ".join(f"{s.syntax}: {s.help}" for s in CAMERA_SOURCES.values())


def parse_cameras(spec: str) -> tuple[CameraSource, str | None]:
    """A --cameras value -> (its source, ARG): ``NAME`` or ``NAME:ARG`` of a registered source, else a FILE
    (ARG: the path).

    >>> source, arg = parse_cameras("sfm"); source.name, arg, source.reads_prior
    ('sfm', None, True)
    >>> source, arg = parse_cameras("poses/trajectory.txt"); source.name, arg
    ('file', 'poses/trajectory.txt')
    """
    name, _, arg = spec.partition(":")
    if name in CAMERA_SOURCES and name != FILE:
        return CAMERA_SOURCES[name], arg or None
    return CAMERA_SOURCES[FILE], spec


def default_cameras(sintel: bool) -> str:
    """The --cameras default: a Sintel-layout folder's own cameras, else computed from the frames."""
    return "gt" if sintel else "sfm"


# --- sfm: computed from the frames ------------------------------------------------------------------------

def _computed(arg: str | None, ctx: CameraContext) -> cam_io.Cameras:
    """Translating cameras: two passes when the masks are automatic: SfM with the first masks, masks
    refined with those poses, the points triangulated again with the refined masks from those poses and
    adjusted (prepare/sfm.py: refit_sfm); then the poses refined with the flow's
    tracks (prepare/refine.py). Rotating or static cameras: prepare/rotation.py (no SfM); so too a clip
    judged translating while a homography explains most of its pairs (:func:`_mostly_turns`): SfM on such a
    pan registered every frame of a plain-walled render with a 108-point model whose depth came out 2.8x worse
    than the rotation path's."""
    ws, names, size, gaps, K_hint = ctx.ws, ctx.names, ctx.size, ctx.gaps, ctx.K_hint
    masks = mask_io.read_masks(ws.masks_dir, names)
    motion = camera_motion_record(ws.masks_dir)["camera_motion"]
    if motion["kind"] != "translating":
        return _rotation_cameras(ctx, masks, motion)
    if _mostly_turns(motion) and not ctx.prior_after_cameras:
        log.warning("cameras: judged translating by its parallax, but the flow's homographies explain %d of %d "
                    "frame pairs, so the camera mostly turns: cameras from the rotation path (its depth-aware "
                    "adjustment keeps a translation that pays for itself; `camera_motion=translating` forces SfM)",
                    motion["homography_wins"], motion["judged_pairs"])
        return _rotation_cameras(ctx, masks, motion | {"kind": "rotating", "judged": "translating"})
    focal = None
    if K_hint is None:
        K_guess = self_calibrated(ws.flow_dir, names, size, gaps, masks)
        focal = None if K_guess is None else float(K_guess[0, 0])
    cams = run_sfm(ws.frames_dir, names, masks, ws.sfm_dir, size, K=K_hint, focal=focal,
                   threads=colmap_threads(), parallel=colmap_workers())
    if not ctx.masks_given:
        masks = _refine_masks(ctx, masks, cams)
        log.info("sfm: second pass with the refined masks, from the first pass's poses")
        cams = refit_sfm(ws.frames_dir, names, masks, ws.sfm_dir, size, K=K_hint, threads=colmap_threads(),
                         parallel=colmap_workers())
    if ctx.refine:
        cams = refine_cameras(ws.sfm_dir, names, ws.flow_dir, masks, gaps, K_hint is None, cams)
    cams.extra["camera_motion"] = motion
    return cams


def _mostly_turns(motion: dict) -> bool:
    """The classifier judged the clip translating by its parallax, yet a homography explained at least half of
    its frame pairs (a hand-held pan whose flow errors add up to parallax), and nobody forced the judgement
    (``--camera-motion``): the rotation path is the better guess."""
    judged = motion.get("judged_pairs", 0)
    return "measured" not in motion and judged > 0 and motion.get("homography_wins", 0) >= 0.5 * judged


def _rotation_cameras(ctx: CameraContext, masks: np.ndarray, motion: dict) -> cam_io.Cameras:
    if ctx.prior_after_cameras:
        raise UsageError(f"{ctx.ws.root}: the camera "
                         f"{'only turns' if motion['kind'] == 'rotating' else 'stands still'}"
                         " (see WS/masks/camera_motion.json), so SfM has no parallax to triangulate and `prior=sfm` "
                         "has no points to densify; use a depth network prior (the default hf prior, or "
                         "`prior=onnx:FILE`), or `camera_motion=translating` if the camera does travel")
    log.info("cameras: a %s camera: focal length and rotations from the flow's homographies, no SfM", motion["kind"])
    prior = priors.load_prior(ctx.ws, ctx.names, aligned=False)
    cams, record = rotation_cameras(ctx.ws.flow_dir, ctx.names, ctx.size, masks, ctx.gaps, motion["kind"],
                                    ctx.K_hint, prior)
    cams.extra["camera_motion"] = motion | {"fit": record}
    return cams


def _refine_masks(ctx: CameraContext, masks: np.ndarray, cams: cam_io.Cameras) -> np.ndarray:
    """The automatic masks sharpened with the first SfM pass's poses (written to WS/sfm/masks)."""
    ws, names = ctx.ws, ctx.names
    prior = None if ctx.prior_after_cameras else priors.load_prior(ws, names, aligned=False)
    poses = list(zip(cams.K, cams.world_from_cam, strict=True))
    refined = mask_io.motion_masks(ws.flow_dir, len(names), ctx.size, ctx.gaps, prior=prior, K=cams.K[0],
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
    mask_io.write_masks(ws.sfm_dir / "masks", names, refined)
    return refined


# --- gt: a Sintel-layout folder's cameras -----------------------------------------------------------------

def _sintel(arg: str | None, ctx: CameraContext) -> cam_io.Cameras:
    stems = [Path(r["source_file"]).stem for r in ctx.meta["frames"]]
    return cam_io.load_sintel_cameras(ctx.source, stems, ctx.names).resized(*ctx.size)


# --- FILE: imported ---------------------------------------------------------------------------------------

def _imported(arg: str | None, ctx: CameraContext) -> cam_io.Cameras:
    """--cameras FILE: a COLMAP model folder, a cameras.json or a TUM trajectory, one camera per frame."""
    path, names, meta = Path(str(arg)), ctx.names, ctx.meta
    if not path.exists():
        named = ", ".join(s.syntax for s in CAMERA_SOURCES.values() if s.name != FILE)
        raise MissingInput(f"`cameras={path}`: no such file or folder ({named}, a cameras.json, a COLMAP model "
                           "folder or a TUM trajectory)")
    if path.is_dir():
        stems = [Path(r["source_file"]).stem for r in meta["frames"] if r.get("source_file")]
        cams = cam_io.load_colmap(path, names, stems if len(stems) == len(names) else None)
    elif path.suffix.lower() == ".json":
        cams = cam_io.load_json(path)
    else:
        K = cam_io.parse_intrinsics(ctx.intrinsics)
        cams = cam_io.load_tum(path, names, [_timestamp(r) for r in meta["frames"]], K,
                               tuple(meta["original_size"]))
    if len(cams) != len(names):
        raise FormatError(path, f"{len(cams)} cameras for {len(names)} frames",
                          "give one camera per selected frame (check `start`/`end`/`stride`)")
    return cams.resized(*ctx.size)


def _timestamp(record: dict) -> float:
    stem = Path(record.get("source_file") or "").stem
    try:
        return float(stem)
    except ValueError:
        return float(record["time"])


def _imported_settings(arg: str | None, refine: bool) -> dict:
    return {"content": content_digest(Path(str(arg)))} if Path(str(arg)).exists() else {}


def _colmap_lens(arg: str | None) -> cam_io.Lens | None:
    return cam_io.colmap_lens(Path(str(arg))) if Path(str(arg)).is_dir() else None


register_camera_source(CameraSource(
    "sfm", "sfm", "computed from the frames: SfM for a travelling camera, the flow's homographies for a turning "
    "or standing one", _computed, settings=lambda arg, refine: {"refine": refine}, reads_prior=True))
register_camera_source(CameraSource("gt", "gt", "a Sintel-layout folder's camdata_left/*.cam", _sintel,
                                    needs_sintel=True, exact=True))
register_camera_source(CameraSource(
    FILE, "FILE", "imported: a cameras.json, a COLMAP model folder or a TUM trajectory", _imported,
    settings=_imported_settings, lens=_colmap_lens))
