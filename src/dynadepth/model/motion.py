"""Motion models: where does a world point of frame i go by frame j?  One interface, three models.

- ``mlp``: the method. The scene-flow MLP, unrolled for gaps over one frame (paper Eq. 6).
- ``analytic``: the paper's Sec. 5.1 baseline, S = X_j(p_ij(x)) - X_i(x) from the current depths and
  the input flow (satisfies L_2D and L_disp by construction; only L_prior drives it).
- ``static``: zero scene flow, the static-scene (CVD-style) baseline.

Each is a :class:`MotionModel` subclass in :data:`MOTION_MODELS` (the ``--motion`` registry): a new one is a
subclass with its ``name``, ``help`` and ``learned`` and a ``@register_motion`` above it. The trainer asks a
model for its scene flow through this interface only: :meth:`MotionModel.unrolled`
(every anchor's scene flow to every later frame of a window, from one unrolling; None for models whose
scene flow is not a function of the points alone), :meth:`MotionModel.scene_flow` (from the flow
target's points) and :meth:`MotionModel.step` / :meth:`MotionModel.carry` (dense outputs).
"""

from __future__ import annotations

import itertools
from abc import ABC, abstractmethod

import torch
from torch import Tensor, nn

from dynadepth.io.errors import UsageError
from dynadepth.model.scene_flow import SceneFlowMLP
from dynadepth.runtime import bf16_autocast

CHUNK = 4096
"""Points per MLP call in the dense outputs: a chunk's 256-wide activations (4 MB in fp32) stay near the
cores' caches; a 224x384 frame's scene flow took 1.3-1.5x as long in chunks of 65536 (AVX2 fp32, and
AVX-512 bf16), the same values."""


class MotionModel(nn.Module, ABC):
    """S_{i->j} for world points of frame i.

    ``target_points`` are X_j(p_ij(x)): frame j's own world points at the flow target, which only
    the analytic model uses.
    """

    name: str = ""
    help: str = ""
    """One line for the CLI's help."""
    learned: bool = False
    """True when the model has parameters that the training fits (the MLP)."""
    reads_flow: bool = False
    """True when the scene flow is read off the input flow and the depths (the analytic baseline): the
    trainer then calls :meth:`scene_flow` with the flow targets' points for L_prior's second step and for
    the dense output too (where :meth:`step` gives None), so the model alone says what it does with them."""

    @abstractmethod
    def scene_flow(self, points: Tensor, i: int, j: int, target_points: Tensor) -> Tensor:
        """(P, 3) world points of frame i -> (P, 3) scene flow to frame j."""

    @abstractmethod
    def step(self, points: Tensor, t: float) -> Tensor | None:
        """S_{t->t+1} (..., 3) of world points at frame t, or None when the model needs the flow for it."""

    def unrolled(self, points: Tensor, anchor_t: Tensor, lengths: list[int]) -> list[Tensor] | None:
        """[S_{a->a+1}, S_{a->a+2}, ...] for the anchors' points (A, P, 3) at times ``anchor_t`` (A, 1),
        anchor n carried ``lengths[n]`` steps, or None when the scene flow is not a function of the
        points (the trainer then uses :meth:`scene_flow` with the flow targets' points)."""
        return None

    def carry(self, points: Tensor, i: int, k: int) -> Tensor | None:
        """Frame i's points carried k frames on (X + S_{i->i+k}, one step at a time), or None."""
        current = points
        for s in range(k):
            step = self.step(current, float(i + s))
            if step is None:
                return None
            current = current + step
        return current

    @classmethod
    def build(cls, mlp: SceneFlowMLP) -> MotionModel:
        """The model for a training whose scene-flow MLP is ``mlp`` (which only a learned model uses)."""
        return cls()

    def use_bf16(self, on: bool) -> None:
        """Run under bf16 autocast (the trainer's precision choice); a model without a network ignores it."""


MOTION_MODELS: dict[str, type[MotionModel]] = {}
"""Every --motion choice, by name, in the order the help lists them."""


def register_motion(cls: type[MotionModel]) -> type[MotionModel]:
    """Add a --motion choice (a class decorator; a later one of the same name replaces it)."""
    MOTION_MODELS[cls.name] = cls
    return cls


@register_motion
class MLPMotion(MotionModel):
    """The scene-flow MLP; ``bf16`` runs it under bf16 autocast (the trainer's precision choice)."""

    name = "mlp"
    help = "the method: the scene-flow MLP, unrolled for gaps over one frame"
    learned = True

    @classmethod
    def build(cls, mlp: SceneFlowMLP) -> MotionModel:
        return cls(mlp)

    def __init__(self, mlp: SceneFlowMLP) -> None:
        super().__init__()
        self.mlp = mlp
        self.bf16 = False

    def use_bf16(self, on: bool) -> None:
        self.bf16 = on

    def _forward(self, points: Tensor, t: Tensor | float) -> Tensor:
        with bf16_autocast(points.device.type, self.bf16):
            return self.mlp(points, t).float()

    def scene_flow(self, points: Tensor, i: int, j: int, target_points: Tensor) -> Tensor:
        return self.mlp.unroll(points, i, j)

    def step(self, points: Tensor, t: float) -> Tensor:
        return torch.cat([self._forward(chunk, t) for chunk in points.split(CHUNK)])

    def unrolled(self, points: Tensor, anchor_t: Tensor, lengths: list[int]) -> list[Tensor]:
        """Step s is (A_s, P, 3) for the first A_s anchors, those whose length exceeds s: lengths must not
        increase along the anchors (in a window of 9 frames the last anchors' pairs are short, and not
        carrying them further halves the MLP's work without changing any scored scene flow)."""
        if any(b > a for a, b in itertools.pairwise(lengths)):
            raise ValueError(f"unroll lengths must not increase along the anchors: {lengths}")
        current, out = points, []
        for s in range(max(lengths, default=0)):
            active = sum(n > s for n in lengths)
            current = current[:active] + self._forward(current[:active], anchor_t[:active] + s)
            out.append(current - points[:active])
        return out


@register_motion
class AnalyticMotion(MotionModel):
    name = "analytic"
    help = "the paper's baseline: scene flow read off the input flow and the current depths"
    reads_flow = True

    def scene_flow(self, points: Tensor, i: int, j: int, target_points: Tensor) -> Tensor:
        return target_points - points

    def step(self, points: Tensor, t: float) -> None:
        return None


@register_motion
class StaticMotion(MotionModel):
    name = "static"
    help = "zero scene flow: the static-scene baseline"

    def scene_flow(self, points: Tensor, i: int, j: int, target_points: Tensor) -> Tensor:
        return torch.zeros_like(points)

    def step(self, points: Tensor, t: float) -> Tensor:
        return torch.zeros_like(points)


def motion_kind(name: str) -> type[MotionModel]:
    """The registered motion model ``name`` (config ``motion``)."""
    if name not in MOTION_MODELS:
        raise UsageError(f"motion {name!r}: use one of {', '.join(MOTION_MODELS)}")
    return MOTION_MODELS[name]


def make_motion(name: str, mlp: SceneFlowMLP) -> MotionModel:
    """The motion model ``name`` (config ``motion``); the MLP is used by a learned model only."""
    return motion_kind(name).build(mlp)
