import numpy as np

from dynadepth.evaluate.temporal import temporal_consistency


def test_true_depth_is_consistent_and_a_flickering_one_is_not(room_clip, seed):
    clip = room_clip
    flows = {(i, i + 1): clip.flow(i, i + 1) for i in range(clip.frames - 1)}
    true = temporal_consistency(clip.depth, clip.K, clip.world_from_cam, flows, clip.dynamic_mask)
    assert true["count"] > 1000 and true["median"] < 1e-3, f"seed {seed}: {true}"
    # Each frame scaled differently by 1.1 or 0.9 alternately: consecutive frames disagree by ~20%.
    factors = np.where(np.arange(clip.frames) % 2 == 0, 1.1, 0.9)[:, None, None]
    flicker = temporal_consistency(clip.depth * factors, clip.K, clip.world_from_cam, flows, clip.dynamic_mask)
    assert abs(flicker["median"] - 0.2 / 0.9) < 0.02 or abs(flicker["median"] - 0.2 / 1.1) < 0.02, flicker
    # Moving objects, left unmasked, break the static-world assumption the measure relies on.
    unmasked = temporal_consistency(clip.depth, clip.K, clip.world_from_cam, flows, None)
    assert unmasked["mean"] > true["mean"]
