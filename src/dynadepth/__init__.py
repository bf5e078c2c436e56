"""dynadepth: consistent depth of moving objects in video.

An implementation of "Consistent Depth of Moving Objects in Video" (Zhang et al., SIGGRAPH 2021):
per-frame depth that is geometrically and temporally consistent, camera poses and dense 3D scene flow.
"""

__version__ = "0.1.0"
