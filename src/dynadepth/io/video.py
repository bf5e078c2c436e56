"""Video files through FFmpeg (PyAV)."""

from __future__ import annotations

import logging
import struct
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import av
import numpy as np

from dynadepth.io.atomic import atomic_path
from dynadepth.io.errors import FormatError, MissingInput, UsageError
from dynadepth.io.images import to_uint8

log = logging.getLogger(__name__)


def write_video(path: str | Path, frames: np.ndarray, fps: float = 24.0, crf: int = 18, rotation: int = 0) -> None:
    """Encode (N, H, W, 3) RGB frames (float in [0, 1] or uint8) as an H.264 mp4, atomically.

    4:2:0 chroma needs even sides; odd-sized frames are encoded 4:4:4 instead (fewer players
    support that profile, so a warning says so). ``rotation`` (degrees counter-clockwise, a multiple of
    90) is how a player must turn the stored frames to show them, as a phone records portrait video:
    the frames are stored turned the other way and the track's display matrix says so.
    """
    if rotation % 90:
        raise UsageError(f"rotation {rotation}: use a multiple of 90 degrees")
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or len(frames) == 0:
        raise UsageError(f"{path}: need (N, H, W, 3) frames with N >= 1, got {frames.shape}")
    height, width = frames.shape[1:3]
    pix_fmt = "yuv420p"
    if height % 2 or width % 2:
        pix_fmt = "yuv444p"
        log.warning("%s: odd frame size %dx%d, encoding H.264 4:4:4 (some players cannot open it)",
                    path, width, height)
    frames = np.rot90(frames, k=-(rotation // 90) % 4, axes=(1, 2)) if rotation % 360 else frames
    height, width = frames.shape[1:3]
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
        if rotation % 360:
            set_display_rotation(tmp, rotation)


_MATRIX_ONE, _MATRIX_W = 1 << 16, 1 << 30  # 16.16 and 2.30 fixed point, as ISO/IEC 14496-12 stores them


def set_display_rotation(path: str | Path, rotation: int) -> None:
    """Write the display matrix of an mp4's (first) video track: turn by ``rotation`` degrees
    counter-clockwise to show, as FFmpeg (and PyAV's ``frame.rotation``) report it."""
    data = bytearray(Path(path).read_bytes())
    at = data.find(b"tkhd")
    if at < 4:
        raise FormatError(path, "no track header (tkhd) box", "write it with write_video first")
    version = data[at + 4]
    # after the box type: version and flags (4), times, track id, reserved, duration (5 x 4, or 8+8+4+4+8
    # in version 1), reserved (8), layer, alternate group, volume, reserved (2 each): then the matrix
    offset = at + 4 + 4 + (32 if version == 1 else 20) + 8 + 8
    cos, sin = {0: (1, 0), 90: (0, 1), 180: (-1, 0), 270: (0, -1)}[rotation % 360]
    # stored as a, b, u, c, d, v, x, y, w; [a b; c d] = [cos -sin; sin cos] reads back as +rotation in FFmpeg
    matrix = [cos * _MATRIX_ONE, -sin * _MATRIX_ONE, 0, sin * _MATRIX_ONE, cos * _MATRIX_ONE, 0, 0, 0, _MATRIX_W]
    data[offset:offset + 36] = struct.pack(">9i", *matrix)
    Path(path).write_bytes(bytes(data))


@dataclass
class VideoFrame:
    """One decoded frame: its index in the file, the image upright (display matrix applied) as (H, W, 3)
    uint8 RGB, its time in seconds, and the stream's average frame rate (0 when the file does not say)."""

    index: int
    image: np.ndarray
    time: float
    fps: float


def decode_frames(path: str | Path) -> Iterator[VideoFrame]:
    """Every frame of a video file, one at a time (memory holds one frame), turned upright.

    A file FFmpeg cannot open, without a video stream or whose first frame cannot be decoded raises a
    FormatError naming it; decoding that fails later stops with a warning, the frames read so far kept.
    """
    path = Path(path)
    if not path.is_file():
        raise MissingInput(f"{path}: no such video file")
    try:
        container = av.open(str(path))
    except (av.error.FFmpegError, UnicodeDecodeError) as exc:
        raise FormatError(path, f"FFmpeg cannot open it ({exc})",
                          "is it a video file? try re-encoding it with ffmpeg -i IN -c:v libx264 OUT.mp4") from exc
    with container:
        if not container.streams.video:
            raise FormatError(path, "the file has no video stream", "is it an audio file?")
        stream = container.streams.video[0]
        fps = float(stream.average_rate) if stream.average_rate else 0.0
        index = 0
        try:
            for frame in container.decode(stream):
                image: np.ndarray = frame.to_ndarray(format="rgb24")
                rotation = int(frame.rotation or 0) % 360  # the display matrix (PyAV >= 14.1)
                if rotation:
                    # The display matrix's angle is counter-clockwise; np.rot90 turns counter-clockwise.
                    image = np.ascontiguousarray(np.rot90(image, k=rotation // 90))
                time = float(frame.time) if frame.time is not None else index / max(fps, 1e-9)
                yield VideoFrame(index, image, time, fps)
                index += 1
        except av.error.FFmpegError as exc:
            if not index:
                raise FormatError(path, f"FFmpeg cannot decode it ({exc})", "the file is corrupt or truncated") from exc
            log.warning("%s: decoding stopped at frame %d (%s); keeping the %d frames read", path, index, exc, index)


def read_video(path: str | Path) -> np.ndarray:
    """Decode every frame of a video file as (N, H, W, 3) uint8 RGB, upright."""
    frames = [frame.image for frame in decode_frames(path)]
    if not frames:
        raise FormatError(Path(path), "the video has no frames", "the file is empty or truncated")
    return np.stack(frames)
