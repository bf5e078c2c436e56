"""The workspace folder and its stage bookkeeping.

Every stage of ``dynadepth run`` writes into one workspace folder. ``WS/stages.json`` records, per stage,
a fingerprint of everything its result depends on (its settings and the fingerprints of the stages it
reads), whether it finished and how long it took. A stage whose recorded fingerprint matches and which
finished is skipped; one that was interrupted keeps the items it already wrote (every file is written
atomically) and continues; one whose fingerprint changed starts over. ``--force STAGE`` recomputes that
stage and every stage after it.
"""

from __future__ import annotations

import errno
import fcntl
import hashlib
import json
import logging
import os
import shutil
import socket
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import overload

from dynadepth.io.atomic import atomic_write_json, file_mode, is_temporary
from dynadepth.io.errors import DynadepthError, UsageError

log = logging.getLogger(__name__)

STAGES = ("frames", "flow", "prior", "masks", "cameras", "scale", "optimize")
"""The stages in the order they run (the ``sfm`` prior runs after cameras, see pipeline); ``--until`` and
``--force`` take these names."""

OUTPUTS = {"frames": ["frames"], "flow": ["flow"], "masks": ["masks"], "cameras": ["sfm"],
           "prior": ["prior"], "scale": ["scale.json", "cameras.json", "prior_aligned"],
           "optimize": ["checkpoints", "depth", "scene_flow", "disparity", "preview", "loss_curves.json",
                        "metrics.json", "runtime.json"]}
"""What each stage writes, relative to the workspace (removed when the stage starts over): each file has one
writer."""

CAMERAS_FILE = "cameras.json"
"""WS/cameras.json: the scale stage's cameras, in the prior's units (what training and the outputs use)."""
RAW_CAMERAS_FILE = "sfm/cameras_raw.json"
"""WS/sfm/cameras_raw.json: the cameras stage's, in the units they came in (SfM's arbitrary scale)."""
SCALED_FROM = "scaled_from"
"""The key of cameras.json that holds the digest of the cameras_raw.json it was scaled from."""


def cameras_path(root: Path) -> Path:
    """A workspace's newest cameras: WS/cameras.json when it was scaled from the current
    WS/sfm/cameras_raw.json (or records no origin), else WS/sfm/cameras_raw.json (a run stopped after the
    cameras stage: not yet in the prior's units), else WS/cameras.json (which may not exist)."""
    scaled, raw = root / CAMERAS_FILE, root / RAW_CAMERAS_FILE
    if scaled.is_file() and raw.is_file():
        try:
            origin = json.loads(scaled.read_text()).get(SCALED_FROM)
        except (OSError, ValueError, AttributeError):
            origin = None
        return scaled if origin in (None, file_digest(raw)) else raw
    return raw if raw.is_file() else scaled


UNVERIFIED_SUFFIXES = (".log",)
"""Outputs left out of the digests: logs that later runs append to."""


PREPROCESSING = (*(path for stage in STAGES[:-1] for path in OUTPUTS[stage]), "stages.json")
"""What every stage before optimize writes, and the stage record: what a second workspace can share."""


class DiskFull(DynadepthError, OSError):
    """The workspace's disk filled while a stage wrote."""

    def __str__(self) -> str:
        return str(self.strerror)


BYTES_PER_PIXEL = {"frames": 3.0, "flow": 5.5, "prior": 4.5, "prior_aligned": 4.0, "masks": 0.3, "depth": 4.0,
                   "scene_flow": 12.0, "disparity": 2.0, "preview": 1.5}
"""Bytes each stage's files take per pixel of a frame (flow: of a frame pair), rounded up from a 16-frame room
at 128x224 (flow 5.1, scene flow 10.9, the prior 4.1, depth 3.4, PNG frames 1.7: real footage compresses worse)."""
SFM_BYTES_PER_PIXEL, SFM_BYTES_PER_FRAME_MAX = 14.0, 2.5e6  # SIFT features and matches: 13.5 B/px there, capped
CHECKPOINT_BYTES = 4e6  # the scene-flow MLP and its optimiser's moments, and the depth model's (more when fine-tuned)
FULL_MARGIN = 4 << 20
"""Free bytes below which a failed write is put down to a full disk (whatever error the writer raised)."""


def _under(rel: str, paths: list[str]) -> bool:
    return any(rel == p or rel.startswith(p + "/") for p in paths)


def expected_bytes(frames: int, height: int, width: int, pairs: int) -> int:
    """About how many bytes a workspace of ``frames`` frames of ``height`` x ``width`` with ``pairs`` flow pairs
    (both directions) takes when every stage has finished (BYTES_PER_PIXEL)."""
    pixels = height * width
    per_frame = sum(v for k, v in BYTES_PER_PIXEL.items() if k != "flow") * pixels
    sfm = min(SFM_BYTES_PER_PIXEL * pixels, SFM_BYTES_PER_FRAME_MAX)
    return int(frames * (per_frame + sfm) + pairs * BYTES_PER_PIXEL["flow"] * pixels + CHECKPOINT_BYTES)


def folder_bytes(root: Path) -> int:
    """Bytes of the files under ``root``."""
    return sum(p.stat().st_size for p in root.rglob("*") if p.is_file())


def megabytes(n: float) -> str:
    """A size for a message.

    >>> megabytes(4e5), megabytes(1.2e7), megabytes(3.1e9), megabytes(2.5e10)
    ('0.4 MB', '12 MB', '3100 MB', '25.0 GB')
    """
    return f"{n / 1e6:.1f} MB" if n < 1e7 else f"{n / 1e6:.0f} MB" if n < 1e10 else f"{n / 1e9:.1f} GB"


def _disk_full(exc: BaseException, root: Path) -> bool:
    """Whether ``exc`` (or what caused it) is a full disk: ENOSPC / EDQUOT, or the disk has next to no room left
    (torch, OpenCV and COLMAP report a failed write in their own words)."""
    seen: BaseException | None = exc
    while seen is not None:
        if isinstance(seen, OSError) and seen.errno in (errno.ENOSPC, errno.EDQUOT):
            return True
        seen = seen.__cause__ or seen.__context__
    try:
        return shutil.disk_usage(root).free < FULL_MARGIN
    except OSError:
        return False


class WorkspaceBusy(DynadepthError, RuntimeError):
    """Another process is running in this workspace."""


LOCK_NAME = ".lock"


@contextmanager
def locked(root: Path) -> Iterator[None]:
    """Hold WS/.lock (an exclusive ``fcntl`` lock) while the block runs: a second run on the workspace stops
    with WorkspaceBusy naming the process that holds it. The kernel releases the lock when its process ends,
    however it ends, so the file a killed run leaves behind is stale and simply taken over."""
    root.mkdir(parents=True, exist_ok=True)
    path = root / LOCK_NAME
    fd = os.open(path, os.O_RDWR | os.O_CREAT, file_mode())
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            if exc.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise
            holder = _lock_holder(path)
            raise WorkspaceBusy(
                f"{root}: another dynadepth run is working in this workspace ({holder}); wait for it to finish, "
                f"stop it, or give this run another output folder (-o)") from None
        stale = _lock_holder(path, default="")
        if stale:
            log.info("workspace: the lock left by %s (no longer running) is taken over", stale)
        os.ftruncate(fd, 0)
        os.write(fd, json.dumps({"pid": os.getpid(), "host": socket.gethostname(), "since": time.time(),
                                 "command": " ".join(sys.argv[:3])}).encode())
        try:
            yield
        finally:
            os.ftruncate(fd, 0)
    finally:
        os.close(fd)  # closing the descriptor releases the lock


def _lock_holder(path: Path, default: str = "a process that wrote no details") -> str:
    """Who a lock file says holds it: process, host, since when, its command."""
    try:
        info = json.loads(path.read_text() or "null")
    except (OSError, json.JSONDecodeError):
        info = None
    if not isinstance(info, dict) or "pid" not in info:
        return default
    since = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(float(info.get("since", 0))))
    return f"process {info['pid']} on {info.get('host', '?')}, since {since}: {info.get('command', '?')}"


def remove_temporary_files(root: Path) -> int:
    """Delete the temporary files (:func:`dynadepth.io.atomic.is_temporary`) a killed process left in the
    workspace ``root``; returns how many. Call it only while holding :func:`locked`: a live writer's
    temporary file must not be taken away from it."""
    count = 0
    for dirpath, _, filenames in os.walk(root):
        for name in filenames:
            if name.startswith(".") and is_temporary(Path(name)):
                Path(dirpath, name).unlink(missing_ok=True)
                count += 1
    if count:
        log.info("workspace: %d unfinished temporary file(s) of an interrupted run removed", count)
    return count


def share_preprocessing(source: Path, target: Path) -> None:
    """Start workspace ``target`` from hard links to ``source``'s pre-processing (copies where links are
    impossible). Stages write atomically, so neither workspace changes the other's files afterwards."""
    for name in PREPROCESSING:
        src = source / name
        if not src.exists():
            continue
        dst = target / name
        if src.is_dir():
            shutil.copytree(src, dst, copy_function=_link_or_copy, dirs_exist_ok=True)
        else:
            dst.parent.mkdir(parents=True, exist_ok=True)
            _link_or_copy(src, dst)


def _link_or_copy(src, dst) -> None:
    try:
        if os.path.exists(dst):
            os.unlink(dst)
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def file_digest(path: Path) -> str:
    """A short hash of a file's bytes (BLAKE2b: 0.7 s per 500 MB on 2 cores)."""
    digest = hashlib.blake2b()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()[:16]


def content_digest(path: Path, files: list[Path] | None = None) -> str:
    """A short hash of a file's bytes, or of a folder's files (``files``, default all but hidden ones):
    their names relative to it and their bytes."""
    path = Path(path)
    if path.is_file():
        return file_digest(path)
    if files is None:
        files = sorted(p for p in path.rglob("*") if p.is_file() and not p.name.startswith("."))
    return fingerprint([(str(p.relative_to(path)), file_digest(p)) for p in files])


def fingerprint(obj: object) -> str:
    """A short stable hash of a JSON-able description."""
    text = json.dumps(obj, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


class _Named:
    """A named path of the workspace, WS/``rel`` (read-only)."""

    def __init__(self, rel: str) -> None:
        self.rel = rel
        self.__doc__ = f"WS/{rel}."

    @overload
    def __get__(self, ws: None, owner: type | None = None) -> _Named: ...

    @overload
    def __get__(self, ws: WorkspaceLayout, owner: type | None = None) -> Path: ...

    def __get__(self, ws: WorkspaceLayout | None, owner: type | None = None) -> Path | _Named:
        return self if ws is None else ws.root / self.rel


class WorkspaceLayout:
    """The named paths of a workspace folder, WS/..., without touching it: what the stages write (OUTPUTS
    lists each stage's) and what readers of a finished workspace (export, viz, the report, eval) open."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)

    frames_dir = _Named("frames")
    frames_file = _Named("frames/frames.json")
    flow_dir = _Named("flow")
    sfm_dir = _Named("sfm")
    masks_dir = _Named("masks")
    prior_dir = _Named("prior")
    aligned_prior_dir = _Named("prior_aligned")
    depth_dir = _Named("depth")
    disparity_dir = _Named("disparity")
    preview_dir = _Named("preview")
    scene_flow_dir = _Named("scene_flow")
    checkpoints_dir = _Named("checkpoints")
    scale_file = _Named("scale.json")
    metrics_file = _Named("metrics.json")
    runtime_file = _Named("runtime.json")
    loss_curves_file = _Named("loss_curves.json")
    stages_file = _Named("stages.json")
    scaled_cameras_file = _Named(CAMERAS_FILE)
    raw_cameras_file = _Named(RAW_CAMERAS_FILE)

    @property
    def cameras_file(self) -> Path:
        """The newest cameras (:func:`cameras_path`)."""
        return cameras_path(self.root)


class Workspace(WorkspaceLayout):
    """Paths of one workspace and the record of its stages."""

    def __init__(self, root: str | Path, force: str | None = None) -> None:
        super().__init__(root)
        self.root.mkdir(parents=True, exist_ok=True)
        if force is not None and force not in STAGES:
            raise UsageError(f"`force={force}`: unknown stage; stages: {', '.join(STAGES)}")
        self.force_from = STAGES.index(force) if force else len(STAGES)
        self.record_path = self.stages_file
        self.record: dict[str, dict] = {}
        if self.record_path.is_file():
            try:
                self.record = json.loads(self.record_path.read_text())
            except json.JSONDecodeError:
                log.warning("%s is unreadable; every stage will be recomputed", self.record_path)
        self.expected_bytes: int | None = None  # what the whole workspace takes, once the frames are known
        self.fingerprints: dict[str, str] = {}
        self.computed: set[str] = set()  # stages (re)computed by this process: what reads them must follow
        if force is not None:  # the forced stage and every later one start over now
            for name in STAGES[self.force_from:]:
                if name in self.record:
                    self.clear(name)
            self._save()

    def path(self, *parts: str) -> Path:
        return self.root.joinpath(*parts)

    def is_done(self, stage: str, key: str) -> bool:
        entry = self.record.get(stage, {})
        return entry.get("fingerprint") == key and entry.get("finished", False)

    @contextmanager
    def stage(self, name: str, settings: dict, after: tuple[str, ...] = (),
              notes: dict | None = None) -> Iterator[bool]:
        """Run a stage: yields True when it must (re)compute, False when it is up to date.

        ``settings`` are this stage's own parameters; ``after`` names the stages whose results it reads;
        ``notes`` are recorded beside the settings but not fingerprinted (where an input was found).
        """
        key = fingerprint({"stage": name, "settings": settings, "after": [self.fingerprints[a] for a in after]})
        self.fingerprints[name] = key
        entry = self.record.get(name, {})
        # A stage it reads was recomputed with the same settings (--force, or that stage had been
        # interrupted): the fingerprint cannot tell, but this stage's outputs were made from the old results.
        recomputed = [a for a in after if a in self.computed]
        done = self.is_done(name, key) and not recomputed
        damaged = self.changed_outputs(name) if done else []
        if done and not damaged:
            log.info("stage %s: up to date, skipped", name)
            yield False
            return
        if entry.get("fingerprint") != key or recomputed or damaged:
            if damaged:
                log.warning("stage %s: %d of its files changed or went missing since it finished (%s); computing it "
                            "again", name, len(damaged), ", ".join(damaged[:3]) + (", ..." if len(damaged) > 3 else ""))
            elif recomputed and entry:
                log.info("stage %s: %s recomputed, starting over", name, ", ".join(recomputed))
            elif entry:
                log.info("stage %s: settings or inputs changed, starting over", name)
            self.clear(name)
        else:
            log.info("stage %s: continuing an interrupted run", name)
        self.record[name] = {"fingerprint": key, "finished": False, "settings": settings} | (
            {"notes": notes} if notes else {})
        self._save()
        start = time.perf_counter()
        try:
            yield True
        except Exception as exc:
            if _disk_full(exc, self.root):
                raise DiskFull(errno.ENOSPC, self._full_message(name, exc)) from exc
            raise
        self.computed.add(name)
        outputs = self.output_digests(name)
        self.record[name] |= {"finished": True, "seconds": round(time.perf_counter() - start, 2), "outputs": outputs}
        self._save()
        log.info("stage %s: done in %.1f s", name, self.record[name]["seconds"])

    def _full_message(self, name: str, exc: BaseException) -> str:
        free = shutil.disk_usage(self.root).free
        have = folder_bytes(self.root)
        need = ""
        if self.expected_bytes:
            more = max(self.expected_bytes - have, 0) + FULL_MARGIN
            need = (f"; a run of this clip takes about {megabytes(self.expected_bytes)} in all and the workspace "
                    f"holds {megabytes(have)}: free at least {megabytes(more)}")
        return (f"{self.root}: the disk is full ({megabytes(free)} free) while the {name} stage wrote ({exc}){need}. "
                f"Free space there, or move the workspace to a larger disk, and run the same command again: what "
                f"is finished is kept")

    def check_space(self) -> None:
        """Warn when the disk has less room than the rest of the run is expected to take."""
        if not self.expected_bytes:
            return
        free, have = shutil.disk_usage(self.root).free, folder_bytes(self.root)
        if free < self.expected_bytes - have:
            log.warning("workspace: %s has %s free; the rest of this run is expected to take about %s", self.root,
                        megabytes(free), megabytes(self.expected_bytes - have))

    def output_digests(self, name: str) -> dict[str, str]:
        """Each file stage ``name`` wrote (its OUTPUTS) with its digest."""
        files = []
        for rel in OUTPUTS[name]:
            target = self.root / rel
            if target.is_file():
                files.append(target)
            elif target.is_dir():
                files += sorted(p for p in target.rglob("*") if p.is_file() and not p.name.startswith("."))
        return {str(p.relative_to(self.root)): file_digest(p) for p in files
                if not p.name.endswith(UNVERIFIED_SUFFIXES)}

    def changed_outputs(self, name: str) -> list[str]:
        """The files a finished stage recorded whose bytes differ now or that are gone (empty for a record of
        an earlier version, which kept no digests)."""
        recorded = self.record.get(name, {}).get("outputs") or {}
        changed = []
        for rel, digest in recorded.items():
            if not _under(rel, OUTPUTS[name]):  # a record of an earlier version, when this stage wrote it too
                continue
            path = self.root / rel
            if not path.is_file() or file_digest(path) != digest:
                changed.append(rel)
        return changed

    def clear(self, name: str) -> None:
        """Remove what stage ``name`` wrote."""
        for rel in OUTPUTS[name]:
            target = self.root / rel
            if target.is_dir():
                shutil.rmtree(target)
            elif target.exists():
                target.unlink()
        self.record.pop(name, None)

    def seconds(self) -> dict[str, float]:
        """Seconds each finished stage took when it last ran."""
        return {k: v["seconds"] for k, v in self.record.items() if v.get("finished") and "seconds" in v}

    def _save(self) -> None:
        atomic_write_json(self.record_path, self.record)
