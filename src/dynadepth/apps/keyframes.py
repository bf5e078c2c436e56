"""Keyframed values: positions, sizes, rotations given at a few frames, linearly interpolated between.

A keyframe list is ``[{"frame": 0, "position": [x, y, z], ...}, {"frame": 20, ...}]`` (frames are
0-based indices of the workspace's frames). Before the first keyframe and after the last the value is
held; a single keyframe is a constant. Rotations are rotation vectors (radians, world axes),
interpolated by spherical linear interpolation.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from dynadepth.extras import MissingExtra, require
from dynadepth.io.errors import MissingInput, UsageError
from dynadepth.io.images import write_image
from dynadepth.io.video import write_video


def read_spec(path: str | Path, what: str):
    """A JSON or YAML file (by suffix: .yaml / .yml are YAML) parsed, with errors naming the file."""
    path = Path(path)
    if not path.is_file():
        raise MissingInput(f"{path}: no such {what} file (JSON or YAML)")
    text = path.read_text()
    try:
        if path.suffix.lower() in (".yaml", ".yml"):
            yaml = require("yaml", f"the YAML {what} file {path}")
            return yaml.safe_load(text)
        return json.loads(text)
    except MissingExtra:
        raise
    except Exception as exc:  # json and yaml raise their own error types
        raise UsageError(f"{path}: cannot parse this {what} file ({exc})") from exc


def _sorted(keyframes: list[dict], what: str) -> list[dict]:
    if not keyframes:
        raise UsageError(f"{what}: at least one keyframe is needed")
    for k in keyframes:
        if "frame" not in k:
            raise UsageError(f"{what}: every keyframe needs a 'frame' (0-based), got {k}")
    return sorted(keyframes, key=lambda k: k["frame"])


def interpolate(keyframes: list[dict], key: str, t: float, default=None, what: str = "keyframes") -> np.ndarray:
    """The value of ``key`` at frame ``t`` (held outside the keyframes)."""
    frames = _sorted(keyframes, what)
    with_key = [k for k in frames if key in k]
    if not with_key:
        if default is None:
            raise UsageError(f"{what}: no keyframe gives '{key}'")
        return np.asarray(default, np.float64)
    times = np.array([k["frame"] for k in with_key], np.float64)
    values = np.array([k[key] for k in with_key], np.float64)
    if key == "rotation" and len(with_key) > 1:
        tc = float(np.clip(t, times[0], times[-1]))
        return Slerp(times, Rotation.from_rotvec(values))(tc).as_rotvec()
    return np.array([np.interp(t, times, values[:, c]) for c in range(values.shape[1])])


def pose(keyframes: list[dict], t: float, what: str = "keyframes") -> np.ndarray:
    """world_from_object (4, 4) at frame t from keyframed 'position' and optional 'rotation'."""
    out = np.eye(4)
    out[:3, :3] = Rotation.from_rotvec(interpolate(keyframes, "rotation", t, (0, 0, 0), what)).as_matrix()
    out[:3, 3] = interpolate(keyframes, "position", t, what=what)
    return out


def write_frames(folder: Path, names: list[str], frames: np.ndarray, fps: float = 24.0) -> None:
    """An app's frames as FOLDER/<name>.png and FOLDER/<folder name>.mp4."""
    for name, frame in zip(names, frames, strict=True):
        write_image(folder / f"{name}.png", frame)
    write_video(folder / f"{folder.name}.mp4", frames, fps=fps)
