import numpy as np
import pytest

from dynadepth.prepare.scale import calibrate, triangulate_from_flow


def test_triangulated_points_have_the_true_depth(room_video_clip):
    clip = room_video_clip
    flow, visible = clip.flow(2, 10)
    static = visible & ~clip.dynamic_mask[2]
    uv, depth = triangulate_from_flow(flow, static, clip.K[2], clip.world_from_cam[2], clip.K[10],
                                      clip.world_from_cam[10], np.random.default_rng(0))
    assert len(depth) > 200
    truth = clip.depth[2][np.rint(uv[:, 1]).astype(int), np.rint(uv[:, 0]).astype(int)]
    assert np.median(np.abs(depth / truth - 1)) < 1e-3


def test_scale_is_the_mean_of_per_frame_median_ratios():
    rng = np.random.default_rng(0)
    prior = rng.uniform(1, 5, (3, 20, 30)).astype(np.float32)
    sparse = []
    for i, ratio in enumerate((2.0, 3.0, 4.0)):
        uv = np.stack([rng.integers(0, 30, 50), rng.integers(0, 20, 50)], 1).astype(np.float32)
        sparse.append((uv, prior[i][uv[:, 1].astype(int), uv[:, 0].astype(int)] / ratio))
    assert calibrate(prior, [*sparse, None])["scale"] == pytest.approx(3.0)
    with pytest.raises(ValueError, match="enough sparse points"):
        calibrate(prior, [None, None, None])
