"""Readers and writers for the MPI Sintel formats (.dpt depth, .cam cameras, .flo optical flow).

Layouts, all little-endian:
- ``.dpt``: float32 tag 202021.25, int32 width, int32 height, float32 depth[height, width].
- ``.cam``: float32 tag 202021.25, float64 K[3, 3], float64 cam_from_world[3, 4] (row-major).
- ``.flo``: float32 tag 202021.25, int32 width, int32 height, float32 (u, v) interleaved per pixel.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dynadepth.io.atomic import atomic_write_bytes
from dynadepth.io.errors import FormatError, MissingInput, UsageError

TAG_FLOAT = 202021.25
_MAX_SIDE = 1 << 16


def _read(path: str | Path) -> bytes:
    path = Path(path)
    if not path.is_file():
        raise MissingInput(f"{path}: no such file")
    return path.read_bytes()


def _check_tag(path: str | Path, data: bytes, kind: str) -> None:
    if len(data) < 4:
        raise FormatError(path, f"file is {len(data)} bytes, too short for a Sintel {kind} header",
                          "the file is truncated or empty; regenerate it")
    tag = np.frombuffer(data[:4], "<f4")[0]
    if tag != np.float32(TAG_FLOAT):
        raise FormatError(path, f"wrong tag {tag!r}, expected {TAG_FLOAT} for a Sintel {kind} file",
                          "is this really a Sintel file, written little-endian?")


def _read_size(path: str | Path, data: bytes, kind: str) -> tuple[int, int]:
    if len(data) < 12:
        raise FormatError(path, f"file is {len(data)} bytes, too short for a Sintel {kind} header",
                          "the file is truncated; regenerate it")
    width, height = (int(x) for x in np.frombuffer(data[4:12], "<i4"))
    if not (0 < width < _MAX_SIDE and 0 < height < _MAX_SIDE):
        raise FormatError(path, f"implausible size {width}x{height} in the header", "the header is corrupt")
    return width, height


def _check_length(path: str | Path, data: bytes, expected: int, what: str) -> None:
    if len(data) != expected:
        state = "truncated" if len(data) < expected else "longer than its header says"
        raise FormatError(path, f"file is {len(data)} bytes but {what} needs {expected}: {state}",
                          "regenerate or re-download the file")


def read_dpt(path: str | Path) -> np.ndarray:
    """Read a Sintel depth file: (H, W) float32 z-depth."""
    data = _read(path)
    _check_tag(path, data, "depth (.dpt)")
    width, height = _read_size(path, data, "depth (.dpt)")
    _check_length(path, data, 12 + 4 * width * height, f"a {width}x{height} depth map")
    return np.frombuffer(data, "<f4", offset=12).reshape(height, width).astype(np.float32)


def write_dpt(path: str | Path, depth: np.ndarray) -> None:
    """Write (H, W) depth as a Sintel .dpt file (atomically)."""
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise UsageError(f"{path}: depth must be (H, W), got shape {depth.shape}")
    height, width = depth.shape
    header = np.array([TAG_FLOAT], "<f4").tobytes() + np.array([width, height], "<i4").tobytes()
    atomic_write_bytes(path, header + depth.astype("<f4").tobytes())


def read_cam(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a Sintel camera file: (K (3, 3), cam_from_world (3, 4)), both float64."""
    data = _read(path)
    _check_tag(path, data, "camera (.cam)")
    _check_length(path, data, 4 + 8 * (9 + 12), "K (3x3) and an extrinsic (3x4) in float64")
    values = np.frombuffer(data, "<f8", offset=4)
    return values[:9].reshape(3, 3).copy(), values[9:].reshape(3, 4).copy()


def write_cam(path: str | Path, K: np.ndarray, cam_from_world: np.ndarray) -> None:
    """Write a Sintel .cam file. ``cam_from_world`` may be (3, 4) or (4, 4)."""
    K = np.asarray(K, np.float64)
    extrinsic = np.asarray(cam_from_world, np.float64)[:3]
    if K.shape != (3, 3) or extrinsic.shape != (3, 4):
        raise UsageError(f"{path}: need K (3, 3) and cam_from_world (3, 4), got {K.shape} and {extrinsic.shape}")
    data = np.array([TAG_FLOAT], "<f4").tobytes() + K.astype("<f8").tobytes() + extrinsic.astype("<f8").tobytes()
    atomic_write_bytes(path, data)


def read_flo(path: str | Path) -> np.ndarray:
    """Read a Sintel/Middlebury flow file: (H, W, 2) float32, (du, dv) in pixels."""
    data = _read(path)
    _check_tag(path, data, "flow (.flo)")
    width, height = _read_size(path, data, "flow (.flo)")
    _check_length(path, data, 12 + 8 * width * height, f"a {width}x{height} flow field")
    return np.frombuffer(data, "<f4", offset=12).reshape(height, width, 2).astype(np.float32)


def write_flo(path: str | Path, flow: np.ndarray) -> None:
    """Write (H, W, 2) flow as a .flo file (atomically)."""
    flow = np.asarray(flow)
    if flow.ndim != 3 or flow.shape[2] != 2:
        raise UsageError(f"{path}: flow must be (H, W, 2), got shape {flow.shape}")
    height, width = flow.shape[:2]
    header = np.array([TAG_FLOAT], "<f4").tobytes() + np.array([width, height], "<i4").tobytes()
    atomic_write_bytes(path, header + flow.astype("<f4").tobytes())


EXACT_FLOW_DIR = "exact_flow"
"""A synthetic folder's exact flow between frames i and j: exact_flow/IIII_JJJJ.npz (0-based frame indices),
keys ``flow`` (H, W, 2) float32 px from i to j and ``visible`` (H, W) bool (the target visible in j)."""

EXACT_SCENE_FLOW_DIR = "exact_scene_flow"
"""A synthetic folder's exact scene flow S_{i->j}: exact_scene_flow/IIII_JJJJ.npz, key ``scene_flow``
(H, W, 3) float32 in world units, for frame i's pixels, j = i + k for k in EXACT_SCENE_FLOW_GAPS."""

EXACT_SCENE_FLOW_GAPS = (1, 8)
"""Gaps of the exact scene flow a synthetic folder holds: where the runs score their scene flow."""


def pair_file(folder: str | Path, i: int, j: int) -> Path:
    """The file of frame pair (i, j) in an exact_flow/ or exact_scene_flow/ folder."""
    return Path(folder) / f"{i:04d}_{j:04d}.npz"


def frame_name(i: int) -> str:
    """The file stem of 0-based frame i, in a workspace and a Sintel-layout folder alike: frame_0001 is frame 0."""
    return f"frame_{i + 1:04d}"
