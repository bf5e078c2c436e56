"""The spatial noise measure of log depth on flat image regions, against hand-made depth maps."""

import numpy as np

from dynadepth.metrics.roughness import log_depth_roughness


def _coords(h=20, w=30):
    return np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))


def test_a_depth_whose_log_is_linear_is_not_rough_and_a_checkerboard_is_eight_times_its_amplitude():
    x, y = _coords()
    smooth = np.exp(0.03 * x - 0.02 * y + 1.0)[None]  # log depth linear in the pixel coordinates
    flat_image = np.full((1, *smooth.shape[1:], 3), 128, np.uint8)
    assert log_depth_roughness(smooth, flat_image) < 1e-12
    checker = np.where((x + y) % 2 == 0, 1.0, -1.0)
    noisy = smooth * np.exp(0.05 * checker)
    assert abs(log_depth_roughness(noisy, flat_image) - 8 * 0.05) < 1e-9  # |(-4a) - 4a| at every pixel


def test_only_flat_static_image_regions_count():
    x, y = _coords()
    depth = np.exp(0.01 * x + 1.0)
    image = np.full((20, 30), 0.5)
    image[:, 15:] = np.where((x[:, 15:] + y[:, 15:]) % 2 == 0, 0.0, 1.0)  # textured right half
    rough = depth * np.exp(0.1 * np.where((x + y) % 2 == 0, 1.0, -1.0) * (x >= 15))  # noise where textured
    assert log_depth_roughness(rough[None], image[None]) < 1e-12  # the textured half is left out
    everywhere = depth * np.exp(0.1 * np.where((x + y) % 2 == 0, 1.0, -1.0))
    assert abs(log_depth_roughness(everywhere[None], image[None]) - 0.8) < 1e-9
    moving = np.zeros((1, 20, 30), bool)
    moving[0, :, :15] = True  # every flat pixel moves
    assert log_depth_roughness(everywhere[None], image[None], moving) is None
