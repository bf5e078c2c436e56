"""Networks of the method: positional encoding, the scene-flow MLP, motion models, depth models."""

from dynadepth.model.depth import FinetuneDepth, ResidualDepth, SmallDepthNet, fit_to_prior
from dynadepth.model.encoding import positional_encoding
from dynadepth.model.motion import AnalyticMotion, MLPMotion, MotionModel, StaticMotion
from dynadepth.model.scene_flow import SceneFlowMLP, SceneNormalizer

__all__ = [
    "AnalyticMotion",
    "FinetuneDepth",
    "MLPMotion",
    "MotionModel",
    "ResidualDepth",
    "SceneFlowMLP",
    "SceneNormalizer",
    "SmallDepthNet",
    "StaticMotion",
    "fit_to_prior",
    "positional_encoding",
]
