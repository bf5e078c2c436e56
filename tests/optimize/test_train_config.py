"""The training config a run resolves once its cameras exist: what an estimated flow changes."""

import numpy as np

from dynadepth.config import make_config
from dynadepth.optimize.train_config import trained_config
from dynadepth.prepare.cameras import Cameras


def _cameras(frames: int = 12) -> Cameras:
    return Cameras(np.repeat(np.eye(3)[None], frames, 0), np.repeat(np.eye(4)[None], frames, 0),
                   [f"frame_{i + 1:04d}" for i in range(frames)], 64, 48, source="sfm")


def test_an_estimated_flow_coarsens_the_deformation_grid_unless_it_is_set_by_hand():
    # a fine grid follows an estimated flow's correlated errors (blotches on real footage); with exact flow
    # (`gt`) it removes more of the prior's per-frame distortion and stays as the preset has it
    fast = make_config("fast")
    fine = tuple(fast.depth.deformation_grid)
    for flow in ("dis", "dis-medium", "gmflow:weights.pkl", "raft"):
        grid = tuple(trained_config(fast, _cameras(), (), flow, "fast").depth.deformation_grid)
        assert grid == (6, 10) and np.prod(grid) < np.prod(fine), (flow, grid)
    assert tuple(trained_config(fast, _cameras(), (), "gt", "fast").depth.deformation_grid) == fine
    by_hand = make_config("fast", ["deformation_grid=24,42"])
    kept = trained_config(by_hand, _cameras(), ("deformation_grid",), "dis", "fast")
    assert tuple(kept.depth.deformation_grid) == (24, 42)
    # the CI preset's tiny clips keep theirs
    smoke = make_config("smoke")
    assert trained_config(smoke, _cameras(), (), "dis", "smoke").depth.deformation_grid == smoke.depth.deformation_grid
