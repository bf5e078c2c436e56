"""The frames stage: decode, pick the clip and stride, undistort, resize (WS/frames/)."""

from __future__ import annotations

from dynadepth.prepare.frames import extract_frames, source_frame_files
from dynadepth.prepare.workspace import content_digest
from dynadepth.stages.base import Run, Stage


def settings(run: Run) -> dict:
    # The input is known by its bytes, not its path or file times: footage copied or moved elsewhere (which
    # gives new times) keeps its workspace, and new, edited or re-rendered frames are noticed.
    files = None if run.source.is_file() else source_frame_files(run.source)  # a folder: its image files
    return {"content": content_digest(run.source, files)} | run.options.selection.settings()


def compute(run: Run) -> None:
    extract_frames(run.source, run.ws.frames_dir, run.options.selection)


STAGE = Stage("frames", settings, after=lambda run: (), compute=compute,
              notes=lambda run: {"input": str(run.source.resolve())})
