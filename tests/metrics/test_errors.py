import math

import numpy as np
import pytest

from dynadepth.metrics import depth_errors, evaluate_sequence, sequence_scale


def test_hand_computed_values():
    pred = np.array([1.0, 2.0, 4.0])
    gt = np.array([1.0, 1.0, 2.0])
    m = depth_errors(pred, gt)
    assert m["l1_rel"] == pytest.approx((0 + 1 + 1) / 3)
    assert m["log_rmse"] == pytest.approx(math.log(2) * math.sqrt(2 / 3))
    assert m["rmse"] == pytest.approx(math.sqrt((0 + 1 + 4) / 3))
    assert m["delta1"] == pytest.approx(1 / 3)
    assert m["count"] == 3


def test_beyond_80m_and_invalid_excluded():
    gt = np.array([[[1.0, 2.0, 100.0, np.inf]]])
    pred = np.array([[[1.5, 2.0, 1.0, 1.0]]])
    m = evaluate_sequence(pred, gt, scale=1.0)
    assert m["full"]["count"] == 2
    assert m["full"]["l1_rel"] == pytest.approx(0.25)


def test_one_scale_per_sequence():
    """A global scale error vanishes; a per-frame one (flicker) does not."""
    gt = np.random.default_rng(0).uniform(1, 10, (4, 5, 6))
    assert evaluate_sequence(3.0 * gt, gt)["full"]["l1_rel"] == pytest.approx(0.0, abs=1e-12)
    assert sequence_scale(3.0 * gt, gt) == pytest.approx(1 / 3)
    flicker = gt * np.array([1.0, 1.0, 1.0, 2.0])[:, None, None]
    m = evaluate_sequence(flicker, gt)
    # the median ratio is 1, so the last frame stays off by 100%: (0 + 0 + 0 + 1) / 4
    assert m["scale"] == pytest.approx(1.0)
    assert m["full"]["l1_rel"] == pytest.approx(0.25)


def test_regions():
    gt = np.ones((1, 2, 2))
    pred = np.array([[[1.0, 1.0], [2.0, 1.5]]])
    dynamic = np.array([[[False, False], [True, True]]])
    m = evaluate_sequence(pred, gt, dynamic, scale=1.0)
    assert m["static"]["l1_rel"] == pytest.approx(0.0)
    assert m["dynamic"]["l1_rel"] == pytest.approx(0.75)
    assert m["full"]["l1_rel"] == pytest.approx(0.375)
    assert m["dynamic"]["count"] == 2


def test_empty_region_and_shape_errors():
    gt = np.ones((1, 2, 2))
    m = evaluate_sequence(gt, gt, np.zeros_like(gt, dtype=bool), scale=1.0)
    assert m["dynamic"]["count"] == 0 and m["dynamic"]["l1_rel"] is None
    with pytest.raises(ValueError, match="shape"):
        evaluate_sequence(np.ones((1, 2, 3)), gt)


def test_scene_flow_errors_against_exact_motion(room_clip):
    """On a synthetic clip's exact scene flow: the truth scores 0, zero motion scores exactly 1 of the true
    motion on moving pixels and 0 on static ones, and a prediction twice the truth scores 1 too."""
    from dynadepth.metrics.errors import scene_flow_errors

    truth = np.stack([room_clip.scene_flow(i, i + 1) for i in range(3)])
    moving = room_clip.dynamic_mask[:3]
    exact = scene_flow_errors(truth, truth, moving)
    assert exact["static"] == 0 and exact["moving"] == 0 and exact["true_motion"] > 0
    zero = scene_flow_errors(np.zeros_like(truth), truth, moving)
    assert zero["static"] == 0 and zero["moving_relative"] == pytest.approx(1.0)
    assert scene_flow_errors(2 * truth, truth, moving)["moving_relative"] == pytest.approx(1.0)
    shifted = truth + np.array([0.0, 0.0, 0.1])  # every pixel 0.1 off: static pixels report it
    assert scene_flow_errors(shifted, truth, moving)["static"] == pytest.approx(0.1)
