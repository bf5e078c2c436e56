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


def test_blotches_a_block_wide_show_at_their_scale_and_little_at_the_pixels():
    """A +-a checkerboard of 8 x 8 blocks on log depth: inside a block log depth is flat; at a block's edge a
    pixel has one neighbour across (2a), at its corner two (4a): per block (4 * 4a + 24 * 2a) / 64 = a at
    scale 1. Averaged over 8 x 8 blocks it is a checkerboard of blocks, 8a at every interior block."""
    a, blocks = 0.05, 6
    # scale 1: blocks start at pixel 1, so that the interior (pixels 1 .. 8 * blocks) holds whole blocks
    x, y = _coords(8 * blocks + 2, 8 * blocks + 2)
    checker = np.where(((x - 1) // 8 + (y - 1) // 8) % 2 == 0, 1.0, -1.0)
    image = np.full((1, *checker.shape), 0.5)
    assert abs(log_depth_roughness(np.exp(a * checker)[None], image) - a) < 1e-9
    # scale 8: blocks aligned with the averaging
    x, y = _coords(8 * blocks, 8 * blocks)
    checker = np.where((x // 8 + y // 8) % 2 == 0, 1.0, -1.0)
    image = np.full((1, *checker.shape), 0.5)
    assert abs(log_depth_roughness(np.exp(a * checker)[None], image, scale=8) - 8 * a) < 1e-9
    # a block with any moving pixel is left out: one moving pixel in every block leaves nothing
    moving = np.zeros((1, *checker.shape), bool)
    moving[0, ::8, ::8] = True
    assert log_depth_roughness(np.exp(a * checker)[None], image, moving, scale=8) is None
    assert log_depth_roughness(np.exp(a * checker)[None], image, moving) is not None  # at the pixels it counts
