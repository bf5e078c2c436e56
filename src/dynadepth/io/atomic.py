"""Atomic writes: a reader never sees a half-written file, an interrupted write leaves no debris.

Every writer in dynadepth goes through :func:`atomic_path`: it writes to a temporary file in the
target's folder and renames it over the target only when the write succeeded.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import tempfile
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

TEMP_MARK = ".tmp"
"""What every temporary file's name carries before the target's suffix: ``.{stem}.{random}.tmp{suffix}``."""
_TEMPORARY = re.compile(r"^\..*\.[A-Za-z0-9_]{8}" + re.escape(TEMP_MARK) + r"(\.[^.]+)?$")


def is_temporary(path: Path) -> bool:
    """Whether ``path`` is named as :func:`atomic_path` names its temporary files (left behind only by a
    process killed while it wrote)."""
    return _TEMPORARY.match(path.name) is not None


def file_mode() -> int:
    """The mode a newly created file gets here: 0666 less the process's umask (read from /proc where it can
    be, so that no thread sees the umask changed)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return 0o666 & ~int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return 0o666 & ~mask


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; on success it replaces ``path`` atomically.

    The temporary name keeps the target's suffix so that writers which pick a format by suffix
    (Pillow, OpenCV, PyAV) behave as they would on the target.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f"{TEMP_MARK}{path.suffix}", dir=path.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        yield tmp
        if tmp.is_file():  # mkstemp's 0600, not the mode the user's umask gives every other file
            os.chmod(tmp, file_mode())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def save_npy(path: str | Path, array: np.ndarray) -> None:
    """Save one array as .npy, atomically."""
    with atomic_path(path) as tmp, open(tmp, "wb") as handle:
        np.save(handle, array)


NPZ_LEVEL = 1
"""zlib level of a compressed .npz. numpy's own (6) took 170 ms for one 224x384 scene-flow field (float32,
1 MB) and level 1 26 ms, for a file 4% larger (460 vs 480 KB); depth maps 19 vs 14 ms, the same size."""


def save_npz(path: str | Path, compressed: bool = True, **arrays: np.ndarray) -> None:
    """Save named arrays as a .npz (zlib level NPZ_LEVEL unless ``compressed=False``), atomically; np.load
    reads it as any .npz."""
    with atomic_path(path) as tmp, open(tmp, "wb") as handle:
        if not compressed:
            np.savez(handle, **arrays)  # type: ignore[arg-type]  # numpy's stub types **kwds as allow_pickle
            return
        with zipfile.ZipFile(handle, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=NPZ_LEVEL) as archive:
            for key, value in arrays.items():
                with archive.open(f"{key}.npy", "w", force_zip64=True) as member:
                    np.lib.format.write_array(member, np.asanyarray(value), allow_pickle=False)


def atomic_write_json(path: str | Path, obj: Any) -> None:
    """Write ``obj`` as indented JSON to ``path`` atomically."""
    atomic_write_bytes(path, (json.dumps(obj, indent=2, sort_keys=False) + "\n").encode())
