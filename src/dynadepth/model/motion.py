"""Motion models: where does a world point of frame i go by frame j?  One interface, three models.

- ``mlp``: the method. The scene-flow MLP, unrolled for gaps over one frame (paper Eq. 6).
- ``analytic``: the paper's Sec. 5.1 baseline, S = X_j(p_ij(x)) - X_i(x) from the current depths and
  the input flow (satisfies L_2D and L_disp by construction; only L_prior drives it).
- ``static``: zero scene flow, the static-scene (CVD-style) baseline.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import torch
from torch import Tensor, nn

from dynadepth.model.scene_flow import SceneFlowMLP


class MotionModel(nn.Module, ABC):
    """S_{i->j} for world points of frame i.

    ``target_points`` are X_j(p_ij(x)): frame j's own world points at the flow target, which only
    the analytic model uses.
    """

    name: str = ""

    @abstractmethod
    def scene_flow(self, points: Tensor, i: int, j: int, target_points: Tensor) -> Tensor:
        """(P, 3) world points of frame i -> (P, 3) scene flow to frame j."""


class MLPMotion(MotionModel):
    name = "mlp"

    def __init__(self, mlp: SceneFlowMLP) -> None:
        super().__init__()
        self.mlp = mlp

    def scene_flow(self, points: Tensor, i: int, j: int, target_points: Tensor) -> Tensor:
        return self.mlp.unroll(points, i, j)


class AnalyticMotion(MotionModel):
    name = "analytic"

    def scene_flow(self, points: Tensor, i: int, j: int, target_points: Tensor) -> Tensor:
        return target_points - points


class StaticMotion(MotionModel):
    name = "static"

    def scene_flow(self, points: Tensor, i: int, j: int, target_points: Tensor) -> Tensor:
        return torch.zeros_like(points)
