"""The scale stage (WS/scale.json): the cameras brought to the prior's scale (prepare/scale.py), a relative
prior first aligned in scale and shift per frame (WS/prior_aligned/)."""

from __future__ import annotations

import json
import logging

import cv2
import numpy as np

from dynadepth.io.atomic import atomic_write_json, save_npy
from dynadepth.io.errors import UsageError
from dynadepth.prepare import cameras as cam_io
from dynadepth.prepare import flow as flow_io
from dynadepth.prepare import masks as mask_io
from dynadepth.prepare import priors
from dynadepth.prepare.scale import align_disparity, calibrate, triangulate_from_flow
from dynadepth.prepare.sfm import read_sparse_depth
from dynadepth.prepare.workspace import Workspace
from dynadepth.stages.base import Run, Stage

log = logging.getLogger(__name__)

ALIGNMENTS = ("auto", "scale", "scale-shift")


def _shift(run: Run) -> bool:
    alignment = run.options.prior_alignment
    if alignment not in ALIGNMENTS:
        raise UsageError(f"--prior-alignment {alignment}: use auto, scale or scale-shift")
    return alignment == "scale-shift" or (alignment == "auto" and priors.prior_is_relative(run.ws))


def settings(run: Run) -> dict:
    return {"method": "mean of per-frame median ratios"} | ({"alignment": "scale-shift"} if _shift(run) else {})


def compute(run: Run) -> None:
    ws, names, shift = run.ws, run.names, _shift(run)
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
    prior = priors.load_prior(ws, names, aligned=False)
    moving = mask_io.final_masks(ws.root, names)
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
    cams.scaled(result["scale"]).save(ws.path("cameras.json"))
    atomic_write_json(ws.path("scale.json"), result)


def _camera_class(ws: Workspace, cams: cam_io.Cameras) -> str:
    """What the camera does: the cameras' own record, else the masks stage's classification of the flow."""
    kind = cams.extra.get("camera_motion", {}).get("kind")
    if kind is None and ws.path("masks", "camera_motion.json").is_file():
        kind = json.loads(ws.path("masks", "camera_motion.json").read_text()).get("camera_motion", {}).get("kind")
    return kind or "translating"


CHAIN_HOPS = 8
"""At most this many flow fields are chained into one track when a frame's widest flow pair has too little parallax."""
MIN_POINTS = 10
"""Triangulated points a frame needs to count in the calibration (prepare.scale.calibrate's minimum)."""


def _triangulated(ws: Workspace, cams: cam_io.Cameras, moving: np.ndarray | None) -> list:
    """Each frame's static pixels triangulated with the farthest frame joined to it by flow; where that
    pair's parallax leaves too few points (a slow camera, a long clip sampled densely), with a farther
    frame reached by chaining flow fields (:func:`_chained`)."""
    rng = np.random.default_rng(0)
    n = len(cams)
    out = []
    for i in range(n):
        entry, step = None, 0
        for k in (8, 6, 4, 2, 1):
            for j in (i + k, i - k):
                pair = flow_io.load_flow(ws.path("flow"), i, j) if 0 <= j < n else None
                if pair is not None:
                    flow, valid = pair
                    if moving is not None:
                        valid = valid & ~moving[i]
                    entry = triangulate_from_flow(flow, valid, cams.K[i], cams.world_from_cam[i], cams.K[j],
                                                  cams.world_from_cam[j], rng)
                    step = j - i
                    break
            if entry is not None:
                break
        if entry is not None and len(entry[1]) < MIN_POINTS:
            entry = _chained(ws, cams, moving, i, step, np.random.default_rng((0, i))) or entry
        out.append(entry)
    return out


def _chained(ws: Workspace, cams: cam_io.Cameras, moving: np.ndarray | None, i: int, step: int,
             rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray] | None:
    """Frame i's static pixels followed through the flow fields i -> i + step -> i + 2 step -> ... (each
    sampled bilinearly where the track has got to; a track ends where a field is not valid or leaves the
    frame or meets a moving region) and triangulated with the farthest frame that gives MIN_POINTS points,
    or the frame that gives the most; None when no chain of two fields or more exists."""
    n = len(cams)
    first = flow_io.load_flow(ws.path("flow"), i, i + step)
    if first is None:
        return None
    flow, valid = first
    valid = valid & (~moving[i] if moving is not None else True)
    h, w = valid.shape
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    target = np.stack([xs, ys], axis=-1) + flow
    best = None
    j = i + step
    for _ in range(CHAIN_HOPS - 1):
        nxt = flow_io.load_flow(ws.path("flow"), j, j + step) if 0 <= j + step < n else None
        if nxt is None:
            break
        inside = (target[..., 0] >= 0) & (target[..., 0] <= w - 1) & (target[..., 1] >= 0) & (target[..., 1] <= h - 1)
        map_x, map_y = target[..., 0].astype(np.float32), target[..., 1].astype(np.float32)
        moved = cv2.remap(nxt[0], map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        ok = cv2.remap(nxt[1].astype(np.uint8), map_x, map_y, cv2.INTER_NEAREST,
                              borderMode=cv2.BORDER_CONSTANT, borderValue=0).astype(bool)
        if moving is not None:
            ok &= ~cv2.remap(moving[j].astype(np.uint8), map_x, map_y, cv2.INTER_NEAREST,
                                    borderMode=cv2.BORDER_CONSTANT, borderValue=1).astype(bool)
        valid = valid & inside & ok
        target = target + moved
        j += step
        entry = triangulate_from_flow(target - np.stack([xs, ys], axis=-1), valid, cams.K[i], cams.world_from_cam[i],
                                      cams.K[j], cams.world_from_cam[j], rng)
        if best is None or len(entry[1]) > len(best[1]):
            best = entry
        if len(entry[1]) >= MIN_POINTS * 10:
            break
    return best


STAGE = Stage("scale", settings, after=lambda run: ("cameras", "prior", "flow"), compute=compute,
              version=2)  # 2: frames with too little parallax calibrated through chained flow
