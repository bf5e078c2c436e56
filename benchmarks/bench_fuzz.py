"""Fuzzed inputs: every reader a user's file or option reaches, fed damaged versions of valid inputs.

    python benchmarks/bench_fuzz.py [--cases 10000] [--readers video image ...] [--json OUT]

Each reader starts from a valid input of its kind (a small H.264 mp4, a PNG frame (read as a workspace
reads it, and as an image folder's frame is decoded), a mask, a Middlebury
.flo, a flow .npz, a cameras.json, a TUM trajectory, a COLMAP text model, an ``--intrinsics`` string, a
``--set`` value, a batch list), and Hypothesis draws mutations of it: bytes flipped, cut, inserted,
repeated or replaced; for text formats also numbers swapped for nan / inf / huge / negative / words,
lines dropped or repeated, JSON keys renamed. Each case must end in one of two ways:

- an error the CLI reports as dynadepth's own (exit 2: a DynadepthError, or an OSError of the system)
  whose message names the file (the option, for strings);
- a result that passes the reader's check (shapes, dtypes, finite values where the format promises them).

Anything else is a crash (another exception type, or an error that does not name the file); a case that
runs over 10 s is a hang. Prints JSON, then a table: cases / errors / results / crashes / hangs per reader,
with the first crashes' messages.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import re
import signal
import sys
import tempfile
import traceback
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import seed as hypothesis_seed
from hypothesis import strategies as st

from dynadepth.batch import expand_inputs
from dynadepth.config import make_config
from dynadepth.io.atomic import save_npz
from dynadepth.io.errors import DynadepthError
from dynadepth.io.flow_files import load_flow, pair_path
from dynadepth.io.images import read_image, read_mask, write_image
from dynadepth.io.sintel import read_flo, write_flo
from dynadepth.io.video import read_video, write_video
from dynadepth.prepare.cameras import (
    Cameras,
    load_colmap,
    load_json,
    load_tum,
    parse_distortion,
    parse_intrinsics,
    write_colmap_text,
    write_tum,
)
from dynadepth.prepare.frames import _image_to_rgb8
from dynadepth.runtime import machine_info
from shared_options import emit_json

HANG_SECONDS = 10
OWN_ERRORS = (DynadepthError, OSError)
"""What the CLI turns into exit 2 with the message (cli.main); anything else it shows with a traceback."""
NAMES = [f"frame_{i + 1:04d}" for i in range(4)]
SIZE = (24, 32)


@dataclass
class Reader:
    """A reader under test: the valid input it starts from (bytes of a file called ``file_name``, or a
    string), how it is read, and what a result must satisfy."""

    name: str
    file_name: str | None  # None: the input is a string (an option's value), not a file
    make: Callable[[Path], bytes]
    read: Callable[[Path | str], object]
    check: Callable[[object], bool]
    text: bool = False  # text formats also get token mutations


def _cameras(n: int = 4) -> Cameras:
    rng = np.random.default_rng(0)
    poses = np.repeat(np.eye(4)[None], n, axis=0)
    poses[:, :3, 3] = np.cumsum(rng.normal(0, 0.1, (n, 3)), axis=0)
    K = np.array([[40.0, 0, 15.5], [0, 40.0, 11.5], [0, 0, 1]])
    return Cameras(np.repeat(K[None], n, axis=0), poses, NAMES[:n], SIZE[1], SIZE[0])


def _make_video(tmp: Path) -> bytes:
    frames = (np.random.default_rng(0).random((4, 32, 48, 3)) * 255).astype(np.uint8)
    write_video(tmp / "seed.mp4", frames, fps=10)
    return (tmp / "seed.mp4").read_bytes()


def _make_image(tmp: Path) -> bytes:
    write_image(tmp / "seed.png", (np.random.default_rng(0).random((*SIZE, 3)) * 255).astype(np.uint8))
    return (tmp / "seed.png").read_bytes()


def _make_mask(tmp: Path) -> bytes:
    write_image(tmp / "mask.png", (np.random.default_rng(0).random(SIZE) > 0.5).astype(np.uint8) * 255)
    return (tmp / "mask.png").read_bytes()


def _make_flo(tmp: Path) -> bytes:
    write_flo(tmp / "seed.flo", np.random.default_rng(0).normal(0, 2, (*SIZE, 2)).astype(np.float32))
    return (tmp / "seed.flo").read_bytes()


def _make_flow_npz(tmp: Path) -> bytes:
    path = pair_path(tmp / "flow", 0, 1)
    save_npz(path, compressed=False, flow=np.zeros((*SIZE, 2), np.float16), valid=np.ones(SIZE, bool))
    return path.read_bytes()


def _make_cameras_json(tmp: Path) -> bytes:
    _cameras().save(tmp / "cameras.json")
    return (tmp / "cameras.json").read_bytes()


def _make_tum(tmp: Path) -> bytes:
    write_tum(_cameras(), tmp / "trajectory.txt", times=[0.1 * i for i in range(4)])
    return (tmp / "trajectory.txt").read_bytes()


def _make_colmap_images(tmp: Path) -> bytes:
    write_colmap_text(_cameras(), tmp / "colmap")
    return (tmp / "colmap" / "images.txt").read_bytes()


def _read_flow_npz(path: Path):
    return load_flow(path.parent, 0, 1)


def _read_colmap(path: Path):
    folder = path.parent
    if not (folder / "cameras.txt").is_file():
        write_colmap_text(_cameras(), folder)
        (folder / "images.txt").write_bytes(path.read_bytes())
    return load_colmap(folder, NAMES)


def _read_tum(path: Path):
    return load_tum(path, NAMES, [0.1 * i for i in range(4)], _cameras().K[0], SIZE)


def _read_batch_list(path: Path):
    return expand_inputs([path])


def _make_batch_list(tmp: Path) -> bytes:
    clip = tmp / "clip.mp4"
    if not clip.is_file():
        _make_video(tmp)
        (tmp / "seed.mp4").rename(clip)
    return f"# clips\n{clip}\n{clip}  # twice\n".encode()


def _finite(a) -> bool:
    return isinstance(a, np.ndarray) and a.size > 0 and bool(np.isfinite(a).all())


def _cameras_ok(c) -> bool:
    n = len(c.names)
    return (n > 0 and c.K.shape == (n, 3, 3) and c.world_from_cam.shape == (n, 4, 4) and _finite(c.K)
            and _finite(c.world_from_cam))


def _intrinsics_ok(K, distortion) -> bool:
    """A finite K (and distortion), or neither: an empty string gives no intrinsics."""
    return (K is None and distortion is None) or (_finite(K) and (distortion is None or _finite(distortion)))


READERS = {
    "video": Reader("video", "clip.mp4", _make_video, read_video,
                    lambda v: v.ndim == 4 and v.shape[-1] == 3 and v.dtype == np.uint8 and len(v) > 0),
    "image": Reader("image", "frame.png", _make_image, read_image,
                    lambda v: v.ndim == 3 and v.shape[-1] == 3 and v.dtype == np.uint8),
    "mask": Reader("mask", "mask.png", _make_mask, read_mask, lambda v: v.ndim == 2 and v.dtype == bool),
    "folder_frame": Reader("folder_frame", "frame_0001.png", _make_image, _image_to_rgb8,
                           lambda v: v.ndim == 3 and v.shape[-1] == 3 and v.dtype == np.uint8),
    "flo": Reader("flo", "flow.flo", _make_flo, read_flo, lambda v: v.ndim == 3 and v.shape[-1] == 2),
    "flow_npz": Reader("flow_npz", "0000_0001.npz", _make_flow_npz, _read_flow_npz,
                       lambda v: v is not None and v[0].ndim == 3 and v[0].shape[-1] == 2
                       and v[1].shape == v[0].shape[:2]),
    "cameras_json": Reader("cameras_json", "cameras.json", _make_cameras_json, load_json, _cameras_ok, text=True),
    "tum": Reader("tum", "trajectory.txt", _make_tum, _read_tum, _cameras_ok, text=True),
    "colmap": Reader("colmap", "images.txt", _make_colmap_images, _read_colmap, _cameras_ok, text=True),
    "intrinsics": Reader("intrinsics", None, lambda tmp: b"520.9,521.0,325.1,249.7,0.23,-0.78,0,0",
                         lambda s: (parse_intrinsics(s), parse_distortion(s)), lambda v: _intrinsics_ok(*v), text=True),
    "set": Reader("set", None, lambda tmp: b"alpha=0.5", lambda s: make_config("fast", overrides=[s]),
                  lambda v: v is not None, text=True),
    "batch_list": Reader("batch_list", "clips.txt", _make_batch_list, _read_batch_list,
                         lambda v: isinstance(v, list) and len(v) >= 1, text=True),
}

NUMBER = re.compile(rb"-?\d+(\.\d+)?(e-?\d+)?")
REPLACEMENTS = [b"nan", b"inf", b"-inf", b"-1", b"0", b"1e308", b"-1e308", b"1e-320", b"", b"abc", b"1,2", b"[]",
                b"null", b"\"x\"", b"9" * 40]


@st.composite
def mutated(draw, seed: bytes, text: bool) -> bytes:
    """A damaged copy of ``seed``: one to three mutations."""
    data = bytearray(seed)
    for _ in range(draw(st.integers(1, 3))):
        ops = ["flip", "cut", "insert", "repeat", "replace", "empty"] + (["number", "line", "key"] if text else [])
        op = draw(st.sampled_from(ops))
        n = len(data)
        if op == "empty":
            data = bytearray()
        elif op == "flip" and n:
            for _ in range(draw(st.integers(1, 8))):
                i = draw(st.integers(0, n - 1))
                data[i] ^= 1 << draw(st.integers(0, 7))
        elif op == "cut" and n:
            data = data[:draw(st.integers(0, n - 1))]
        elif op == "insert":
            i = draw(st.integers(0, n))
            data[i:i] = draw(st.binary(min_size=1, max_size=64))
        elif op == "repeat" and n:
            i = draw(st.integers(0, n - 1))
            j = draw(st.integers(i, min(n, i + 256)))
            data[j:j] = data[i:j] * draw(st.integers(1, 4))
        elif op == "replace" and n:
            i = draw(st.integers(0, n - 1))
            chunk = draw(st.binary(min_size=1, max_size=32))
            data[i:i + len(chunk)] = chunk
        elif op == "number":
            spans = [m.span() for m in NUMBER.finditer(bytes(data))]
            if spans:
                a, b = draw(st.sampled_from(spans))
                data[a:b] = draw(st.sampled_from(REPLACEMENTS))
        elif op == "line":
            lines = bytes(data).split(b"\n")
            k = draw(st.integers(0, len(lines) - 1))
            lines[k:k + 1] = [] if draw(st.booleans()) else [lines[k]] * 2
            data = bytearray(b"\n".join(lines))
        elif op == "key":
            keys = [m.span() for m in re.finditer(rb"\"[a-z_]+\"", bytes(data))]
            if keys:
                a, b = draw(st.sampled_from(keys))
                data[a:b] = b"\"" + draw(st.sampled_from([b"K", b"frames", b"width", b"x"])) + b"\""
    return bytes(data)


class Hang(Exception):
    pass


@contextlib.contextmanager
def _deadline(seconds: float):
    def stop(signum, frame):
        raise Hang(f"over {seconds} s")

    previous = signal.signal(signal.SIGALRM, stop)
    signal.alarm(math.ceil(seconds))
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)


def run_case(reader: Reader, data: bytes, folder: Path) -> tuple[str, str]:
    """One case: ("error" | "result" | "crash" | "hang", detail)."""
    if reader.file_name is None:
        target: Path | str = data.decode("utf-8", errors="replace")
        named = str(target)
    else:
        target = folder / reader.file_name
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_bytes(data)
        named = str(target)
    try:
        with _deadline(HANG_SECONDS):
            value = reader.read(target)
    except Hang as exc:
        return "hang", str(exc)
    except OWN_ERRORS as exc:
        message = str(exc)
        if reader.file_name is None or named in message or Path(named).name in message or str(folder) in message:
            return "error", message[:200]
        return "crash", f"{type(exc).__name__} not naming the file: {message[:200]}"
    except Exception as exc:
        where = traceback.format_exc(limit=-2).replace("\n", " ")[-300:]
        return "crash", f"{type(exc).__name__}: {exc}"[:300] + " | " + where
    try:
        ok = reader.check(value)
    except Exception as exc:
        ok = False
        value = exc
    return ("result", "") if ok else ("crash", f"a result that fails the reader's check: {str(value)[:200]}")


def fuzz(reader: Reader, cases: int, folder: Path, seed: int | None = None) -> dict:
    """``cases`` Hypothesis-drawn damaged inputs for ``reader`` (the same ones every time, or those of
    ``seed``); counts per outcome and the first crashes."""
    folder.mkdir(parents=True, exist_ok=True)
    valid = reader.make(folder)
    outcomes: Counter = Counter()
    crashes: list[str] = []

    @settings(max_examples=cases, database=None, deadline=None, derandomize=seed is None,
              suppress_health_check=list(HealthCheck))
    @given(data=mutated(valid, reader.text))
    def one(data: bytes) -> None:
        kind, detail = run_case(reader, data, folder / "case")
        outcomes[kind] += 1
        if kind in ("crash", "hang") and len(crashes) < 5:
            crashes.append(detail)

    (one if seed is None else hypothesis_seed(seed)(one))()
    seeded = run_case(reader, valid, folder / "case")  # the valid input itself must read
    return {"cases": sum(outcomes.values()), "errors": outcomes["error"], "results": outcomes["result"],
            "crashes": outcomes["crash"], "hangs": outcomes["hang"], "valid_input": seeded[0], "first": crashes}


def table(results: dict) -> str:
    rows = ["| reader | cases | errors (exit 2, file named) | results | crashes | hangs |", "|---|---|---|---|---|---|"]
    for name, r in results.items():
        rows.append(f"| {name} | {r['cases']} | {r['errors']} | {r['results']} | {r['crashes']} | {r['hangs']} |")
    return "\n".join(rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cases", type=int, default=10000, help="cases per reader (default 10000)")
    parser.add_argument("--readers", nargs="+", choices=list(READERS), default=list(READERS))
    parser.add_argument("--json", type=Path, help="also write the JSON result here")
    args = parser.parse_args()
    import logging

    logging.basicConfig(level=logging.ERROR)
    results = {}
    with tempfile.TemporaryDirectory(prefix="dynadepth_fuzz_") as tmp:
        for name in args.readers:
            results[name] = fuzz(READERS[name], args.cases, Path(tmp) / name)
            print(f"{name}: {json.dumps({k: v for k, v in results[name].items() if k != 'first'})}", file=sys.stderr,
                  flush=True)
    emit_json({"machine": machine_info("cpu"), "cases_per_reader": args.cases, "readers": results}, args.json)
    print()
    print(table(results))


if __name__ == "__main__":
    main()
