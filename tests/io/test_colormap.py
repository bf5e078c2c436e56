import numpy as np

from dynadepth.io.colormap import colorize_depth, colorize_flow


def test_zero_flow_is_white_and_saturation_grows_with_magnitude():
    flow = np.zeros((1, 3, 2))
    flow[0, 1] = [1.0, 0.0]
    flow[0, 2] = [4.0, 0.0]
    rgb = colorize_flow(flow, max_magnitude=4.0).astype(int)
    assert rgb[0, 0].tolist() == [255, 255, 255]
    assert rgb[0, 2].min() < rgb[0, 1].min() < 255  # more motion, more saturated
    assert rgb[0, 2].argmax() == 0  # rightward motion is red


def test_depth_near_is_warm_far_is_cool_invalid_black():
    depth = np.array([[1.0, 10.0, 0.0]])
    rgb = colorize_depth(depth, near=1.0, far=10.0).astype(int)
    assert rgb[0, 0, 0] > rgb[0, 0, 2] and rgb[0, 1, 2] > rgb[0, 1, 0]
    assert rgb[0, 2].tolist() == [0, 0, 0]
