"""COLMAP's plumbing that every SfM module shares: its own log file, and the error (with what to try)
when it cannot reconstruct enough of the clip."""

from __future__ import annotations

import contextlib
import os
import sys
from pathlib import Path

from dynadepth.io.errors import DynadepthError

SFM_HELP = ("what to try: if the camera mostly turns or stands still, `camera_motion=rotating` (no SfM: "
            "rotations and focal length from the flow's homographies), give the intrinsics with "
            "`intrinsics=fx,fy,cx,cy`, give moving-object masks "
            "with `masks=DIR` if large parts of the frame move, use `stride=2` for more baseline between "
            "frames, or bring your own poses with `cameras=FILE` (COLMAP model, TUM trajectory or cameras.json)")


@contextlib.contextmanager
def colmap_log(path: Path):
    """Send COLMAP's own (C++) log lines to ``path`` instead of the terminal while the block runs."""
    path.parent.mkdir(parents=True, exist_ok=True)
    sys.stderr.flush()
    saved = os.dup(2)
    with open(path, "a") as handle:
        os.dup2(handle.fileno(), 2)
        try:
            yield
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)


class SfMError(DynadepthError, RuntimeError):
    """COLMAP could not reconstruct enough of the clip."""
