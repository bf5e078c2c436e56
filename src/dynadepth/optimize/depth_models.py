"""The depth models a run can train (the ``--depth-model`` registry, :data:`DEPTH_MODELS`) and how each is
built for a clip.

- ``residual``: a small CNN correction over the fixed prior, with one log-scale and a deformation grid per
  frame (:class:`dynadepth.model.ResidualDepth`).
- ``finetune``: the paper's model, a single-frame network whose own weights are fine-tuned
  (:class:`dynadepth.model.FinetuneDepth`): the prior's network where the prior is one (``hf:``, ``midas:``,
  ``onnx:``), else a :class:`dynadepth.model.SmallDepthNet` first fitted to the prior stands in for it.

A depth model maps (frame indices (B,), images (B, 3, H, W) in [0, 1], prior (B, 1, H, W)) to positive
depth (B, 1, H, W). A new one is one ``register_depth_model`` call with its builder.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import cast

import torch

from dynadepth.config import TrainConfig
from dynadepth.io.errors import UsageError
from dynadepth.model import FinetuneDepth, SmallDepthNet, fit_to_prior
from dynadepth.model.depth import residual_depth_model
from dynadepth.optimize.checkpoints import DamagedCheckpoint, read_checkpoint, write_checkpoint
from dynadepth.optimize.inputs import ClipInputs
from dynadepth.prepare import priors
from dynadepth.prepare.scale import ALIGN_CLAMP

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class DepthModelContext:
    """What building a depth model reads: the clip (or segment), the training config, the workspace (None:
    no workspace, nothing cached), the --prior spec, the file name the stand-in network is cached under in
    WS/checkpoints/, the prior's ONNX options as the prior stage had them, and the clip frame of the
    inputs' first (a segment's start)."""

    inputs: ClipInputs
    config: TrainConfig
    ws: Path | None
    prior: str = "simulated"
    cache_name: str = "prior_network.pt"
    onnx_options: dict = field(default_factory=dict)
    first_frame: int = 0


@dataclass(frozen=True)
class DepthModelKind:
    """One ``--depth-model`` choice."""

    name: str
    help: str
    build: Callable[[DepthModelContext], torch.nn.Module]
    check: Callable[[str], None] = field(default=lambda prior: None)
    """(the --prior spec): raises before any stage when the model cannot be trained with this prior."""
    adjustments: dict[str, dict] = field(default_factory=dict)
    """Training fields a preset changes for this model (preset -> fields), unless set by hand."""


DEPTH_MODELS: dict[str, DepthModelKind] = {}
"""Every --depth-model choice, by name."""


def register_depth_model(kind: DepthModelKind) -> DepthModelKind:
    """Add a --depth-model choice (a later one of the same name replaces it)."""
    DEPTH_MODELS[kind.name] = kind
    return kind


def parse_depth_model(name: str) -> DepthModelKind:
    if name not in DEPTH_MODELS:
        raise UsageError(f"depth model {name!r}: use {' or '.join(DEPTH_MODELS)}")
    return DEPTH_MODELS[name]


def build_depth_model(inputs: ClipInputs, config: TrainConfig, ws: Path | None, prior: str = "simulated",
                      cache_name: str = "prior_network.pt", onnx_options: dict | None = None,
                      first_frame: int = 0) -> torch.nn.Module:
    """The configured depth model (``config.depth.model``) for ``inputs``. Seeded with
    ``config.schedule.seed``, so that a run's result depends on its settings only, not on what drew random
    numbers before it."""
    torch.manual_seed(config.schedule.seed)
    kind = parse_depth_model(config.depth.model)
    return kind.build(DepthModelContext(inputs, config, ws, prior, cache_name, onnx_options or {}, first_frame))


def _residual(ctx: DepthModelContext) -> torch.nn.Module:
    return residual_depth_model(ctx.inputs.frames, ctx.config)


def _finetune(ctx: DepthModelContext) -> torch.nn.Module:
    """The prior's own network when it is one (step 0 reproduces the training prior, a relative network's
    disparity aligned as the scale stage aligned it); otherwise a :class:`SmallDepthNet` first fitted to the
    prior stands in for it (cached in WS/checkpoints/``ctx.cache_name``)."""
    inputs, config = ctx.inputs, ctx.config
    kind, arg = priors.parse_prior(ctx.prior)
    frames, per_frame_scale = inputs.frames, config.depth.finetune_scales
    if kind.network is not None and arg is not None:
        network = kind.network(arg, ctx.onnx_options)
        alignment = _prior_alignment(ctx.ws, ctx.first_frame, inputs.frames) if ctx.ws is not None else None
        return FinetuneDepth(network.eval(), alignment, ALIGN_CLAMP, frames=frames, per_frame_scale=per_frame_scale)
    network = SmallDepthNet(width=config.depth.residual_width)
    cache = ctx.ws / "checkpoints" / ctx.cache_name if ctx.ws is not None else None
    fitted = cache is not None and cache.is_file()
    try:
        if cache is not None and fitted:
            network.load_state_dict(read_checkpoint(cache))
    except DamagedCheckpoint as exc:
        log.warning("optimize: %s; fitting the stand-in network again", exc)
        fitted = False
    if not fitted:
        # a FrameStore (a long clip's lazy frames) is indexed like the tensor it stands for
        images, prior = cast(torch.Tensor, inputs.images), cast(torch.Tensor, inputs.prior)
        error = fit_to_prior(network, images, prior, steps=config.depth.prior_fit_steps,
                             seed=config.schedule.seed)
        log.info("fitted the stand-in network to the prior: mean |log error| %.3f", error)
        if cache is not None:
            write_checkpoint(cache, network.state_dict())
    return FinetuneDepth(network, frames=frames, per_frame_scale=per_frame_scale)


def _prior_alignment(ws: Path, first: int, frames: int) -> torch.Tensor | None:
    """(frames, 2) per-frame (a, b) of the scale stage's disparity alignment of the prior (scale.json)
    from clip frame ``first`` on, or None where the prior was not aligned in scale and shift."""
    path = ws / "scale.json"
    record = json.loads(path.read_text()).get("alignment") if path.is_file() else None
    if not record:
        return None
    per_frame = record["per_frame"]
    return torch.tensor([[per_frame[str(i)]["a"], per_frame[str(i)]["b"]] for i in range(first, first + frames)],
                        dtype=torch.float64)


register_depth_model(DepthModelKind(
    "residual", "a CNN correction over the fixed prior, with a log-scale and a deformation grid per frame",
    _residual))
# Fine-tuning a pretrained network's own weights (not a zero-initialised correction): fast's 6e-4 trains
# FastDepth's static scene further but throws its moving objects off (photoreal kitchen at 128x224, exact
# cameras and flow: Dynamic L1 rel 0.274 -> 0.755); 2e-5 keeps them (-> 0.086) (docs/experiments.md,
# "Fine-tuning an ONNX network").
register_depth_model(DepthModelKind(
    "finetune", "the prior network's own weights fine-tuned, as in the paper (a stand-in network fitted to the "
    "prior where the prior is no network)", _finetune, check=priors.check_finetunable,
    adjustments={"fast": {"lr_depth": 2e-5}}))
