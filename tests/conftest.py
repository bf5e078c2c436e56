"""Shared fixtures: tiny synthetic clips with exact ground truth.

Seeds for the property tests are drawn fresh every run ("seeds nobody chose in advance"); the seed
is part of every failure message, and DYNADEPTH_TEST_SEED=N replays a run.
"""

from __future__ import annotations

import os
import random

import pytest

from dynadepth.synthetic import make_scene, render_clip, write_sintel_folder


def _fresh_seed() -> int:
    if "DYNADEPTH_TEST_SEED" in os.environ:
        return int(os.environ["DYNADEPTH_TEST_SEED"])
    return random.SystemRandom().randrange(1, 1_000_000)


@pytest.fixture(scope="session")
def seed() -> int:
    value = _fresh_seed()
    print(f"\nsynthetic scene seed for this run: {value} (replay with DYNADEPTH_TEST_SEED={value})")
    return value


@pytest.fixture(scope="session")
def room_clip(seed):
    """A short, small room clip (12 frames, 48x80) at a fresh seed."""
    return render_clip(make_scene("room", frames=12, height=48, width=80, seed=seed))


@pytest.fixture(scope="session")
def cube_clip(seed):
    return render_clip(make_scene("cube", frames=12, height=48, width=80, seed=seed))


@pytest.fixture(scope="session")
def room_folder(room_clip, tmp_path_factory):
    """The room clip written in Sintel layout."""
    return write_sintel_folder(room_clip, tmp_path_factory.mktemp("room"), previews=True)
