"""The prior stage: single-frame depth for every frame (WS/prior/), by the --prior kind's own computation
(:data:`dynadepth.prepare.priors.PRIORS`: a network, a folder, a synthetic folder's simulated prior, or
SfM's points densified, whose stage runs after the cameras stage)."""

from __future__ import annotations

from dynadepth.io.atomic import atomic_write_json
from dynadepth.prepare import priors
from dynadepth.stages.base import Run, Stage


def _context(run: Run, frames: bool = True) -> priors.PriorContext:
    """The prior's context; without ``frames`` (a fingerprint reads the options only) none are loaded."""
    options = run.options
    return priors.PriorContext(run.frames if frames else None, run.names if frames else [],
                               run.sources if frames else [], run.size if frames else (0, 0),
                               run.device if frames else "cpu", run.ws.prior_dir, run.ws.root, run.source,
                               options.prior_kind, options.prior_size, options.prior_normalize)


def settings(run: Run) -> dict:
    options = run.options
    kind, arg = options.prior_spec
    return {"spec": options.prior, "kind": options.prior_kind or "depth"} | kind.settings(arg, _context(run, False))


def after(run: Run) -> tuple[str, ...]:
    return ("frames", "cameras", "masks") if run.prior_after_cameras else ("frames",)


def compute(run: Run) -> None:
    kind, arg = run.options.prior_spec
    relative = kind.compute(arg, _context(run))
    atomic_write_json(run.ws.prior_dir / priors.PRIOR_INFO, {"spec": run.options.prior, "relative": relative})


STAGE = Stage("prior", settings, after, compute, version=2)
