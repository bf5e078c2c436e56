"""The evaluation suites, in Sintel layout, one folder per sequence.

``analytic`` (ray-cast, the fast one): six sequences that differ in what makes depth hard.

========  ==============================================================================
room      forward dolly; objects approaching, crossing, moving with the camera, receding
cube      the paper's Sec. 5.1 cube: approaching at constant velocity, camera swaying
walker    a large foreground (a person-sized box close to the camera), camera strafing
traffic   small fast objects in both directions, weak camera motion
orbit     strong camera motion (a 2.5 m arc, turning), slow objects
follow    objects along the camera's direction: one just ahead moving the same way, one head-on
========  ==============================================================================

``photoreal`` (physically rendered, like MPI Sintel's clean pass): the eight scenes of
:mod:`dynadepth.synthetic.photoreal`, 48 frames at 256x448, readable by a depth network trained on photos.

Each sequence is rendered from its own seed derived from the suite's seed, so ``--seed`` gives a fresh
suite nobody tuned on. A sequence whose meta.json is written is finished and is not rendered again.
"""

from __future__ import annotations

import logging
import multiprocessing
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from dynadepth.io.atomic import atomic_write_json
from dynadepth.io.errors import UsageError
from dynadepth.synthetic.catalog import make_scene
from dynadepth.synthetic.clip import render_clip, write_sintel_folder
from dynadepth.synthetic.photoreal import PHOTOREAL

log = logging.getLogger(__name__)

SUITE = ("room", "cube", "walker", "traffic", "orbit", "follow")
SUITE_FRAMES = 32
SUITE_SIZE = (112, 192)

SUITES = {"analytic": (SUITE, SUITE_FRAMES, SUITE_SIZE), "photoreal": (tuple(PHOTOREAL), 48, (256, 448))}
"""kind -> (sequences, frames, HxW) by default."""


def _child_logging(level: int) -> None:
    """A spawned worker logs its progress as the parent does."""
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")


def _write_one(name: str, folder: Path, frames: int, size: tuple[int, int], seed: int) -> Path:
    clip = render_clip(make_scene(name, frames=frames, height=size[0], width=size[1], seed=seed))
    write_sintel_folder(clip, folder, previews=True)
    return folder


def write_suite(out: Path, seed: int = 0, frames: int | None = None, size: tuple[int, int] | None = None,
                scenes: tuple[str, ...] | None = None, kind: str = "analytic", jobs: int = 1) -> list[Path]:
    """Render every scene of the ``kind`` suite into OUT/NAME/ (skipping finished ones), ``jobs`` sequences at
    a time, each in a process of its own; returns the folders in the suite's order."""
    if kind not in SUITES:
        raise UsageError(f"unknown suite {kind!r}; use {' or '.join(SUITES)}")
    default_scenes, default_frames, default_size = SUITES[kind]
    scenes, frames, size = scenes or default_scenes, frames or default_frames, size or default_size
    unknown = [s for s in scenes if s not in default_scenes]
    if unknown:
        raise UsageError(f"{', '.join(unknown)} not in the {kind} suite ({', '.join(default_scenes)})")
    out = Path(out)
    folders = [out / name for name in scenes]
    # a sequence's seed is its place in the suite's own list, so a subset renders the same sequences
    todo = [(name, out / name, frames, size, seed * 1000 + default_scenes.index(name)) for name in scenes
            if not (out / name / "meta.json").is_file()]
    for name in scenes:
        if (out / name / "meta.json").is_file():
            log.info("suite: %s already written", out / name)
    if jobs > 1 and len(todo) > 1:
        context = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(max_workers=jobs, mp_context=context, initializer=_child_logging,
                                 initargs=(logging.getLogger().getEffectiveLevel(),)) as pool:
            for future in [pool.submit(_write_one, *task) for task in todo]:
                log.info("suite: wrote %s", future.result())
    else:
        for task in todo:
            _write_one(*task)
    atomic_write_json(out / "suite.json", {"kind": kind, "seed": seed, "frames": frames, "size": list(size),
                                           "sequences": list(scenes)})
    return folders
