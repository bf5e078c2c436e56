"""Exchange formats for results: float32 OpenEXR depth and coloured binary PLY point clouds.

- EXR: one float32 channel ``Z`` (z-depth), scanline, ZIP compression, via the OpenEXR bindings.
- PLY: ``binary_little_endian 1.0``, one ``vertex`` element with float32 ``x y z`` and uchar
  ``red green blue``; readable by MeshLab, CloudCompare, Blender, Open3D.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dynadepth.io.atomic import atomic_path
from dynadepth.io.errors import UsageError


def write_exr(path: str | Path, depth: np.ndarray, channel: str = "Z") -> None:
    """Write (H, W) depth as a float32 single-channel EXR (atomically)."""
    import OpenEXR

    depth = np.ascontiguousarray(depth, np.float32)
    if depth.ndim != 2:
        raise UsageError(f"{path}: depth must be (H, W), got shape {depth.shape}")
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with atomic_path(path) as tmp:
        with OpenEXR.File(header, {channel: depth}) as exr:
            exr.write(str(tmp))


def write_ply(path: str | Path, points: np.ndarray, colors: np.ndarray) -> None:
    """Write (M, 3) points with (M, 3) uint8 colours as a binary little-endian PLY (atomically)."""
    points = np.asarray(points, np.float32).reshape(-1, 3)
    colors = np.asarray(colors, np.uint8).reshape(-1, 3)
    if len(points) != len(colors):
        raise UsageError(f"{path}: {len(points)} points but {len(colors)} colours")
    vertex = np.empty(len(points), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                          ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    for k, name in enumerate("xyz"):
        vertex[name] = points[:, k]
    for k, name in enumerate(("red", "green", "blue")):
        vertex[name] = colors[:, k]
    header = ("ply\nformat binary_little_endian 1.0\ncomment dynadepth: world coordinates\n"
              f"element vertex {len(points)}\nproperty float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as handle:
            handle.write(header.encode("ascii"))
            handle.write(vertex.tobytes())
