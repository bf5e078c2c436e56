"""Every named scene: the analytic ray-cast scenes (:mod:`dynadepth.synthetic.scenes`, the fast fixtures of
the tests) and the physically rendered ones (:mod:`dynadepth.synthetic.photoreal`)."""

from __future__ import annotations

from collections.abc import Callable

from dynadepth.io.errors import UsageError
from dynadepth.synthetic.photoreal import PHOTOREAL
from dynadepth.synthetic.scene import Scene
from dynadepth.synthetic.scenes import SCENES as ANALYTIC

SCENES: dict[str, Callable[..., Scene]] = ANALYTIC | PHOTOREAL

DEFAULT_SIZE = {"analytic": (128, 224), "photoreal": (256, 448)}
"""HxW a scene of each kind is rendered at unless told."""


def scene_kind(name: str) -> str:
    """``photoreal`` or ``analytic``."""
    return "photoreal" if name in PHOTOREAL else "analytic"


def make_scene(name: str, frames: int = 48, height: int | None = None, width: int | None = None,
               seed: int = 0) -> Scene:
    """Build the named scene (every parameter drawn from ``seed``); the size defaults to its kind's."""
    if name not in SCENES:
        raise UsageError(f"unknown scene {name!r}; known scenes: {', '.join(sorted(SCENES))}")
    if frames < 2:
        raise UsageError(f"a scene needs at least 2 frames, got {frames}")
    default = DEFAULT_SIZE[scene_kind(name)]
    return SCENES[name](frames=frames, height=height or default[0], width=width or default[1], seed=seed)
