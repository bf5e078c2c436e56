"""The sequences `dynadepth eval` finds: Sintel-layout folders given directly or below a folder, MPI Sintel's
training tree (one view per sequence, its motion masks from one of MASK_FOLDERS)."""

from __future__ import annotations

import logging
import os
import shutil
from pathlib import Path

from dynadepth.io.errors import MissingInput, UsageError

log = logging.getLogger(__name__)


MASK_FOLDERS = ("dynamic_mask", "motion_mask", "motion_masks", "rigidity")


"""Where a sequence's motion masks are looked for (white / non-zero = moving)."""

VIDEO = "video.mp4"
"""A sequence's video (``dynadepth synth`` writes one): what ``frames=video`` runs from."""


def find_sequences(paths: list[Path], out: Path, frames: str = "clean") -> dict[str, Path]:
    """Sintel-layout sequence folders by name.

    Each path is either one sequence (clean/ or final/ holding images, depth/, camdata_left/, ...) or the
    root of an MPI Sintel split (clean/SEQ/, final/SEQ/, depth/SEQ/, camdata_left/SEQ/, flow/SEQ/,
    occlusions/SEQ/ and a mask folder MASKS/SEQ/): a split's sequences are gathered as per-sequence
    views of symbolic links in OUT/data/SEQ/ and nothing is copied.
    """
    found: dict[str, Path] = {}
    for path in paths:
        path = Path(path)
        if not path.is_dir():
            raise MissingInput(f"{path}: no such folder (give Sintel-layout sequence folders or an MPI Sintel "
                                    "split such as MPI-Sintel/training)")
        if frames not in ("clean", "final", "video"):
            raise UsageError(f"`frames={frames}`: use clean, final or video")
        if frames == "video":
            if not (path / VIDEO).is_file():
                raise MissingInput(f"{path / VIDEO}: no such file (`frames=video` runs from each sequence's "
                                   "video, as `dynadepth synth` writes it); use `frames=clean`")
            _add(found, path.name, path)
            continue
        images = path / frames if (path / frames).is_dir() else path / ("final" if frames == "clean" else "clean")
        if images.is_dir() and any(p.suffix.lower() == ".png" for p in images.iterdir()):
            _add(found, path.name, path)
            continue
        if images.is_dir() and any(p.is_dir() for p in images.iterdir()):
            for seq in sorted(p for p in images.iterdir() if p.is_dir()):
                _add(found, seq.name, _sintel_view(path, seq.name, images.name, out / "data" / seq.name))
            continue
        raise UsageError(f"{path}: neither a Sintel-layout sequence (clean/*.png, depth/, camdata_left/) nor an MPI "
                         "Sintel split (clean/SEQ/*.png); see README, 'Evaluation'")
    if not found:
        raise UsageError("no sequences to evaluate")
    return found


def _add(found: dict[str, Path], name: str, folder: Path) -> None:
    if name in found:
        raise UsageError(f"two sequences are named {name!r} ({found[name]} and {folder}); rename one")
    found[name] = folder


def _sintel_view(root: Path, seq: str, images: str, view: Path) -> Path:
    """OUT/data/SEQ/{clean,depth,camdata_left,flow,occlusions,dynamic_mask} -> the split's SEQ folders."""
    view.mkdir(parents=True, exist_ok=True)
    links = {images: root / images / seq}
    for sub in ("depth", "camdata_left", "flow", "occlusions"):
        if (root / sub / seq).is_dir():
            links[sub] = root / sub / seq
    for sub in MASK_FOLDERS:
        if (root / sub / seq).is_dir():
            links["dynamic_mask"] = root / sub / seq
            break
    for name in ("depth", "camdata_left"):
        if name not in links:
            raise MissingInput(f"{root / name / seq}: missing; evaluation needs ground-truth depth and "
                                    "cameras (the MPI Sintel depth training data)")
    for name, target in links.items():
        link = view / name
        if link.is_symlink() or link.exists():
            if link.is_symlink() and Path(os.readlink(link)) == target.resolve():
                continue
            link.unlink() if link.is_symlink() else shutil.rmtree(link)
        link.symlink_to(target.resolve(), target_is_directory=True)
    return view
