"""The stage orchestrator: INPUT -> frames -> flow -> prior -> masks -> cameras -> scale -> optimize.

Reads top to bottom, one call per stage. Each stage writes into the workspace (atomically, item by item)
and records a fingerprint in WS/stages.json (:mod:`dynadepth.prepare.workspace`): a finished stage whose
settings and inputs did not change is skipped, an interrupted one continues. The ``sfm`` prior needs
the cameras, so with it the prior stage runs after the cameras stage.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from dynadepth.config import TrainConfig, camera_motion_adjustment
from dynadepth.evaluate import evaluate_sequence
from dynadepth.io.atomic import atomic_path, atomic_write_json, save_npy, save_npz
from dynadepth.io.errors import FormatError
from dynadepth.io.images import write_image, write_png16
from dynadepth.model import FinetuneDepth, SmallDepthNet, fit_to_prior
from dynadepth.optimize.inputs import ClipInputs
from dynadepth.optimize.trainer import Trainer, residual_depth_model
from dynadepth.prepare import camera_motion, priors
from dynadepth.prepare import cameras as cam_io
from dynadepth.prepare import flow as flow_io
from dynadepth.prepare import masks as mask_io
from dynadepth.prepare.frames import Selection, extract_frames, input_kind, load_frames, source_frame_files
from dynadepth.prepare.rotation import rotation_cameras
from dynadepth.prepare.scale import align_disparity, calibrate, triangulate_from_flow
from dynadepth.prepare.workspace import STAGES, Workspace, content_digest
from dynadepth.progress import log_to_file
from dynadepth.runtime import colmap_threads, machine_info, resolve_device
from dynadepth.viz.colormap import colorize_depth

log = logging.getLogger(__name__)

MASK_GAPS = (1, 2, 4, 8)
"""Flow gaps the motion masks and the focal self-calibration read (computed whatever the training gaps)."""

REFINE_VERSION = "flow tracks 2"
"""The cameras stage's pose refinement, recorded in its settings: a change reruns the stage."""


@dataclass
class RunOptions:
    """Where each pre-processing input comes from; None = the default for the kind of input."""

    cameras: str | None = None  # sfm | gt | FILE; default gt for Sintel-layout input, else sfm
    intrinsics: str | None = None  # fx,fy,cx,cy in the input's own pixels
    masks: str | None = None  # a folder of masks, white = moving; default: automatic
    flow: str | None = None  # dis | raft[-small][:FILE] | gmflow:FILE | gt; default gt for Sintel-layout, else dis
    flow_size: int | None = None  # gmflow: short side it runs at (default dynadepth.model.gmflow.MIN_SIDE)
    prior: str | None = None  # see dynadepth.prepare.priors; default simulated for Sintel-layout, else hf:...
    prior_kind: str | None = None  # depth | disparity: what folder:DIR files or an onnx model give (default depth)
    prior_size: int | None = None  # onnx: short side of a model with dynamic input size
    prior_normalize: str | None = None  # onnx: none | imagenet (default: the model's metadata, else none)
    prior_alignment: str = "auto"  # auto | scale | scale-shift (prepare/scale.py): relative priors get scale-shift
    gt: str | None = None  # Sintel-layout folder to score against; default: the input when it has depth/
    selection: Selection = field(default_factory=Selection)
    refine_cameras: bool = True  # bundle-adjust SfM poses with the flow's dense tracks (prepare/refine.py)
    camera_motion: str = "auto"  # auto | translating | rotating (prepare/camera_motion.py)
    overlay_mask: str = "auto"  # auto | none | FILE: burnt-in logos and borders (prepare/camera_motion.py)
    fields_set: tuple[str, ...] = ()  # TrainConfig fields set by hand (--set): no automatic adjustment changes them
    until: str | None = None
    force: str | None = None


def _resolve(options: RunOptions, source: Path) -> RunOptions:
    kind = input_kind(source)
    sintel = kind == "sintel"
    out = RunOptions(**vars(options))
    out.cameras = options.cameras or ("gt" if sintel else "sfm")
    out.flow = options.flow or ("gt" if sintel else "dis")
    if options.prior is None:
        out.prior = "simulated" if sintel and (source / "prior").is_dir() else priors.DEFAULT_VIDEO_PRIOR
    if options.gt is None and sintel and (source / "depth").is_dir():
        out.gt = str(source)
    if options.masks is None and sintel and (source / "dynamic_mask").is_dir():
        out.masks = str(source / "dynamic_mask")  # a Sintel-layout folder's motion masks
    if options.camera_motion not in ("auto", *camera_motion.KINDS[:2]):
        raise ValueError(f"--camera-motion {options.camera_motion}: use auto, translating or rotating")
    if options.until is not None and options.until not in STAGES:
        raise ValueError(f"--until {options.until}: unknown stage; stages: {', '.join(STAGES)}")
    if not sintel and (out.cameras == "gt" or out.flow == "gt" or out.prior == "simulated"):
        raise ValueError(f"{source}: --cameras gt, --flow gt and --prior simulated need a Sintel-layout folder "
                         "(with clean/ and camdata_left/, as `dynadepth synth` writes)")
    return out


def run(input_path: str | Path, workspace: str | Path, config: TrainConfig, preset: str = "fast",
        flow: str | None = None, prior: str | None = None, cameras: str | None = None, resume: bool = True,
        require_checkpoint: bool = False, options: RunOptions | None = None) -> dict:
    """Run every stage for a video file, an image folder or a Sintel-layout folder.

    Returns the metrics when ground truth is available (and writes WS/metrics.json), else {}.
    With ``resume`` an existing checkpoint is continued (bit-for-bit); with ``require_checkpoint`` its
    absence is an error.
    """
    start = time.perf_counter()
    source = Path(input_path)
    options = options or RunOptions()
    options = _resolve(RunOptions(**vars(options) | {k: v for k, v in
                                                     (("flow", flow), ("prior", prior), ("cameras", cameras))
                                                     if v is not None}), source)
    if options.until != "frames":  # before any stage: nothing is computed for a flow or prior that cannot run
        flow_io.check_available(options.flow)
    if options.until not in ("frames", "flow"):
        priors.check_available(options.prior)
    ws = Workspace(workspace, force=options.force or (None if resume else "optimize"))
    with log_to_file(ws.root / "run.log"):
        log.info("run: %s -> %s (preset %s, flow %s, prior %s, cameras %s)", source, ws.root, preset, options.flow,
                 options.prior, options.cameras)
        return _run_stages(ws, source, options, config, preset, require_checkpoint, start)


def _run_stages(ws: Workspace, source: Path, options: RunOptions, config: TrainConfig, preset: str,
                require_checkpoint: bool, start: float) -> dict:
    distortion = cam_io.parse_distortion(options.intrinsics)
    if distortion is not None:
        options.selection.undistort = (cam_io.parse_intrinsics(options.intrinsics), distortion)
    elif options.intrinsics is None and options.cameras not in ("sfm", "gt") and Path(options.cameras).is_dir():
        lens = cam_io.colmap_lens(Path(options.cameras))
        if lens is not None:
            log.info("cameras: %s has a %s camera with distortion %s: the frames are undistorted with it",
                     options.cameras, lens.model, ", ".join(f"{v:.4g}" for v in lens.distortion))
            options.selection.undistort = (lens.K, lens.distortion)
            options.selection.undistort_size = lens.size
    until = options.until

    meta = stage_frames(ws, source, options)
    if until == "frames":
        return {}
    frames, names = load_frames(ws.path("frames"))
    gaps = tuple(sorted(set(config.gaps) | set(MASK_GAPS)))
    device = str(resolve_device(config.device))  # flow, prior and training networks on one device
    stage_flow(ws, source, options, frames, gaps, device)
    if until == "flow":
        return {}
    prior_after_cameras = options.prior == "sfm"
    if not prior_after_cameras:
        stage_prior(ws, source, options, frames, names, meta, after=("frames",), device=device)
        if until == "prior":
            return {}
    K_hint = _intrinsics_hint(options, meta)
    stage_masks(ws, options, meta, names, gaps, None if prior_after_cameras else "prior", K_hint, frames)
    if until == "masks":
        return {}
    stage_cameras(ws, source, options, meta, names, gaps, K_hint, prior_after_cameras)
    if until == "cameras":
        return {}
    if prior_after_cameras:
        stage_prior(ws, source, options, frames, names, meta, after=("frames", "cameras", "masks"), device=device)
        if until == "prior":
            return {}
    stage_scale(ws, names, meta, options.prior_alignment)
    if until == "scale":
        return {}
    config = _adjusted_for_cameras(ws, config, options)
    with ws.stage("optimize", {"config": config.identity(), "gt": options.gt},
                  after=("frames", "flow", "prior", "masks", "scale")) as todo:
        metrics = optimize(ws, source, options, config, preset, names, meta, require_checkpoint, start, todo)
    return metrics


# -- stages --------------------------------------------------------------------------------------


def stage_frames(ws: Workspace, source: Path, options: RunOptions) -> dict:
    # The input is known by its bytes, not its path or file times: footage copied or moved elsewhere (which
    # gives new times) keeps its workspace, and new, edited or re-rendered frames are noticed.
    files = None if source.is_file() else source_frame_files(source)  # a folder: its image files
    settings = {"content": content_digest(source, files)} | options.selection.settings()
    with ws.stage("frames", settings, notes={"input": str(source.resolve())}) as todo:
        if todo:
            extract_frames(source, ws.path("frames"), options.selection)
    return json.loads(ws.path("frames", "frames.json").read_text())


def stage_flow(ws: Workspace, source: Path, options: RunOptions, frames: np.ndarray, gaps: tuple[int, ...],
               device: str) -> None:
    settings = {"estimator": options.flow, "gaps": list(gaps), "version": flow_io.VERSION}
    if options.flow == "gt":
        settings["ground_truth_pairs"] = "source_index"  # earlier versions paired workspace indices
    weights = options.flow.partition(":")[2]
    if weights and Path(weights).is_file():  # other weights under the same name are noticed
        settings["weights"] = content_digest(Path(weights))
    if options.flow.startswith("gmflow"):
        from dynadepth.model.gmflow import MIN_SIDE

        settings["network_short_side"] = options.flow_size or MIN_SIDE
    with ws.stage("flow", settings, after=("frames",)) as todo:
        if not todo:
            return
        if options.flow == "gt":
            meta = json.loads(ws.path("frames", "frames.json").read_text())
            sources = [record["source_index"] for record in meta["frames"]]
            flow_io.ground_truth_flow(source, ws.path("flow"), sources, gaps, frames.shape[1:3])
        else:
            flow_io.compute_flow(frames, ws.path("flow"), options.flow, gaps, device, options.flow_size)


def stage_prior(ws: Workspace, source: Path, options: RunOptions, frames: np.ndarray, names: list[str], meta: dict,
                after: tuple[str, ...], device: str = "cpu") -> None:
    kind, arg = priors.parse_spec(options.prior)
    settings = {"spec": options.prior, "kind": options.prior_kind or "depth", "version": priors.PRIOR_VERSION}
    folder = source / "prior" if kind == "simulated" else Path(arg) if kind == "folder" else None
    if folder is not None and folder.is_dir():  # recomputed priors in the same folder are noticed
        settings["content"] = content_digest(folder)
    onnx_options = {"size": options.prior_size, "normalize": options.prior_normalize, "kind": options.prior_kind}
    if kind == "onnx":  # another model file under the same name is noticed
        settings |= {"size": options.prior_size, "normalize": options.prior_normalize,
                     "content": content_digest(Path(arg))}
    with ws.stage("prior", settings, after=after) as todo:
        if not todo:
            return
        out = ws.path("prior")
        size = frames.shape[1:3]
        sources = [r["source_index"] for r in meta["frames"]]
        if kind in ("simulated", "folder"):
            folder = source / "prior" if kind == "simulated" else Path(arg)
            if kind == "simulated" and not folder.is_dir():
                raise FileNotFoundError(f"{folder}: no simulated prior here; --prior simulated is for folders written "
                                        "by `dynadepth synth`")
            loaded = priors.folder_prior(folder, names, sources,
                                         "depth" if kind == "simulated" else options.prior_kind or "depth")
            for name, (path, depth) in zip(names, loaded, strict=True):
                save_npy(out / f"{name}.npy", _fit_size(depth, size, path).astype(np.float32))
            relative = kind == "folder" and options.prior_kind == "disparity"
        elif kind == "sfm":
            if not ws.path("sfm", "sparse").is_dir():
                raise ValueError("--prior sfm needs SfM cameras (--cameras sfm): it densifies their sparse points")
            # with the pose refinement, its widely triangulated flow-track points too (prepare/refine.py)
            points = "sparse_tracks" if ws.path("sfm", "sparse_tracks").is_dir() else "sparse"
            priors.sfm_prior(frames, names, ws.path("sfm", points), final_masks(ws, names), out)
            relative = False
        else:
            relative = priors.network_prior(kind, arg, frames, names, out, device, onnx_options)
        atomic_write_json(out / PRIOR_INFO, {"spec": options.prior, "relative": relative})


def _fit_size(depth: np.ndarray, size: tuple[int, int], path: Path) -> np.ndarray:
    if depth.shape != tuple(size):
        ratio = (depth.shape[0] / depth.shape[1]) / (size[0] / size[1])
        if abs(ratio - 1) > 0.02:
            raise FormatError(path, f"the prior is {depth.shape[1]}x{depth.shape[0]}, a different aspect ratio from "
                              f"the frames ({size[1]}x{size[0]})", "give priors computed on the same frames")
        depth = priors.resize_depth(depth, size)
    return depth


PRIOR_INFO = "prior.json"
"""WS/prior/prior.json: the prior's spec and whether it is relative (disparity up to scale and shift)."""


def prior_is_relative(ws: Workspace) -> bool:
    path = ws.path("prior", PRIOR_INFO)
    return bool(json.loads(path.read_text()).get("relative")) if path.is_file() else False


def load_prior(ws: Workspace, names: list[str], aligned: bool = True) -> np.ndarray:
    """The prior the training starts from: WS/prior_aligned/ when the scale stage aligned it in scale and
    shift (``aligned``), else WS/prior/."""
    folder = priors.starting_prior_folder(ws.root, names) if aligned else ws.path("prior")
    return np.stack([np.load(folder / f"{n}.npy") for n in names])


def _intrinsics_hint(options: RunOptions, meta: dict) -> np.ndarray | None:
    """--intrinsics rescaled from the input's resolution to the working one, or None."""
    K = cam_io.parse_intrinsics(options.intrinsics)
    if K is None:
        return None
    (H, W), (h, w) = meta["original_size"], meta["size"]
    probe = cam_io.Cameras(K[None], np.eye(4)[None], ["x"], W, H)
    return probe.resized(h, w).K[0]


def stage_masks(ws: Workspace, options: RunOptions, meta: dict, names: list[str], gaps: tuple[int, ...],
                prior_stage: str | None, K_hint: np.ndarray | None, frames: np.ndarray) -> None:
    """Moving regions, burnt-in overlays (merged into the masks: neither fits a static 3D point, and
    WS/masks/overlay.png keeps them apart) and what the camera does (WS/masks/camera_motion.json)."""
    after = ("frames", "flow") + ((prior_stage,) if prior_stage and not options.masks else ())
    settings = {"masks": str(Path(options.masks).resolve()) if options.masks else "auto",
                "intrinsics": options.intrinsics, "overlay": options.overlay_mask,
                "camera_motion": options.camera_motion, "version": MASKS_VERSION}
    if options.masks and Path(options.masks).is_dir():
        settings["content"] = content_digest(Path(options.masks))
    if options.overlay_mask not in ("auto", "none") and Path(options.overlay_mask).is_file():
        settings["overlay_content"] = content_digest(Path(options.overlay_mask))
    with ws.stage("masks", settings, after=after) as todo:
        if not todo:
            return
        size = tuple(meta["size"])
        if options.overlay_mask == "none":
            overlay, overlay_record = np.zeros(size, bool), {"method": "none", "fraction": 0.0}
        elif options.overlay_mask == "auto":
            overlay, overlay_record = camera_motion.detect_overlay(frames, ws.path("flow"), gaps)
        else:
            overlay = camera_motion.read_overlay_mask(Path(options.overlay_mask), size)
            overlay_record = {"method": str(Path(options.overlay_mask).resolve()), "fraction": float(overlay.mean())}
        if options.masks:
            masks = mask_io.read_user_masks(Path(options.masks), names, [r["source_index"] for r in meta["frames"]],
                                            size)
        else:
            masks = mask_io.motion_masks(ws.path("flow"), len(names), size, gaps)
        motion = camera_motion.classify_camera_motion(ws.path("flow"), len(names), size, masks | overlay, gaps)
        if options.camera_motion != "auto":
            if motion["kind"] != options.camera_motion:
                log.info("camera motion: the flow looks %s; --camera-motion %s is followed", motion["kind"],
                         options.camera_motion)
            motion |= {"measured": motion["kind"], "kind": options.camera_motion}
        log.info("camera motion: %s (%s)", motion["kind"], ", ".join(
            f"{k} {v:.3g}" if isinstance(v, float) else f"{k} {v}" for k, v in motion.items() if k != "kind"))
        if not options.masks and prior_stage is not None and motion["kind"] == "translating":
            # the parallax test needs a translation to compare the flow's parallax with the prior's
            K = K_hint if K_hint is not None else _self_calibrated(ws, names, size, gaps, masks)
            if K is not None:
                masks = mask_io.motion_masks(ws.path("flow"), len(names), size, gaps,
                                             prior=load_prior(ws, names, aligned=False), K=K)
        moving = float(masks.mean())
        masks |= overlay
        mask_io.write_masks(ws.path("masks"), names, masks)
        write_image(ws.path("masks", mask_io.OVERLAY_FILE), overlay.astype(np.uint8) * 255)
        atomic_write_json(ws.path("masks", CAMERA_MOTION_FILE), {"camera_motion": motion, "overlay": overlay_record})
        log.info("masks: %.1f%% of pixels marked moving, %.2f%% overlay", 100 * moving, 100 * overlay.mean())


MASKS_VERSION = 2
"""The masks stage's own version: 2 added the overlays and the camera-motion classification."""

CAMERA_MOTION_FILE = "camera_motion.json"
"""WS/masks/camera_motion.json: the camera-motion class with its evidence, and how overlays were found."""


def camera_motion_record(ws: Workspace) -> dict:
    """The masks stage's camera-motion record ({"kind": "translating"} for workspaces without one)."""
    path = ws.path("masks", CAMERA_MOTION_FILE)
    return json.loads(path.read_text()) if path.is_file() else {"camera_motion": {"kind": "translating"}}


def _self_calibrated(ws: Workspace, names: list[str], size: tuple[int, int], gaps: tuple[int, ...],
                     masks: np.ndarray | None) -> np.ndarray | None:
    from dynadepth.prepare.sfm import estimate_focal

    focal = estimate_focal(ws.path("flow"), len(names), size, masks, gaps)
    if focal is None:
        return None
    return cam_io.intrinsics_matrix(focal, focal, (size[1] - 1) / 2, (size[0] - 1) / 2)


def final_masks(ws: Workspace, names: list[str]) -> np.ndarray | None:
    """The refined masks (after SfM) when they exist, else the masks stage's."""
    return mask_io.final_masks(ws.root, names)


def stage_cameras(ws: Workspace, source: Path, options: RunOptions, meta: dict, names: list[str],
                  gaps: tuple[int, ...], K_hint: np.ndarray | None, prior_after_cameras: bool) -> None:
    after = ("frames", "masks") + (() if prior_after_cameras or options.cameras != "sfm" else ("prior",))
    settings = {"cameras": options.cameras, "intrinsics": options.intrinsics}
    if options.cameras == "sfm":
        settings["refine"] = REFINE_VERSION if options.refine_cameras else None
    if options.cameras not in ("sfm", "gt") and Path(options.cameras).exists():
        settings["content"] = content_digest(Path(options.cameras))
    with ws.stage("cameras", settings, after=after) as todo:
        if not todo:
            return
        h, w = meta["size"]
        (H, W) = meta["original_size"]
        if options.cameras == "sfm":
            cams = _sfm_cameras(ws, names, (h, w), gaps, K_hint, options, prior_after_cameras)
        elif options.cameras == "gt":
            stems = [Path(r["source_file"]).stem for r in meta["frames"]]
            cams = cam_io.load_sintel_cameras(source, stems, names).resized(h, w)
        else:
            path = Path(options.cameras)
            if not path.exists():
                raise FileNotFoundError(f"--cameras {path}: no such file or folder (sfm, gt, a cameras.json, a "
                                        "COLMAP model folder or a TUM trajectory)")
            if path.is_dir():
                stems = [Path(r["source_file"]).stem for r in meta["frames"] if r.get("source_file")]
                cams = cam_io.load_colmap(path, names, stems if len(stems) == len(names) else None)
            elif path.suffix.lower() == ".json":
                cams = cam_io.load_json(path)
            else:
                K = cam_io.parse_intrinsics(options.intrinsics)
                cams = cam_io.load_tum(path, names, [_timestamp(r) for r in meta["frames"]], K, (H, W))
            if len(cams) != len(names):
                raise FormatError(path, f"{len(cams)} cameras for {len(names)} frames",
                                  "give one camera per selected frame (check --start/--end/--stride)")
            cams = cams.resized(h, w)
        registered = int(cams.registered.sum())
        first, last = cam_io.registered_range(cams)
        if first > 0 or last < len(names):
            log.warning("cameras: frames %s-%s are not registered at the ends of the clip and are trimmed",
                        ", ".join(names[:first]) or "-", ", ".join(names[last:]) or "-")
        cams.extra = {"trim": [first, last], "registered_count": registered} | (
            {"camera_motion": cams.extra["camera_motion"]} if "camera_motion" in cams.extra else {})
        cams.names = list(names)
        cams.save(ws.path("sfm", "cameras_raw.json"))
        cams.save(ws.path("cameras.json"))


def _timestamp(record: dict) -> float:
    stem = Path(record.get("source_file") or "").stem
    try:
        return float(stem)
    except ValueError:
        return float(record["time"])


def _sfm_cameras(ws: Workspace, names: list[str], size: tuple[int, int], gaps: tuple[int, ...],
                 K_hint: np.ndarray | None, options: RunOptions, prior_after_cameras: bool) -> cam_io.Cameras:
    """Translating cameras: two passes when the masks are automatic: SfM with the first masks, masks
    refined with those poses, SfM again with the refined masks; then the poses refined with the flow's
    tracks (prepare/refine.py). Rotating or static cameras: prepare/rotation.py (no SfM)."""
    from dynadepth.prepare.sfm import run_sfm

    masks = mask_io.read_masks(ws.path("masks"), names)
    motion = camera_motion_record(ws)["camera_motion"]
    if motion["kind"] != "translating":
        return _rotation_cameras(ws, names, size, gaps, K_hint, masks, motion, prior_after_cameras)
    focal = None
    if K_hint is None:
        K_guess = _self_calibrated(ws, names, size, gaps, masks)
        focal = None if K_guess is None else float(K_guess[0, 0])
    cams = run_sfm(ws.path("frames"), names, masks, ws.path("sfm"), size, K=K_hint, focal=focal,
                   threads=colmap_threads())
    if not options.masks:
        masks = _refine_masks(ws, names, size, gaps, masks, cams, prior_after_cameras)
        log.info("sfm: second pass with the refined masks and the first pass's focal length")
        cams = run_sfm(ws.path("frames"), names, masks, ws.path("sfm"), size, K=K_hint,
                       focal=None if K_hint is not None else float(cams.K[0, 0, 0]), threads=colmap_threads())
    if options.refine_cameras:
        from dynadepth.prepare.refine import refine_cameras

        cams = refine_cameras(ws.path("sfm"), names, ws.path("flow"), masks, gaps, K_hint is None, cams)
    cams.extra["camera_motion"] = motion
    return cams


def _rotation_cameras(ws: Workspace, names: list[str], size: tuple[int, int], gaps: tuple[int, ...],
                      K_hint: np.ndarray | None, masks: np.ndarray, motion: dict,
                      prior_after_cameras: bool) -> cam_io.Cameras:
    if prior_after_cameras:
        raise ValueError(f"{ws.root}: the camera {'only turns' if motion['kind'] == 'rotating' else 'stands still'}"
                         " (see WS/masks/camera_motion.json), so SfM has no parallax to triangulate and --prior sfm "
                         "has no points to densify; use a depth network prior (the default hf prior, or "
                         "--prior onnx:FILE), or --camera-motion translating if the camera does travel")
    log.info("cameras: a %s camera: focal length and rotations from the flow's homographies, no SfM", motion["kind"])
    prior = load_prior(ws, names, aligned=False)
    cams, record = rotation_cameras(ws.path("flow"), names, size, masks, gaps, motion["kind"], K_hint, prior)
    cams.extra["camera_motion"] = motion | {"fit": record}
    return cams


def _refine_masks(ws: Workspace, names: list[str], size: tuple[int, int], gaps: tuple[int, ...],
                  masks: np.ndarray, cams: cam_io.Cameras, prior_after_cameras: bool) -> np.ndarray:
    """The automatic masks sharpened with the first SfM pass's poses (written to WS/sfm/masks)."""
    prior = None if prior_after_cameras else load_prior(ws, names, aligned=False)
    poses = list(zip(cams.K, cams.world_from_cam, strict=True))
    refined = mask_io.motion_masks(ws.path("flow"), len(names), size, gaps, prior=prior, K=cams.K[0], cameras=poses)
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


def stage_scale(ws: Workspace, names: list[str], meta: dict, alignment: str = "auto") -> None:
    if alignment not in ("auto", "scale", "scale-shift"):
        raise ValueError(f"--prior-alignment {alignment}: use auto, scale or scale-shift")
    shift = alignment == "scale-shift" or (alignment == "auto" and prior_is_relative(ws))
    settings = {"method": "mean of per-frame median ratios"} | ({"alignment": "scale-shift"} if shift else {})
    with ws.stage("scale", settings, after=("cameras", "prior", "flow")) as todo:
        if not todo:
            return
        from dynadepth.prepare.sfm import read_sparse_depth

        cams = cam_io.load_json(ws.path("sfm", "cameras_raw.json"))
        kind = cams.extra.get("camera_motion", {}).get("kind", "translating")
        if cams.source == "rotation":
            # The translation was fitted with the prior's own depth: the cameras are in its units already.
            if shift:
                log.warning("scale: a %s camera gives no parallax to align a relative prior's shift with; its "
                            "depth is used as the network gave it (up to one scale for the clip)", kind)
            atomic_write_json(ws.path("scale.json"), {"scale": 1.0, "points": f"none: a {kind} camera, whose "
                              "translation was fitted with the prior's depth held", "frames_used": 0})
            cams.save(ws.path("cameras.json"))
            return
        prior = load_prior(ws, names, aligned=False)
        moving = final_masks(ws, names)
        sparse_dir = ws.path("sfm", "sparse")
        if cams.source == "sfm" and sparse_dir.is_dir():
            sparse = [read_sparse_depth(sparse_dir, n) if cams.registered[i] else None for i, n in enumerate(names)]
            origin = "SfM points"
        else:
            sparse = _triangulated(ws, cams, moving)
            origin = "static pixels triangulated from the flow"
        alignment_record = None
        if shift:
            prior, alignment_record = align_disparity(prior, sparse, moving)
            for name, depth in zip(names, prior, strict=True):
                save_npy(ws.path("prior_aligned", f"{name}.npy"), depth)
        result = calibrate(prior, sparse, moving) | {"points": origin}
        if alignment_record is not None:
            result["alignment"] = {"method": "scale and shift of each frame's disparity", "per_frame": alignment_record}
        scaled = cams.scaled(result["scale"])
        scaled.save(ws.path("cameras.json"))
        atomic_write_json(ws.path("scale.json"), result)


def _triangulated(ws: Workspace, cams: cam_io.Cameras, moving: np.ndarray | None) -> list:
    rng = np.random.default_rng(0)
    n = len(cams)
    out = []
    for i in range(n):
        entry = None
        for k in (8, 6, 4, 2, 1):
            for j in (i + k, i - k):
                pair = flow_io.load_flow(ws.path("flow"), i, j) if 0 <= j < n else None
                if pair is not None:
                    flow, valid = pair
                    if moving is not None:
                        valid = valid & ~moving[i]
                    entry = triangulate_from_flow(flow, valid, cams.K[i], cams.world_from_cam[i], cams.K[j],
                                                  cams.world_from_cam[j], rng)
                    break
            if entry is not None:
                break
        out.append(entry)
    return out


# -- optimisation ----------------------------------------------------------------------------------


def _adjusted_for_cameras(ws: Workspace, config: TrainConfig, options: RunOptions) -> TrainConfig:
    """The config with config.CAMERA_MOTION_ADJUSTMENTS applied when the cameras come from the rotation
    path (no parallax), except the fields set by hand."""
    cams = cam_io.load_json(ws.path("cameras.json"))
    if cams.source != "rotation":
        return config
    kind = cams.extra.get("camera_motion", {}).get("kind", "rotating")
    config, changes = camera_motion_adjustment(config, kind, options.fields_set)
    if changes:
        log.info("optimize: a %s camera gives no parallax to place moving objects by: %s (--set overrides)", kind,
                 ", ".join(f"{k}={v}" for k, v in changes.items()))
    return config



def load_workspace_inputs(ws: Workspace, names: list[str], config: TrainConfig, options: RunOptions,
                          meta: dict) -> ClipInputs:
    """ClipInputs from the workspace, trimmed to the registered range of frames."""
    from dynadepth.io.images import read_image

    cams = cam_io.load_json(ws.path("cameras.json"))
    first, last = cams.extra.get("trim", [0, len(names)])
    keep = list(range(first, last))
    images = np.stack([read_image(ws.path("frames", f"{names[i]}.png")) for i in keep])
    prior = load_prior(ws, [names[i] for i in keep])
    inputs = ClipInputs(images=torch.from_numpy(images).permute(0, 3, 1, 2).float() / 255.0,
                        prior=torch.from_numpy(prior).float()[:, None],
                        K=torch.from_numpy(cams.K[keep]).float(),
                        world_from_cam=torch.from_numpy(cams.world_from_cam[keep]).float(),
                        names=[names[i] for i in keep])
    overlay = mask_io.read_overlay(ws.root)
    for k in config.gaps:
        for a in range(len(keep) - k):
            pair = flow_io.load_flow(ws.path("flow"), keep[a], keep[a + k])
            if pair is not None:
                flow, valid = pair
                if overlay is not None and overlay.any():
                    valid = valid & ~overlay & ~_lands_in(flow, overlay)  # the logo is not the scene
                inputs.flows[(a, a + k)] = torch.from_numpy(flow)
                inputs.valid[(a, a + k)] = torch.from_numpy(valid)
    if not inputs.flows:
        raise ValueError(f"{ws.path('flow')}: no flow for the training gaps {config.gaps}")
    masks = final_masks(ws, names)
    if options.gt:
        gt_depth, gt_masks = load_ground_truth(Path(options.gt), meta, keep, tuple(meta["size"]))
        inputs.gt_depth = gt_depth
        inputs.dynamic_mask = torch.from_numpy(gt_masks) if gt_masks is not None else None
    if masks is not None:  # L_static trusts the masks the pipeline computed or was given, not --gt's
        inputs.motion_mask = torch.from_numpy(masks[keep])
    return inputs


def _lands_in(flow: np.ndarray, region: np.ndarray) -> np.ndarray:
    """(H, W) bool: pixels whose flow lands (nearest pixel) inside ``region``."""
    h, w = region.shape
    ys, xs = np.mgrid[0:h, 0:w]
    tx = np.clip(np.rint(xs + flow[..., 0]), 0, w - 1).astype(int)
    ty = np.clip(np.rint(ys + flow[..., 1]), 0, h - 1).astype(int)
    return region[ty, tx]


def load_ground_truth(folder: Path, meta: dict, keep: list[int], size: tuple[int, int]):
    """GT depth (and motion masks when present) of the kept frames, resized (nearest) to the working size."""
    from dynadepth.io.images import read_mask, resize_nearest
    from dynadepth.io.sintel import read_dpt

    files = sorted((folder / "depth").glob("*.dpt"))
    if not files:
        raise FileNotFoundError(f"--gt {folder}: no depth/*.dpt files (a Sintel-layout folder)")
    depth, masks = [], []
    for i in keep:
        index = meta["frames"][i]["source_index"]
        if index >= len(files):
            raise FormatError(folder / "depth", f"{len(files)} depth files, frame {index} asked for",
                              "the ground truth must cover every input frame")
        d = read_dpt(files[index])
        depth.append(resize_nearest(d, size))
        mask_path = folder / "dynamic_mask" / f"{files[index].stem}.png"
        if mask_path.is_file():
            m = read_mask(mask_path)
            masks.append(resize_nearest(m, size))
    return np.stack(depth), (np.stack(masks) if len(masks) == len(keep) else None)


def optimize(ws: Workspace, source: Path, options: RunOptions, config: TrainConfig, preset: str, names: list[str],
             meta: dict, require_checkpoint: bool, start: float, todo: bool) -> dict:
    metrics_path = ws.path("metrics.json")
    if not todo:
        return json.loads(metrics_path.read_text()) if metrics_path.is_file() else {}
    inputs = load_workspace_inputs(ws, names, config, options, meta)
    trainer = Trainer(inputs, config, depth_model=build_depth_model(inputs, config, ws.root, options.prior))
    runtime = {"machine": machine_info(trainer.device), "precision": trainer.precision.to_dict()}
    atomic_write_json(ws.path("runtime.json"), runtime)
    checkpoint = ws.path("checkpoints", "last.pt")
    if require_checkpoint and not checkpoint.is_file():
        raise FileNotFoundError(f"{checkpoint}: no checkpoint to resume; run without --resume to start")
    if checkpoint.is_file():
        trainer.load(checkpoint)
        log.info("resuming from %s at step %d of %d", checkpoint, trainer.step, config.total_steps)
    trainer.train(checkpoint=checkpoint)
    depth = trainer.predict_depth()
    scene_flow = trainer.predict_scene_flow(depth)
    write_outputs(ws.root, inputs, depth, scene_flow, trainer.history)
    metrics = {}
    if inputs.gt_depth is not None:
        metrics = evaluate(inputs, depth)
        if options.cameras == "gt":
            scale = json.loads(ws.path("scale.json").read_text())["scale"]
            metrics["scene_flow"] = score_scene_flow(trainer, depth, Path(options.gt), meta, inputs, scale)
        metrics |= {"seconds": time.perf_counter() - start, "stage_seconds": ws.seconds(), "preset": preset,
                    "config": config.to_dict(), "flow": options.flow, "cameras": options.cameras,
                    "prior": options.prior} | runtime
        atomic_write_json(metrics_path, metrics)
    return metrics


def build_depth_model(inputs: ClipInputs, config: TrainConfig, ws: Path, prior: str = "simulated") -> torch.nn.Module:
    """The configured depth model. ``finetune`` fine-tunes the prior's own network when the prior is one
    (hf:MODEL, midas:CHECKPOINT: step 0 reproduces the prior); otherwise (simulated, folder, sfm priors)
    a :class:`SmallDepthNet` first fitted to the prior stands in for it (cached in
    ws/checkpoints/prior_network.pt). Seeded with ``config.seed``, so that a run's result depends on its
    settings only, not on what drew random numbers before it."""
    torch.manual_seed(config.seed)
    if config.depth_model == "residual":
        return residual_depth_model(inputs.frames, config)
    if config.depth_model != "finetune":
        raise ValueError(f"unknown depth model {config.depth_model!r}; use residual or finetune")
    kind, arg = priors.parse_spec(prior)
    if kind in ("hf", "midas"):
        from dynadepth.model.pretrained import load_network

        return FinetuneDepth(load_network(kind, arg))
    network = SmallDepthNet(width=config.residual_width)
    cache = ws / "checkpoints" / "prior_network.pt"
    if cache.is_file():
        network.load_state_dict(torch.load(cache, map_location="cpu"))
    else:
        error = fit_to_prior(network, inputs.images, inputs.prior, steps=config.prior_fit_steps, seed=config.seed)
        log.info("fitted the stand-in network to the prior: mean |log error| %.3f", error)
        with atomic_path(cache) as tmp:
            torch.save(network.state_dict(), tmp)
    return FinetuneDepth(network)


def evaluate(inputs: ClipInputs, depth: np.ndarray) -> dict:
    """Initial (prior) and final depth against ground truth, one median scale per sequence."""
    dynamic = inputs.dynamic_mask.numpy() if inputs.dynamic_mask is not None else None
    result = {}
    for name, pred in (("init", inputs.prior[:, 0].numpy()), ("final", depth)):
        result[name] = evaluate_sequence(pred, inputs.gt_depth, dynamic, scale="median")
    result["scale_method"] = "median"  # named in the output; `dynadepth eval` defaults to the calibration scale
    return result


SCENE_FLOW_GAPS = (1, 8)
"""Gaps at which the scene flow is scored against a synthetic scene's exact one."""


def score_scene_flow(trainer: Trainer, depth: np.ndarray, truth_folder: Path, meta: dict,
                     inputs: ClipInputs, scale: float) -> dict:
    """3D end-point error of the motion model's scene flow S_{i->i+k} against a synthetic scene's exact
    scene flow (evaluate.metrics.scene_flow_errors), for k in SCENE_FLOW_GAPS, over every frame i with a
    frame k later; {} when the truth is not a synthetic scene at the working size. In the scene's units:
    the run's cameras must be the ground truth's (--cameras gt), which the scale stage multiplied by
    ``scale`` (scale.json) into the prior's units, so the prediction is divided by it."""
    from dynadepth.evaluate.metrics import scene_flow_errors

    scene = flow_io.synthetic_scene(truth_folder)
    if scene is None or (scene.height, scene.width) != tuple(inputs.size):
        return {}
    source = {r["name"]: r["source_index"] for r in meta["frames"]}
    sources = [source[n] for n in inputs.names]
    out = {}
    for k in SCENE_FLOW_GAPS:
        rows = list(range(inputs.frames - k))
        if not rows:
            continue
        pred = [trainer.predict_scene_flow_over(depth, i, k) for i in rows]
        if pred[0] is None:
            return {}
        truth = np.stack([scene.scene_flow(sources[i], sources[i + k]) for i in rows])
        moving = np.stack([scene.dynamic_mask(sources[i]) for i in rows])
        out[f"gap_{k}"] = scene_flow_errors(np.stack(pred) / scale, truth, moving)
    return out


def write_outputs(ws: Path, inputs: ClipInputs, depth: np.ndarray, scene_flow: np.ndarray,
                  history: list[dict]) -> None:
    """depth/*.npz (key depth), scene_flow/*.npz (key scene_flow, S_{i->i+1}), disparity/*.png (16-bit),
    preview/*.png (colour-mapped depth, one colour scale for the whole clip), loss_curves.json."""
    disparity = 1.0 / np.maximum(depth, 1e-6)
    disparity_max = float(np.percentile(disparity, 99.9))
    near, far = (float(np.percentile(depth, q)) for q in (1, 99))
    for i, name in enumerate(inputs.names):
        save_npz(ws / "depth" / f"{name}.npz", depth=depth[i])
        if i < len(scene_flow):
            save_npz(ws / "scene_flow" / f"{name}.npz", scene_flow=scene_flow[i])
        levels = np.clip(disparity[i] / disparity_max, 0, 1) * 65535
        write_png16(ws / "disparity" / f"{name}.png", np.rint(levels).astype(np.uint16))
        write_image(ws / "preview" / f"{name}.png", colorize_depth(depth[i], near, far))
    atomic_write_json(ws / "disparity" / "scale.json", {"disparity_at_65535": disparity_max,
                                                        "note": "disparity = value / 65535 * disparity_at_65535"})
    atomic_write_json(ws / "loss_curves.json", history)
