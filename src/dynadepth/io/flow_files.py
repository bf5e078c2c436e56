"""The flow files: one per ordered frame pair, ``WS/flow/0003_0007.npz`` (0-based frame indices i, j),
uncompressed, holding ``flow`` (H, W, 2) in pixels, x then y, from frame i to frame j (float16 for
estimated flow, float32 for exact ground truth), and ``valid`` (H, W) bool: False where the forward-backward
check fails, |v_ij(x) + v_ji(x + v_ij(x))| > 1 px, or where x + v_ij(x) leaves the frame. Written by the
flow stage (:mod:`dynadepth.prepare.flow`), read by everything after it.
"""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np

from dynadepth.io.atomic import save_npz
from dynadepth.io.errors import FormatError, MissingInput


def pair_path(folder: Path, i: int, j: int) -> Path:
    return folder / f"{i:04d}_{j:04d}.npz"


def save_flow_npz(path: Path, **arrays: np.ndarray) -> None:
    """One flow file, uncompressed: flow files are written twice (the estimate, then the chain check) and
    read thousands of times (masks, cameras, every training window); zlib saved 37% of their size
    (float16 flow does not compress well) for 20x the time to write and 5x the time to read one."""
    save_npz(path, compressed=False, **arrays)


def require_flow(folder: Path, i: int, j: int) -> tuple[np.ndarray, np.ndarray]:
    """:func:`load_flow` of a pair that the flow stage wrote; its absence is a MissingInput naming the file."""
    pair = load_flow(folder, i, j)
    if pair is None:
        raise MissingInput(f"{pair_path(folder, i, j)}: no such flow file; run again with `force=flow`")
    return pair


def load_flow(folder: Path, i: int, j: int) -> tuple[np.ndarray, np.ndarray] | None:
    """(flow float32, valid) of pair (i, j), or None when that pair was not computed."""
    path = pair_path(folder, i, j)
    if not path.is_file():
        return None
    try:
        with np.load(path) as data:
            flow, valid = data["flow"].astype(np.float32), data["valid"]
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile) as exc:
        raise FormatError(path, f"not a flow file ({type(exc).__name__}: {exc})",
                          "delete it, or run again with `force=flow`") from exc
    if flow.ndim != 3 or flow.shape[-1] != 2 or valid.shape != flow.shape[:2]:
        raise FormatError(path, f"flow of shape {flow.shape} with validity {valid.shape}, not (H, W, 2) and (H, W)",
                          "delete it, or run again with `force=flow`")
    return flow, valid.astype(bool)
