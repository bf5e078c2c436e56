"""One COLMAP incremental mapping in a process of its own, started by :mod:`dynadepth.prepare.sfm`.

A mapping in a process can be stopped at once: COLMAP looks at its cancellation token only between the
mapper's steps, and a mapping from a poor initial pair spends tens of seconds in bundle adjustments
that fail (the 60-frame synthetic room: stopped at 26 s, it ran to 51 s). The task is a pickle of
``{"database", "images", "output", "options", "parent"}``; COLMAP writes the models it keeps to
output/0, output/1, ... and its log to this process's stderr; an exception's message goes to
output/error.txt (exit status 1), and how many frames it has registered so far to output/registered.txt.
The process ends when its parent does.

    python -m dynadepth.prepare.colmap_mapping TASK.pkl
"""

from __future__ import annotations

import os
import pickle
import signal
import sys
import threading
import time
from pathlib import Path

PROGRESS_FILE = "registered.txt"
"""In a mapping's output folder: how many frames it has registered so far (rewritten as it grows)."""


def _end_with(parent: int) -> None:
    while os.getppid() == parent:
        time.sleep(0.5)
    os._exit(1)


def main(argv: list[str] | None = None) -> int:
    task = pickle.loads(Path((argv if argv is not None else sys.argv[1:])[0]).read_bytes())
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the parent, which ends this process
    threading.Thread(target=_end_with, args=(task["parent"],), daemon=True).start()
    try:
        import pycolmap

        registered = [0]
        progress = Path(task["output"]) / PROGRESS_FILE

        def count(images: int) -> None:  # how far this mapping got, for the parent's progress lines
            registered[0] += images
            temporary = progress.with_suffix(".tmp")
            temporary.write_text(str(registered[0]))
            os.replace(temporary, progress)

        pycolmap.incremental_mapping(task["database"], task["images"], task["output"], task["options"],
                                     initial_image_pair_callback=lambda: count(2),
                                     next_image_callback=lambda: count(1))
    except Exception as exc:  # a forced initial pair COLMAP cannot start from, among others
        (Path(task["output"]) / "error.txt").write_text(f"{type(exc).__name__}: {exc}\n")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
