"""The scene-flow MLP G(X, t) -> S_{t->t+1}, and its unrolling to any later frame (paper Eq. 6)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from dynadepth.model.encoding import positional_encoding

TIME_MARGIN = 0.8
"""Normalised time spans [-TIME_MARGIN, TIME_MARGIN]: well inside the encoding's period of 2."""

SPACE_LINEAR = 0.9
"""Normalised coordinates up to this magnitude are used as they are; beyond it they are squeezed smoothly
below SPACE_BOUND, so that a point outside the scene's radius (the sky, a far background, a point carried
far off) never wraps around the encoding's period onto the scene's own points."""

SPACE_BOUND = 0.98


@dataclass(frozen=True)
class SceneNormalizer:
    """Maps world points and frame indices to the values of order 1 the encoding expects.

    X_n = (X - centre) / radius, t_n = TIME_MARGIN (2 t / (frames - 1) - 1), in [-0.8, 0.8] over the clip:
    the encoding has period 2, so over [-1, 1] the last frame would encode exactly as the first and
    near-end times would be tied to near-start ones. Space keeps the scene's points inside +-0.8 likewise
    (the radius) and squeezes each coordinate beyond SPACE_LINEAR into (SPACE_LINEAR, SPACE_BOUND):
    c -> sign(c) (l + w tanh((|c| - l) / w)), l = SPACE_LINEAR, w = SPACE_BOUND - l (continuous, slope 1 at l).
    """

    centre: tuple[float, float, float]
    radius: float
    frames: int

    def points(self, points: Tensor) -> Tensor:
        x = (points - points.new_tensor(self.centre)) / self.radius
        magnitude, width = x.abs(), SPACE_BOUND - SPACE_LINEAR
        squeezed = torch.sign(x) * (SPACE_LINEAR + width * torch.tanh((magnitude - SPACE_LINEAR) / width))
        return torch.where(magnitude <= SPACE_LINEAR, x, squeezed)

    def time(self, t: Tensor | float, like: Tensor) -> Tensor:
        t = torch.as_tensor(t, dtype=like.dtype, device=like.device)
        return TIME_MARGIN * (2.0 * t / max(self.frames - 1, 1) - 1.0)

    def to_dict(self) -> dict:
        return {"centre": list(self.centre), "radius": self.radius, "frames": self.frames}


class SceneFlowMLP(nn.Module):
    """G(X, t): a world point at frame t -> its 3D displacement to frame t + 1, in world units.

    Input (x, y, z, t) normalised by a :class:`SceneNormalizer`, positionally encoded with
    ``frequencies`` pairs each; ``hidden_layers`` ReLU layers of ``width``; linear output times
    ``output_scale`` (in normalised units: per-frame motion is a small fraction of the scene), then
    times the scene radius back to world units.
    """

    def __init__(self, normalizer: SceneNormalizer, frequencies: int = 16, hidden_layers: int = 4,
                 width: int = 256, output_scale: float = 0.01) -> None:
        super().__init__()
        self.normalizer = normalizer
        self.frequencies = frequencies
        self.output_scale = output_scale
        layers: list[nn.Module] = []
        in_features = 4 * 2 * frequencies
        for _ in range(hidden_layers):
            layers += [nn.Linear(in_features, width), nn.ReLU(inplace=True)]
            in_features = width
        layers.append(nn.Linear(in_features, 3))
        self.net = nn.Sequential(*layers)

    def forward(self, points: Tensor, t: Tensor | float) -> Tensor:
        """points (..., 3) world at frame t (scalar or (...,)) -> S_{t->t+1} (..., 3) world."""
        x = self.normalizer.points(points)
        tn = self.normalizer.time(t, x).expand(x.shape[:-1]).unsqueeze(-1)
        features = positional_encoding(torch.cat([x, tn], dim=-1), self.frequencies)
        # the layers on one (points, features) matrix: with the points' leading dimensions kept, forward +
        # backward of a window's unrolling ran 8% slower (the gradients' extra copies)
        out = self.net(features.reshape(-1, features.shape[-1])).view(*x.shape[:-1], 3)
        return out * (self.output_scale * self.normalizer.radius)

    def unroll(self, points: Tensor, i: int, j: int) -> Tensor:
        """S_{i->j} of points at frame i, j >= i: step the MLP j - i times (paper Eq. 6).

        X~_i = X, X~_{k+1} = X~_k + G(X~_k, k); returns X~_j - X.
        """
        if j < i:
            raise ValueError(f"unroll needs j >= i, got i={i}, j={j} (backward gaps are not modelled)")
        current = points
        for k in range(i, j):
            current = current + self(current, float(k))
        return current - points
