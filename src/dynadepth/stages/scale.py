"""The scale stage (WS/scale.json, WS/cameras.json): the cameras stage's cameras (WS/sfm/cameras_raw.json)
brought to the prior's scale (prepare/scale.py), a relative prior first aligned in scale and shift per frame
(WS/prior_aligned/)."""

from __future__ import annotations

import logging
from typing import Any

from dynadepth.io.atomic import atomic_write_json, save_npy
from dynadepth.io.errors import UsageError
from dynadepth.prepare import cameras as cam_io
from dynadepth.prepare import masks as mask_io
from dynadepth.prepare import priors
from dynadepth.prepare.camera_motion import camera_motion_record
from dynadepth.prepare.scale import align_disparity, calibrate, triangulated_points
from dynadepth.prepare.sfm.sparse import read_sparse_depth
from dynadepth.prepare.workspace import SCALED_FROM, Workspace, file_digest
from dynadepth.stages.base import Run, Stage

log = logging.getLogger(__name__)

ALIGNMENTS = ("auto", "scale", "scale-shift")


def _shift(run: Run) -> bool:
    alignment = run.options.prior_alignment
    if alignment not in ALIGNMENTS:
        raise UsageError(f"`prior_alignment={alignment}`: use auto, scale or scale-shift")
    return alignment == "scale-shift" or (alignment == "auto" and priors.prior_is_relative(run.ws))


def settings(run: Run) -> dict:
    return {"method": "mean of per-frame median ratios"} | ({"alignment": "scale-shift"} if _shift(run) else {})


def compute(run: Run) -> None:
    ws, names, shift = run.ws, run.names, _shift(run)
    cams = cam_io.load_json(ws.raw_cameras_file)
    cams.extra[SCALED_FROM] = file_digest(ws.raw_cameras_file)  # cameras_path tells a stale copy by it
    kind = cams.extra.get("camera_motion", {}).get("kind", "translating")
    if cams.source == "rotation":
        # The translation was fitted with the prior's own depth: the cameras are in its units already.
        if shift:
            log.warning("scale: a %s camera gives no parallax to align a relative prior's shift with; its "
                        "depth is used as the network gave it (up to one scale for the clip)", kind)
        atomic_write_json(ws.scale_file, {"scale": 1.0, "points": f"none: a {kind} camera, whose "
                          "translation was fitted with the prior's depth held", "frames_used": 0})
        cams.save(ws.scaled_cameras_file)
        return
    prior = priors.load_prior(ws, names, aligned=False)
    moving = mask_io.final_masks(ws.root, names)
    sparse_dir = ws.sfm_dir / "sparse"
    if cams.source == "sfm" and sparse_dir.is_dir():
        sparse = [read_sparse_depth(sparse_dir, n) if cams.registered[i] else None for i, n in enumerate(names)]
        origin = "SfM points"
    else:
        sparse = triangulated_points(ws.flow_dir, cams, moving)
        origin = "static pixels triangulated from the flow"
    alignment_record = None
    if shift:
        prior, alignment_record = align_disparity(prior, sparse, moving)
        for name, depth in zip(names, prior, strict=True):
            save_npy(ws.aligned_prior_dir / f"{name}.npy", depth)
    result: dict[str, Any]
    try:
        result = calibrate(prior, sparse, moving) | {"points": origin}
    except ValueError:
        still = _camera_class(ws, cams) in ("static", "rotating")
        if not still:
            raise
        # Given cameras that hardly translate (a tripod, a pan): no parallax fixes a scale, and none is
        # needed, since their translation moves no pixel; the prior's depth keeps its own units.
        log.warning("scale: the given cameras barely translate (a %s camera), so no scale can be triangulated; "
                    "they are kept in their units and the prior's depth in its own", _camera_class(ws, cams))
        result = {"scale": 1.0, "points": f"none: a {_camera_class(ws, cams)} camera, too little parallax to "
                  "triangulate", "frames_used": 0}
    if alignment_record is not None:
        result["alignment"] = {"method": "scale and shift of each frame's disparity", "per_frame": alignment_record}
    cams.scaled(result["scale"]).save(ws.scaled_cameras_file)
    atomic_write_json(ws.scale_file, result)


def _camera_class(ws: Workspace, cams: cam_io.Cameras) -> str:
    """What the camera does: the cameras' own record, else the masks stage's classification of the flow."""
    kind = cams.extra.get("camera_motion", {}).get("kind")
    return kind or camera_motion_record(ws.masks_dir)["camera_motion"].get("kind") or "translating"


STAGE = Stage("scale", settings, after=lambda run: ("cameras", "prior", "flow"), compute=compute,
              version=2)  # 2: frames with too little parallax calibrated through chained flow
