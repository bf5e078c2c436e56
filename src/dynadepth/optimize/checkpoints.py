"""Checkpoint files: written atomically with their digest in a ``.sum`` file beside them, read back only when
the bytes are those written (:class:`DamagedCheckpoint` otherwise), through torch's ``weights_only`` loader."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import torch

from dynadepth.io.atomic import atomic_path, atomic_write_json
from dynadepth.io.errors import DynadepthError
from dynadepth.prepare.workspace import file_digest

log = logging.getLogger(__name__)


class DamagedCheckpoint(DynadepthError, ValueError):
    """A checkpoint whose bytes are not those written (or that torch cannot read back)."""


def _digest_path(path: Path) -> Path:
    return path.with_name(path.name + ".sum")


def write_checkpoint(path: Path, state: dict) -> None:
    """``state`` saved to ``path`` atomically, and the BLAKE2b digest of its bytes to ``path``.sum. The digest
    file lists the new digest beside the old one while the checkpoint is replaced, so that a stop at any
    moment leaves a checkpoint whose digest it lists."""
    path.parent.mkdir(parents=True, exist_ok=True)
    digests = _digest_path(path)
    with atomic_path(path) as tmp:
        torch.save(state, tmp)
        new = file_digest(tmp)
        # the file there now is one of those listed (hashed only when none is: one of an earlier version)
        old = (_listed_digests(digests) or [file_digest(path)]) if path.is_file() else []
        atomic_write_json(digests, {"blake2b": [*old, new]})
    atomic_write_json(digests, {"blake2b": [new]})


def _listed_digests(digests: Path) -> list[str]:
    try:
        return list(json.loads(digests.read_text())["blake2b"])
    except (OSError, ValueError, KeyError, TypeError):
        return []


def read_checkpoint(path: Path) -> dict:
    """A checkpoint written by :func:`write_checkpoint`, read with ``weights_only=True`` (no code in it runs).
    Raises DamagedCheckpoint when its digest is not one ``path``.sum lists or torch cannot read it (a checkpoint
    without a digest file, as earlier versions wrote them, is read without the first check)."""
    digests = _digest_path(path)
    if digests.is_file() and file_digest(path) not in _listed_digests(digests):
        raise DamagedCheckpoint(f"{path}: its bytes are not those written (digest not in {digests.name})")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise DamagedCheckpoint(f"{path}: unreadable ({type(exc).__name__}: {exc})") from exc
