"""The evaluation suite: six synthetic sequences in Sintel layout that differ in what makes depth hard.

========  ==============================================================================
room      forward dolly; objects approaching, crossing, moving with the camera, receding
cube      the paper's Sec. 5.1 cube: approaching at constant velocity, camera swaying
walker    a large foreground (a person-sized box close to the camera), camera strafing
traffic   small fast objects in both directions, weak camera motion
orbit     strong camera motion (a 2.5 m arc, turning), slow objects
follow    objects along the camera's direction: one just ahead moving the same way, one head-on
========  ==============================================================================

Each sequence is rendered from its own seed derived from the suite's seed, so ``--seed`` gives a fresh
suite nobody tuned on.
"""

from __future__ import annotations

import logging
from pathlib import Path

from dynadepth.io.atomic import atomic_write_json
from dynadepth.synthetic.clip import render_clip, write_sintel_folder
from dynadepth.synthetic.scenes import make_scene

log = logging.getLogger(__name__)

SUITE = ("room", "cube", "walker", "traffic", "orbit", "follow")
SUITE_FRAMES = 32
SUITE_SIZE = (112, 192)


def write_suite(out: Path, seed: int = 0, frames: int = SUITE_FRAMES, size: tuple[int, int] = SUITE_SIZE,
                scenes: tuple[str, ...] = SUITE) -> list[Path]:
    """Render every scene of the suite into OUT/NAME/ (skipping finished ones); returns the folders."""
    out = Path(out)
    folders = []
    for k, name in enumerate(scenes):
        folder = out / name
        scene_seed = seed * 1000 + k
        if (folder / "meta.json").is_file():
            log.info("suite: %s already written", folder)
        else:
            clip = render_clip(make_scene(name, frames=frames, height=size[0], width=size[1], seed=scene_seed))
            write_sintel_folder(clip, folder, previews=True)
        folders.append(folder)
    atomic_write_json(out / "suite.json", {"seed": seed, "frames": frames, "size": list(size),
                                           "sequences": list(scenes)})
    return folders
