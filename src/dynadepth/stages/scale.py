"""The scale stage (WS/scale.json): the cameras brought to the prior's scale (prepare/scale.py), a relative
prior first aligned in scale and shift per frame (WS/prior_aligned/)."""

from __future__ import annotations

import logging

import numpy as np

from dynadepth.io.atomic import atomic_write_json, save_npy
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
        raise ValueError(f"--prior-alignment {alignment}: use auto, scale or scale-shift")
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
    result = calibrate(prior, sparse, moving) | {"points": origin}
    if alignment_record is not None:
        result["alignment"] = {"method": "scale and shift of each frame's disparity", "per_frame": alignment_record}
    cams.scaled(result["scale"]).save(ws.path("cameras.json"))
    atomic_write_json(ws.path("scale.json"), result)


def _triangulated(ws: Workspace, cams: cam_io.Cameras, moving: np.ndarray | None) -> list:
    """Each frame's static pixels triangulated with the farthest frame joined to it by flow."""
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


STAGE = Stage("scale", settings, after=lambda run: ("cameras", "prior", "flow"), compute=compute)
