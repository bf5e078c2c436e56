"""The flow stage: optical flow i -> i + k and back for every gap, with occlusion (WS/flow/)."""

from __future__ import annotations

from pathlib import Path

from dynadepth.prepare import flow as flow_io
from dynadepth.prepare.flow_estimators import refinement
from dynadepth.prepare.flow_truth import ground_truth_flow
from dynadepth.prepare.workspace import content_digest
from dynadepth.stages.base import Run, Stage


def settings(run: Run) -> dict:
    options = run.options
    spec = options.flow_spec
    out = {"estimator": options.flow, "gaps": list(run.gaps)} | spec.kind.settings(spec.arg, options.flow_size)
    if spec.arg and Path(spec.arg).is_file():  # other weights under the same name are noticed
        out["weights"] = content_digest(Path(spec.arg))
    if not spec.kind.from_input and (refine := refinement(options.flow, options.flow_refine)) != "none":
        out["refine"] = refine
    return out


def compute(run: Run) -> None:
    if run.options.flow_spec.kind.from_input:
        ground_truth_flow(run.source, run.ws.flow_dir, run.sources, run.gaps, run.frames.shape[1:3])
    else:
        flow_io.compute_flow(run.frames, run.ws.flow_dir, run.options.flow, run.gaps, run.device,
                             run.options.flow_size, run.options.flow_refine)


STAGE = Stage("flow", settings, after=lambda run: ("frames",), compute=compute, version=3)
