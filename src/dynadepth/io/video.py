"""Video files through FFmpeg (PyAV)."""

from __future__ import annotations

import logging
from pathlib import Path

import av
import numpy as np

from dynadepth.io.atomic import atomic_path
from dynadepth.io.errors import FormatError
from dynadepth.io.images import to_uint8

log = logging.getLogger(__name__)


def write_video(path: str | Path, frames: np.ndarray, fps: float = 24.0, crf: int = 18) -> None:
    """Encode (N, H, W, 3) RGB frames (float in [0, 1] or uint8) as an H.264 mp4, atomically.

    4:2:0 chroma needs even sides; odd-sized frames are encoded 4:4:4 instead (fewer players
    support that profile, so a warning says so).
    """
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or len(frames) == 0:
        raise ValueError(f"{path}: need (N, H, W, 3) frames with N >= 1, got {frames.shape}")
    height, width = frames.shape[1:3]
    pix_fmt = "yuv420p"
    if height % 2 or width % 2:
        pix_fmt = "yuv444p"
        log.warning("%s: odd frame size %dx%d, encoding H.264 4:4:4 (some players cannot open it)",
                    path, width, height)
    with atomic_path(path) as tmp:
        with av.open(str(tmp), mode="w", format="mp4") as container:
            stream = container.add_stream("libx264", rate=round(fps))
            stream.width, stream.height, stream.pix_fmt = width, height, pix_fmt
            stream.options = {"crf": str(crf), "preset": "medium"}
            for frame in frames:
                video_frame = av.VideoFrame.from_ndarray(to_uint8(frame), format="rgb24")
                for packet in stream.encode(video_frame):
                    container.mux(packet)
            for packet in stream.encode():
                container.mux(packet)


def read_video(path: str | Path) -> np.ndarray:
    """Decode every frame of a video file as (N, H, W, 3) uint8 RGB."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such video file")
    try:
        with av.open(str(path)) as container:
            if not container.streams.video:
                raise FormatError(path, "the file has no video stream", "is it an audio file?")
            frames = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
    except av.error.FFmpegError as exc:
        raise FormatError(path, f"FFmpeg cannot decode it ({exc})", "the file is corrupt or truncated") from exc
    if not frames:
        raise FormatError(path, "the video has no frames", "the file is empty or truncated")
    return np.stack(frames)
