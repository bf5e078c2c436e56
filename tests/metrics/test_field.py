"""The literature's metrics against hand computations on tiny cases."""

import numpy as np
import pytest

from dynadepth.metrics.errors import SceneFlowScore
from dynadepth.metrics.field import (
    SceneFlowAccuracy,
    abs_rel_delta1,
    align_scale_shift_disparity,
    fit_scale_shift_disparity,
    mask_agreement,
    temporal_alignment_error,
)
from dynadepth.prepare.cameras import relative_pose_errors, trajectory_errors


def test_scale_and_shift_in_disparity_recovers_an_exact_fit(seed):
    rng = np.random.default_rng(seed)
    gt = rng.uniform(1.0, 20.0, (3, 4, 5))
    # a scale away from 1 (a near 1 with a small shift left the unaligned map within 1% of the truth at seed
    # 154793): the unaligned error is then at least 7% (20,000 seeds tried)
    a = rng.uniform(0.5, 0.8) if rng.random() < 0.5 else rng.uniform(1.25, 3.0)
    b = rng.uniform(-0.02, 0.03)
    pred = a / (1.0 / gt - b)  # 1 / gt = a / pred + b exactly (1 / gt >= 0.05 > b, so pred > 0)
    fit_a, fit_b = fit_scale_shift_disparity(pred, gt)
    assert (fit_a, fit_b) == (pytest.approx(a, rel=1e-9), pytest.approx(b, abs=1e-12)), f"seed {seed}"
    aligned = align_scale_shift_disparity(pred, fit_a, fit_b)
    assert abs_rel_delta1(aligned, gt)["abs_rel"] == pytest.approx(0.0, abs=1e-9)
    assert abs_rel_delta1(pred, gt)["abs_rel"] > 0.01  # unaligned it is off


def test_scale_and_shift_hand_computed():
    # disparities x = 1/pred = (1, 0.5), y = 1/gt = (0.5, 0.4): the line through both points is y = 0.2 x + 0.3
    pred, gt = np.array([[[1.0, 2.0]]]), np.array([[[2.0, 2.5]]])
    a, b = fit_scale_shift_disparity(pred, gt)
    assert (a, b) == (pytest.approx(0.2), pytest.approx(0.3))


def test_a_negative_fit_is_scored_at_the_evaluations_farthest_depth():
    # a = 2, b = -0.3: pred 10 has aligned disparity 2 / 10 - 0.3 = -0.1, so depth max_depth; pred 2 gives 1 / 0.7
    aligned = align_scale_shift_disparity(np.array([10.0, 2.0]), 2.0, -0.3, max_depth=80.0)
    np.testing.assert_allclose(aligned, [80.0, 1.0 / 0.7], rtol=1e-12)
    assert abs_rel_delta1(aligned, np.array([4.0, 1.0 / 0.7]))["abs_rel"] == pytest.approx((80 - 4) / 4 / 2)


def test_abs_rel_and_delta1_hand_computed():
    pred = np.array([1.0, 3.0, 2.2, 90.0])
    gt = np.array([2.0, 2.0, 2.0, 85.0])  # the last beyond 80 m: left out
    scores = abs_rel_delta1(pred, gt)
    assert scores["count"] == 3
    assert scores["abs_rel"] == pytest.approx((0.5 + 0.5 + 0.1) / 3)
    assert scores["delta1"] == pytest.approx(1 / 3)  # only 2.2 / 2.0 = 1.1 is within 1.25


def test_tae_hand_computed():
    """A still camera and identity flow: frame 1 is frame 0 times 1.1, so 0 -> 1 disagrees by 0.1 / 1.1 and
    1 -> 0 by 0.1: TAE is their mean; a moving pixel left out changes nothing."""
    depth = np.stack([np.full((4, 6), 3.0), np.full((4, 6), 3.3)])
    depth[1, 0, 0] = 30.0  # a moving pixel, masked
    K = np.repeat(np.array([[10.0, 0, 2.5], [0, 10.0, 1.5], [0, 0, 1]])[None], 2, axis=0)
    poses = np.repeat(np.eye(4)[None], 2, axis=0)
    still = (np.zeros((4, 6, 2)), np.ones((4, 6), bool))
    moving = np.zeros((2, 4, 6), bool)
    moving[:, 0, 0] = True
    flows = {(0, 1): still, (1, 0): still}
    tae = temporal_alignment_error(depth, K, poses, flows, moving)
    assert tae == pytest.approx((0.3 / 3.3 + 0.3 / 3.0) / 2, rel=1e-9)
    assert temporal_alignment_error(depth, K, poses, flows, None) > tae  # the moving pixel counted: worse


def test_scene_flow_accuracies_hand_computed():
    truth = np.zeros((1, 4, 3))
    truth[..., 0] = 1.0  # every true motion 1 unit along x
    pred = truth.copy()
    pred[0, :, 1] = [0.01, 0.07, 0.2, 0.5]  # errors 0.01, 0.07, 0.2, 0.5 (relative the same)
    moving = np.ones((1, 4), bool)
    score = SceneFlowAccuracy(scale=2.0)
    score.add(pred, truth, moving)
    r = score.result()
    assert r["epe3d"] == pytest.approx(0.195) and r["epe3d_scaled"] == pytest.approx(0.0975)
    assert r["acc3d_strict"] == 0.25 and r["acc3d_relaxed"] == 0.5 and r["outliers3d"] == 0.5
    # in units of the scale 2 the errors are 0.005, 0.035, 0.1, 0.25: two below 0.05; relative errors unchanged
    assert r["acc3d_strict_scaled"] == 0.5 and r["acc3d_relaxed_scaled"] == 0.5 and r["outliers3d_scaled"] == 0.5
    # the paper's score carries them, on moving pixels only
    paper = SceneFlowScore(2.0)
    paper.add(pred, truth, moving)
    assert paper.result()["acc3d_relaxed"] == 0.5 and paper.result()["moving"] == pytest.approx(0.195)


def _pose(rotation_deg_z: float, centre) -> np.ndarray:
    angle = np.radians(rotation_deg_z)
    pose = np.eye(4)
    pose[:2, :2] = [[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]]
    pose[:3, 3] = centre
    return pose


def test_rpe_hand_computed_and_blind_to_a_similarity(seed):
    truth = np.stack([_pose(0, (k, 0.0, 0.0)) for k in range(4)])
    rng = np.random.default_rng(seed)
    similarity = _pose(rng.uniform(-90, 90), rng.uniform(-3, 3, 3))
    scale = rng.uniform(0.5, 3.0)
    estimate = np.stack([similarity @ p for p in truth])
    estimate[:, :3, 3] = (similarity[:3, :3] @ (scale * truth[:, :3, 3]).T).T + similarity[:3, 3]
    errors = trajectory_errors(estimate, truth)
    assert errors["ate_rmse"] == pytest.approx(0.0, abs=1e-9) and errors["scale"] == pytest.approx(1 / scale)
    assert errors["rpe_translation_rmse"] == pytest.approx(0.0, abs=1e-9)
    assert errors["rpe_rotation_deg_rmse"] == pytest.approx(0.0, abs=1e-6)
    # frame 1 turned 2 degrees about its own z: both steps that touch it are 2 degrees off; frame 2 moved 0.3
    bent = truth.copy()
    bent[1] = _pose(2.0, (1.0, 0.0, 0.0))
    bent[2, 0, 3] += 0.3
    t, r = relative_pose_errors(bent, truth)
    assert r == pytest.approx(np.sqrt((4 + 4 + 0) / 3), rel=1e-6)
    step_12 = np.linalg.inv(bent[1]) @ bent[2]  # 1.3 along x seen from a frame turned 2 degrees
    expected_12 = np.linalg.norm(step_12[:3, 3] - np.array([1.0, 0.0, 0.0]))
    assert t == pytest.approx(np.sqrt((0 + expected_12**2 + 0.3**2) / 3), rel=1e-6)


def test_mask_agreement_counts_marked_and_moving_pixels_by_hand():
    truth = np.zeros((2, 3, 4), bool)
    truth[0, 0, :2] = truth[1, 2, :] = True  # 6 moving pixels
    marked = np.zeros_like(truth)
    marked[0, 0, 1:3] = True  # 1 of them and 1 still pixel
    marked[1, 2, :3] = True  # 3 of them
    # 4 marked and moving, 5 marked, 6 moving, 7 in either
    assert mask_agreement(marked, truth) == {"precision": pytest.approx(4 / 5), "recall": pytest.approx(4 / 6),
                                              "iou": pytest.approx(4 / 7)}
    assert mask_agreement(np.zeros_like(truth), truth) == {"precision": None, "recall": 0.0, "iou": 0.0}
    with pytest.raises(ValueError, match="shape"):
        mask_agreement(marked[:1], truth)
