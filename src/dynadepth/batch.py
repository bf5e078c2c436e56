"""`dynadepth batch INPUT... -o OUT [-- RUN OPTIONS]`: every video's whole pipeline as a Ray task.

Inputs are video files, image folders, Sintel-layout folders, folders of video files (each one a clip),
or text files listing any of these (one a line, relative to the list's folder; ``#`` starts a comment).
Each clip gets its own workspace, OUT/<name>/, and runs exactly as ``dynadepth run INPUT -o OUT/<name>
RUN OPTIONS`` would (resumable: a rerun of the batch skips what is done and continues what is not). A
clip that fails is reported with its error and the others go on; OUT/batch.json and OUT/batch.md hold
the summary (clip, frames, registered, seconds, status).
"""

from __future__ import annotations

import argparse
import json
import logging
from collections.abc import Callable, Sequence
from pathlib import Path

from dynadepth.engine import Task, run_tasks, start, stop
from dynadepth.io.atomic import atomic_write_bytes, atomic_write_json
from dynadepth.io.errors import FormatError, MissingInput, UsageError
from dynadepth.prepare.frames import IMAGE_SUFFIXES, sintel_frames_dir
from dynadepth.prepare.workspace import WorkspaceLayout

log = logging.getLogger(__name__)

VIDEO_SUFFIXES = (".mp4", ".mov", ".m4v", ".avi", ".mkv", ".webm", ".mpg", ".mpeg", ".mts", ".ts")


def expand_inputs(inputs: Sequence[str | Path]) -> list[Path]:
    """The clips the inputs name, in order, each once; a missing input is an error naming it."""
    clips: list[Path] = []
    missing: list[str] = []

    def add(path: Path, listed_in: Path | None = None) -> None:
        if not path.exists():
            missing.append(f"{path}" + (f" (listed in {listed_in})" if listed_in else ""))
        elif path.is_file() and path.suffix.lower() == ".txt":
            try:
                text = path.read_text()
            except UnicodeDecodeError as exc:
                raise FormatError(path, f"not a text list of clips ({exc})", "one video or folder a line") from exc
            for line in text.splitlines():
                line = line.split("#", 1)[0].strip()
                if line:
                    entry = Path(line).expanduser()
                    add(entry if entry.is_absolute() else path.parent / entry, path)
        elif path.is_dir() and not _is_clip_folder(path):
            videos = sorted(p for p in path.iterdir() if p.suffix.lower() in VIDEO_SUFFIXES)
            if not videos:
                missing.append(f"{path} (a folder with no video files, images or Sintel layout"
                               + (f"; listed in {listed_in})" if listed_in else ")"))
            for video in videos:
                add(video)
        elif path.resolve() not in {c.resolve() for c in clips}:
            clips.append(path)

    for item in inputs:
        add(Path(item).expanduser())
    if missing:
        raise MissingInput("batch: no such input: " + "; ".join(missing))
    if not clips:
        raise UsageError(f"batch: {', '.join(str(i) for i in inputs)}: no clip in them (video files, image folders, "
                         "Sintel-layout folders, or text files listing them)")
    return clips


def _is_clip_folder(path: Path) -> bool:
    """A Sintel-layout folder or a folder of images is one clip; any other folder holds clips."""
    return sintel_frames_dir(path) is not None or any(p.suffix.lower() in IMAGE_SUFFIXES for p in path.iterdir())


def workspace_names(clips: list[Path]) -> list[str]:
    """A workspace name per clip: its stem, with its parent folder's name before it where stems repeat."""
    stems = [c.stem if c.suffix.lower() in VIDEO_SUFFIXES else c.name for c in clips]
    names = []
    for clip, stem in zip(clips, stems, strict=True):
        name = stem if stems.count(stem) == 1 else f"{clip.resolve().parent.name}_{stem}"
        while name in names:
            name += "_"
        names.append(name)
    return names


def summarize(ws: Path) -> dict:
    """Frames, registered cameras and stage seconds of a workspace (what it has so far)."""
    out: dict = {}
    layout = WorkspaceLayout(ws)
    frames = layout.frames_file
    if frames.is_file():
        out["frames"] = len(json.loads(frames.read_text())["frames"])
    cameras = layout.cameras_file
    if cameras.is_file():
        out["registered"] = sum(bool(f.get("registered", True)) for f in json.loads(cameras.read_text())["frames"])
    stages = layout.stages_file
    if stages.is_file():
        out["stage_seconds"] = {k: v.get("seconds") for k, v in json.loads(stages.read_text()).items()
                                if v.get("seconds") is not None}
    return out


def batch(inputs: list[str], out: Path, run_args: list[str], run_clip: Callable[[str, str, list[str]], dict],
          address: str | None = None, cpus: float = 1.0, gpus: float = 0.0, retries: int = 2) -> list[dict]:
    """Run every clip (module doc); returns the summary rows, also written to OUT/batch.json and batch.md.

    ``run_clip(clip, workspace, run_args)`` runs one clip's pipeline in a Ray worker (a module-level
    function, so that Ray can import it there: the CLI gives :func:`dynadepth.cli.run_clip`) and returns
    its summary; ``run_args`` were checked by the caller. ``-o`` is batch's own."""
    if any(a in ("-o", "--output") for a in run_args):
        raise UsageError("batch: give the output folder with batch's own -o; each clip gets OUT/<name>/")
    clips = expand_inputs(inputs)
    names = workspace_names(clips)
    out.mkdir(parents=True, exist_ok=True)
    rows: dict[str, dict] = {}
    tasks = [Task(name, run_clip, (str(clip), str(out / name), list(run_args)), cpus=cpus, gpus=gpus,
                  retries=retries, info={"clip": str(clip)}) for clip, name in zip(clips, names, strict=True)]

    def record(task: Task, result: dict) -> None:
        row = {"clip": task.info["clip"], "workspace": str(out / task.key)} | summarize(out / task.key) | result
        row.pop("traceback", None)
        rows[task.key] = row
        if result.get("status") == "failed":
            log.error("batch: %s failed: %s", task.key, result.get("error"))
            log.debug("%s", result.get("traceback", ""))
        write_summary(out, [rows[t.key] for t in tasks if t.key in rows])

    started = start(address, None)
    try:
        run_tasks(tasks, record, what=f"batch of {len(tasks)} clips", unit="clips")
    finally:
        if started:
            stop()
    return [rows[t.key] for t in tasks if t.key in rows]


def write_summary(out: Path, rows: list[dict]) -> None:
    atomic_write_json(out / "batch.json", rows)
    lines = ["| clip | frames | registered | seconds | status |", "|---|---|---|---|---|"]
    for r in rows:
        status = r.get("status", "?") + (f": {r['error']}" if r.get("error") else "")
        lines.append(f"| {Path(r['clip']).name} | {r.get('frames', '-')} | {r.get('registered', '-')} | "
                     f"{r.get('seconds', 0):.0f} | {status.replace('|', '/')} |")
    atomic_write_bytes(out / "batch.md", ("\n".join(lines) + "\n").encode())


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("inputs", nargs="+", help="video files, image or Sintel folders, folders of videos, or .txt "
                        "files listing them")
    parser.add_argument("-o", "--output", type=Path, required=True, help="one workspace per clip: OUT/<name>/")
    parser.add_argument("--address", help="a running Ray cluster: auto, or HOST:PORT of `ray start --head` (default: "
                        "Ray embedded on this machine, with its cores)")
    parser.add_argument("--cpus-per-video", type=float, default=1.0, help="CPUs each clip's task asks for (and its "
                        "torch / OpenCV / COLMAP threads; default 1: on a CPU, clips side by side finish sooner)")
    parser.add_argument("--gpus-per-video", type=float, default=0.0, help="GPUs each clip's task asks for (e.g. 1, or "
                        "0.5 to share one between two; default 0)")
    parser.add_argument("--retries", type=int, default=2, help="restarts of a clip whose worker died (default 2); "
                        "a restart continues from the clip's checkpoints")
