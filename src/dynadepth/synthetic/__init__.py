"""Synthetic scenes with exact ground truth, and the simulated single-frame prior.

>>> from dynadepth.synthetic import make_scene, render_clip
>>> clip = render_clip(make_scene("cube", frames=4, height=32, width=48, seed=1))
>>> flow, visible = clip.flow(0, 3)   # exact flow between any two frames
"""

from dynadepth.synthetic.catalog import SCENES, make_scene
from dynadepth.synthetic.clip import SyntheticClip, frame_name, render_clip, write_sintel_folder
from dynadepth.synthetic.prior import PriorConfig, simulate_prior
from dynadepth.synthetic.scene import Primitive, Scene, Trajectory

__all__ = [
           "SCENES",
           "Primitive",
           "PriorConfig",
           "Scene",
           "SyntheticClip",
           "Trajectory",
           "frame_name",
           "make_scene",
           "render_clip",
           "simulate_prior",
           "write_sintel_folder",
]
