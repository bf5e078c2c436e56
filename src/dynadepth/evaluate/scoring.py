"""Scoring one workspace against its sequence's truth: depth (L1 rel, log RMSE, RMSE, delta < 1.25 over Full,
Dynamic and Static, one scale per sequence), temporal error along the ground-truth flow, the field's
scale-and-shift metrics, the scene flow and the cameras (:func:`score_workspace`)."""

from __future__ import annotations

import itertools
import json
import logging
from pathlib import Path

import numpy as np

from dynadepth.io.errors import UsageError
from dynadepth.io.sintel import frame_name
from dynadepth.metrics.errors import REGIONS, evaluate_sequence
from dynadepth.metrics.field import (
    abs_rel_delta1,
    align_scale_shift_disparity,
    fit_scale_shift_disparity,
    mask_agreement,
    temporal_alignment_error,
)
from dynadepth.metrics.temporal import temporal_error
from dynadepth.optimize.inputs import load_ground_truth
from dynadepth.prepare.cameras import load_json, load_sintel_cameras, trajectory_errors
from dynadepth.prepare.flow_truth import GroundTruthFlow
from dynadepth.prepare.masks import final_masks
from dynadepth.prepare.workspace import WorkspaceLayout

log = logging.getLogger(__name__)


def score_workspace(ws: Path, folder: Path, scale: str = "calibration", prior_only: bool = False) -> dict:
    """Metrics of a workspace's depth (or its prior, with ``prior_only``) against the sequence's truth."""
    layout = WorkspaceLayout(ws)
    meta = json.loads(layout.frames_file.read_text())
    names = [frame_name(i) for i in range(len(meta["frames"]))]
    cams = load_json(layout.scaled_cameras_file)
    first, last = cams.extra.get("trim", [0, len(names)])
    keep = list(range(first, last))
    size = tuple(meta["size"])
    if prior_only:
        depth = np.stack([np.load(layout.prior_dir / f"{names[i]}.npy") for i in keep])
    else:
        depth = np.stack([np.load(layout.depth_dir / f"{names[i]}.npz")["depth"] for i in keep])
    gt, dynamic = load_ground_truth(folder, meta, keep, size)
    if scale == "calibration":
        s = json.loads(layout.scale_file.read_text())["scale"]
        factor: float | str = 1.0 / s
    elif scale == "median":
        factor = "median"
    else:
        raise UsageError(f"`scale={scale}`: use calibration or median")
    result = evaluate_sequence(depth, gt, dynamic, scale=factor)
    flows = ground_truth_flows(folder, meta, keep, size)
    regions = {"full": np.ones_like(gt, bool)}
    if dynamic is not None:
        regions |= {"dynamic": dynamic, "static": ~dynamic}
    temporal = temporal_error(depth, gt, flows, regions)
    out = {}
    for region in REGIONS:
        out[region] = {k: result[region][k] for k in ("l1_rel", "log_rmse", "rmse", "delta1", "count")}
        out[region]["temporal"] = temporal.get(region)
    out["scale"] = result["scale"]
    metrics_file = layout.metrics_file
    if not prior_only and metrics_file.is_file():  # the run's own score of its scene flow (--cameras gt)
        scene_flow = json.loads(metrics_file.read_text()).get("scene_flow")
        if scene_flow:
            out["scene_flow"] = scene_flow
    out["field"] = field_metrics(depth * result["scale"], gt, dynamic, folder, meta, keep, size,
                                 np.stack([cams.world_from_cam[i] for i in keep]))
    masks = final_masks(layout.root, [names[i] for i in keep])
    if masks is not None and dynamic is not None:  # the motion masks the cameras (and L_static) used
        out["field"]["masks"] = mask_agreement(masks, dynamic)
    return out


def field_metrics(depth: np.ndarray, gt: np.ndarray, dynamic: np.ndarray | None, folder: Path, meta: dict,
                  keep: list[int], size: tuple[int, int], world_from_cam: np.ndarray) -> dict:
    """The literature's metrics (:mod:`dynadepth.metrics.field`) of depth already at the sequence's one scale:
    Abs Rel and delta < 1.25 after a scale and shift in disparity per sequence, TAE along the data's exact
    cameras and flow, and the cameras' ATE (Sim(3)) and RPE against the data's."""
    a, b = fit_scale_shift_disparity(depth, gt)
    aligned = align_scale_shift_disparity(depth, a, b)
    regions = {"full": None} | ({"dynamic": dynamic, "static": ~dynamic} if dynamic is not None else {})
    out: dict = {"ssi": {name: abs_rel_delta1(aligned, gt, mask) for name, mask in regions.items()},
                 "ssi_fit": [a, b]}
    sources = [meta["frames"][i]["source_index"] for i in keep]
    stems = [Path(meta["frames"][i]["source_file"]).stem if meta["frames"][i].get("source_file")
             else frame_name(s) for i, s in zip(keep, sources, strict=True)]
    if not all((folder / "camdata_left" / f"{stem}.cam").is_file() for stem in stems):
        return out
    truth = load_sintel_cameras(folder, stems).resized(*size)
    flows_source = GroundTruthFlow(folder, size, resize=True)
    flows = {}
    for k in range(len(keep) - 1):
        if sources[k + 1] != sources[k] + 1:
            continue
        for x, y in ((k, k + 1), (k + 1, k)):
            pair = flows_source.pair(sources[x], sources[y])
            if pair is not None:
                flows[(x, y)] = pair
    out["tae"] = temporal_alignment_error(depth, truth.K, truth.world_from_cam, flows, dynamic)
    out["cameras"] = {k: v for k, v in trajectory_errors(world_from_cam, truth.world_from_cam).items()
                      if k in ("ate_rmse", "ate_fraction_of_path", "rpe_translation_rmse", "rpe_rotation_deg_rmse")}
    return out


def ground_truth_flows(folder: Path, meta: dict, keep: list[int], size: tuple[int, int]) -> list:
    """Flow i -> i + 1 and visibility of the kept frames at the working size (prepare.flow_truth.GroundTruthFlow:
    a synthetic scene's exact flow, or a Sintel folder's .flo files resized); None for frames whose next
    frame was not selected or that have no flow file."""
    sources = [meta["frames"][i]["source_index"] for i in keep]
    truth = GroundTruthFlow(folder, size, resize=True)
    return [truth.pair(i, j) if j == i + 1 else None for i, j in itertools.pairwise(sources)]
