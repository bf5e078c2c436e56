"""A room clip large enough for SIFT and DIS (20 frames, 128x224), in Sintel layout with its video."""

from __future__ import annotations

import pytest

from dynadepth.synthetic import make_scene, render_clip, write_sintel_folder


@pytest.fixture(scope="session")
def room_video_clip(seed):
    return render_clip(make_scene("room", frames=20, height=128, width=224, seed=seed))


@pytest.fixture(scope="session")
def room_video_folder(room_video_clip, tmp_path_factory):
    return write_sintel_folder(room_video_clip, tmp_path_factory.mktemp("room_video"))
