import numpy as np

from dynadepth.metrics.temporal import temporal_consistency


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


def test_temporal_error_measures_wrong_depth_changes_in_every_region(room_clip, seed):
    from dynadepth.metrics.temporal import temporal_error

    clip = room_clip
    flows = [clip.flow(i, i + 1) for i in range(clip.frames - 1)]
    regions = {"full": np.ones_like(clip.dynamic_mask), "dynamic": clip.dynamic_mask, "static": ~clip.dynamic_mask}
    # Any single scale of the truth changes exactly as the truth does.
    assert all(v < 1e-5 for v in temporal_error(3.7 * clip.depth, clip.depth, flows, regions).values())
    # Per-frame scales c_i: every pixel's log change is off by exactly |log(c_{i+1} / c_i)|, so the
    # score is the mean of those over the pairs, weighted by the pairs' pixel counts; with scales
    # alternating 1.1 / 0.9 every pair is off by log(1.1 / 0.9) in every region.
    factors = np.where(np.arange(clip.frames) % 2 == 0, 1.1, 0.9)[:, None, None]
    flicker = temporal_error(clip.depth * factors, clip.depth, flows, regions)
    for region, value in flicker.items():
        assert abs(value - np.log(1.1 / 0.9)) < 1e-5, f"seed {seed}: {region} {value}"
    # Only the moving objects flicker: Static stays exact, Dynamic is off by the same amount.
    moving_only = np.where(clip.dynamic_mask, clip.depth * factors, clip.depth)
    partial = temporal_error(moving_only, clip.depth, flows, regions)
    assert partial["static"] < 0.01 and abs(partial["dynamic"] - np.log(1.1 / 0.9)) < 0.05, f"seed {seed}: {partial}"
    assert partial["static"] < partial["full"] < partial["dynamic"]
