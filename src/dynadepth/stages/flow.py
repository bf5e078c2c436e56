"""The flow stage: optical flow i -> i + k and back for every gap, with occlusion (WS/flow/)."""

from __future__ import annotations

from pathlib import Path

from dynadepth.model.gmflow import MIN_SIDE
from dynadepth.prepare import flow as flow_io
from dynadepth.prepare.workspace import content_digest
from dynadepth.stages.base import Run, Stage


def settings(run: Run) -> dict:
    options = run.options
    out = {"estimator": options.flow, "gaps": list(run.gaps)}
    if options.flow == "gt":
        out["ground_truth_pairs"] = "source_index"  # earlier versions paired workspace indices
    weights = options.flow.partition(":")[2]
    if weights and Path(weights).is_file():  # other weights under the same name are noticed
        out["weights"] = content_digest(Path(weights))
    if options.flow.startswith("gmflow"):
        out["network_short_side"] = options.flow_size or MIN_SIDE
    if options.flow != "gt" and (refine := flow_io.refinement(options.flow, options.flow_refine)) != "none":
        out["refine"] = refine
    return out


def compute(run: Run) -> None:
    if run.options.flow == "gt":
        flow_io.ground_truth_flow(run.source, run.ws.path("flow"), run.sources, run.gaps, run.frames.shape[1:3])
    else:
        flow_io.compute_flow(run.frames, run.ws.path("flow"), run.options.flow, run.gaps, run.device,
                             run.options.flow_size, run.options.flow_refine)


STAGE = Stage("flow", settings, after=lambda run: ("frames",), compute=compute, version=3)
