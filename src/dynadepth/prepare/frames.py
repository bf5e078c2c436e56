"""The frames stage's algorithms: decode the input, select frames, resize to the working resolution, write WS/frames/.

Inputs: a video file (anything FFmpeg reads: mp4, mov, avi, mkv, webm, ...), a folder of images, or a
Sintel-layout folder (``clean/`` or ``final/`` frames). Odd inputs are handled or refused with a clear
message: rotation metadata is applied, grayscale becomes RGB, 16-bit images are scaled to 8 bits,
alpha is dropped (with a warning), variable frame rate is reported and the timestamps kept.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from PIL import Image, ImageOps

from dynadepth.geometry import resize_intrinsics
from dynadepth.io.atomic import atomic_write_json
from dynadepth.io.errors import FormatError, MissingInput, UsageError
from dynadepth.io.images import PIL_ERRORS, read_image, write_image
from dynadepth.io.sintel import frame_name
from dynadepth.io.video import decode_frames

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".webp")
SIZE_SLACK = 0.05
SQUARE_TOLERANCE = 1e-3
"""Working pixels count as square when the two scales agree to this (0.13 px at the edge of 256 rows)."""
"""The working size's longest side may be this much below --max-size, to find sides whose two scales agree."""


@dataclass
class Selection:
    """Which frames of the input to keep (0-based, ``end`` exclusive) and the working size."""

    start: int = 0
    end: int | None = None
    stride: int = 1
    max_size: int = 448
    """Longest side of the working resolution in pixels; smaller inputs are not upscaled."""
    undistort: tuple[np.ndarray, np.ndarray] | None = None
    """(K, OpenCV distortion coefficients): frames are undistorted before resizing, keeping K."""
    undistort_size: tuple[int, int] | None = None
    """(width, height) of the images ``undistort``'s K is for; None: the input's own resolution."""

    def settings(self) -> dict:
        undistort = None if self.undistort is None else [np.asarray(a).tolist() for a in self.undistort]
        out = {"start": self.start, "end": self.end, "stride": self.stride, "max_size": self.max_size,
               "undistort": undistort}
        return out | ({"undistort_size": list(self.undistort_size)} if self.undistort_size else {})

    def undistortion_for(self, width: int, height: int) -> tuple[np.ndarray, np.ndarray] | None:
        """``undistort`` with its K rescaled to images of width x height (pixel-centre convention)."""
        if self.undistort is None:
            return None
        K, coefficients = (np.asarray(a, float) for a in self.undistort)
        if self.undistort_size and tuple(self.undistort_size) != (width, height):
            (w0, h0) = self.undistort_size
            if abs((width / w0) / (height / h0) - 1) > 0.01:
                raise UsageError(f"the lens to undistort with is for {w0}x{h0} images, the input is {width}x{height}, "
                                 "a different aspect ratio: give the model made from these frames")
            K = resize_intrinsics(K, width / w0, height / h0)
        return K, coefficients


def input_kind(path: Path) -> str:
    """'video', 'images' or 'sintel' (a folder with clean/ or final/)."""
    if not path.exists():
        raise MissingInput(f"{path}: no such file or folder (give a video file, an image folder or a "
                                "Sintel-layout folder)")
    if path.is_file():
        return "video"
    if sintel_frames_dir(path) is not None:
        return "sintel"
    return "images"


def sintel_frames_dir(path: Path) -> Path | None:
    for sub in ("clean", "final"):
        if (path / sub).is_dir() and any((path / sub).glob("*.png")):
            return path / sub
    return None


def working_size(height: int, width: int, max_size: int) -> tuple[int, int]:
    """Square pixels: one scale for both sides, longest side at most ``max_size`` (never upscaled).

    The largest size whose vertical and horizontal scales agree within SQUARE_TOLERANCE (exactly for 16:9,
    4:3 and 3:2: 1920x1080 -> 448x252; 854x480 -> 448x252 to 0.08%), else, within SIZE_SLACK below
    ``max_size``, the one whose scales agree best. Sides need not be multiples of anything: the networks resize
    internally and RAFT pads. Self-calibrated SfM and the focal self-calibration assume square pixels;
    rounding each side to a multiple of 8 on its own made them 1-2% non-square (854x480 -> 448x248).
    """
    if max(height, width) <= max_size:
        return height, width
    long, short = max(height, width), min(height, width)
    best: tuple[float, int, int] | None = None
    for side in range(max_size, max(1, int((1 - SIZE_SLACK) * max_size)) - 1, -1):
        other = max(1, round(short * side / long))
        mismatch = abs(other / short - side / long) / (side / long)
        if best is None or mismatch < best[0] - 1e-12:
            best = (mismatch, side, other)
        if mismatch <= SQUARE_TOLERANCE:
            break
    assert best is not None  # the range holds max_size at least
    _, side, other = best
    return (other, side) if width >= height else (side, other)


def _image_to_rgb8(path: Path) -> np.ndarray:
    """Any still image as (H, W, 3) uint8: gray -> RGB, 16-bit scaled, alpha dropped."""
    try:
        with Image.open(path) as opened:
            opened.load()
            im = ImageOps.exif_transpose(opened)  # a phone's JPEG stores its orientation in EXIF
            mode = im.mode
            if mode in ("I;16", "I;16B", "I;16L", "I"):
                data = np.asarray(im, dtype=np.float64)
                top = 65535.0 if mode != "I" or data.max() > 255 else 255.0
                gray = np.clip(np.rint(data / top * 255.0), 0, 255).astype(np.uint8)
                return np.repeat(gray[..., None], 3, axis=2)
            if "A" in mode or (mode == "P" and "transparency" in im.info):
                log.warning("%s: has an alpha channel; it is ignored (colours kept as they are)", path)
            return np.asarray(im.convert("RGB"))
    except PIL_ERRORS as exc:
        if path.suffix.lower() in (".tif", ".tiff", ".png"):
            image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
            if image is not None:
                return _array_to_rgb8(image[..., ::-1] if image.ndim == 3 else image)
        raise FormatError(path, f"cannot decode image ({exc})", "the file is corrupt or not an image") from exc


def _array_to_rgb8(image: np.ndarray) -> np.ndarray:
    if image.dtype == np.uint16:
        image = np.rint(image / 257.0).astype(np.uint8)
    if image.ndim == 2:
        image = np.repeat(image[..., None], 3, axis=2)
    return np.ascontiguousarray(image[..., :3])


def _decode_video(path: Path, selection: Selection,
                  to_working: Callable[[np.ndarray, str], np.ndarray]) -> tuple[list[np.ndarray], list[int],
                                                                               list[float], float]:
    """The selected frames, each brought to the working size by ``to_working`` as it is decoded: memory
    holds working-size frames only (30 s of 4K at full size would be about 22 GB)."""
    frames, kept, times, fps = [], [], [], 0.0
    for frame in decode_frames(path):
        index, fps = frame.index, frame.fps
        if selection.end is not None and index >= selection.end:
            break
        if index < selection.start or (index - selection.start) % selection.stride:
            continue
        frames.append(to_working(frame.image, f"frame {index}"))
        kept.append(index)
        times.append(frame.time)
    if len(times) > 2:
        steps = np.diff(times)
        if steps.size and steps.max() > 1.5 * np.median(steps) + 1e-6:
            log.warning("%s: variable frame rate (frame intervals %.4f-%.4f s); frames are used in order and "
                        "their timestamps kept in frames.json", path, steps.min(), steps.max())
    return frames, kept, times, fps


def _list_images(folder: Path) -> list[Path]:
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and not p.name.startswith("."))
    if not files:
        raise FormatError(folder, "no image files (png, jpg, tif, bmp, webp)",
                          "give a video file, a folder of frames or a Sintel-layout folder")
    return files


def source_frame_files(path: Path) -> list[Path]:
    """The image files of an image folder or a Sintel-layout folder, in order."""
    return _list_images(sintel_frames_dir(path) or path)


def extract_frames(path: Path, out: Path, selection: Selection) -> dict:
    """Decode, select and resize; write ``out/frame_0001.png ...`` and ``out/frames.json``."""
    kind = input_kind(path)
    if selection.stride < 1 or selection.start < 0:
        raise UsageError(f"`stride` must be >= 1 and `start` >= 0, got {selection.stride} and {selection.start}")
    first: dict = {}

    def to_working(image: np.ndarray, where: str) -> np.ndarray:
        """Undistort and resize one frame to the working size (fixed by the first frame)."""
        if not first:
            height, width = image.shape[:2]
            first.update(size=(height, width), working=working_size(height, width, selection.max_size),
                         undistortion=selection.undistortion_for(width, height))
        elif image.shape[:2] != first["size"]:
            raise FormatError(path, f"frames of different sizes: {where} is {image.shape[1]}x{image.shape[0]}, "
                              f"the first is {first['size'][1]}x{first['size'][0]}", "resize or crop the frames "
                              "to one size")
        if first["undistortion"] is not None:  # a pinhole image with the same K
            image = cv2.undistort(image, *first["undistortion"])
        h, w = first["working"]
        return cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA) if (h, w) != image.shape[:2] else image

    if kind == "video":
        images, kept, times, fps = _decode_video(path, selection, to_working)
        files = None
    else:
        files = source_frame_files(path)
        indices = list(range(len(files)))[selection.start:selection.end:selection.stride]
        files = [files[i] for i in indices]
        images = [to_working(_image_to_rgb8(f), str(f)) for f in files]
        kept, fps = indices, 0.0
        times = [float(i) for i in indices]
    if not images:
        raise FormatError(path, f"no frames selected (start {selection.start}, end {selection.end}, "
                          f"stride {selection.stride})", "check `start`/`end`/`stride` against the input's length")
    if len(images) < 2:
        raise FormatError(path, "only one frame", "dynadepth needs a video of at least 2 frames (10 or more "
                          "for useful results)")
    (height, width), (h, w) = first["size"], first["working"]
    records = []
    for k, (image, index, t) in enumerate(zip(images, kept, times, strict=True)):
        name = frame_name(k)
        write_image(out / f"{name}.png", image)
        records.append({"index": k, "name": name, "source_index": index, "time": t,
                        "source_file": str(files[k]) if files else None})
    meta = {"source": str(path), "kind": kind, "original_size": [height, width], "size": [h, w],
            "scale": [h / height, w / width], "fps": fps, "frames": records}
    atomic_write_json(out / "frames.json", meta)
    log.info("frames: %d of %s (%s, %dx%d -> %dx%d)", len(records), path, kind, width, height, w, h)
    return meta


def load_frames(folder: Path) -> tuple[np.ndarray, list[str]]:
    """The written frames as (N, H, W, 3) uint8 and their names."""
    import json

    meta = json.loads((folder / "frames.json").read_text())
    names = [r["name"] for r in meta["frames"]]
    return np.stack([read_image(folder / f"{n}.png") for n in names]), names
