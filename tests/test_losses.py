"""Every loss is ~0 at ground-truth depth and scene flow, and grows when depth is perturbed."""

import math

import numpy as np
import pytest
import torch

from dynadepth import losses
from dynadepth.geometry import backward_warp, pixel_grid, project, unproject, unproject_points
from dynadepth.model import AnalyticMotion


def _terms(clip, i, j, depth_i, depth_j, scene_flow):
    """Projected pixels, reprojected depth, target pixels, sampled target depth, visibility."""
    K, poses = torch.from_numpy(clip.K), torch.from_numpy(clip.world_from_cam)
    points = unproject(depth_i, K[i], poses[i])
    uv, z = project(points + scene_flow, K[j], poses[j])
    flow, visible = clip.flow(i, j)
    target = pixel_grid(*depth_i.shape, dtype=torch.float64) + torch.from_numpy(flow)
    sampled, inside = backward_warp(depth_j[None, None], target[None])
    return uv, z, target, sampled[0, 0], torch.from_numpy(visible) & inside[0], points


def _gt(clip, i):
    return torch.from_numpy(clip.depth[i].astype(np.float64))


@pytest.mark.parametrize("gap", [1, 4, 8])
def test_flow_and_disparity_losses(room_clip, gap, seed):
    clip, i = room_clip, 1
    j = i + gap
    radius = 5.0
    scene_flow = torch.from_numpy(clip.scene_flow(i, j))
    uv, z, target, sampled, valid, _ = _terms(clip, i, j, _gt(clip, i), _gt(clip, j), scene_flow)
    l2d = losses.flow_2d(uv, target, valid)
    ldisp = losses.disparity(z, sampled, radius, valid)
    assert l2d < 1e-6, f"seed {seed}"
    perturbed = _gt(clip, i) * 1.15
    uv_p, z_p, *_ = _terms(clip, i, j, perturbed, _gt(clip, j), scene_flow)
    assert losses.flow_2d(uv_p, target, valid) > 0.05 + 100 * l2d
    assert losses.disparity(z_p, sampled, radius, valid) > ldisp
    # bilinear sampling of frame j's depth mixes surfaces at depth edges (48x80 frames), so the mean
    # is small, not 0: judge per pixel. At the truth almost every pixel agrees; perturbed, almost none.
    at_truth = (radius / z - radius / sampled).abs()[valid]
    perturbed_error = (radius / z_p - radius / sampled).abs()[valid]
    assert at_truth.median() < 1e-3, f"seed {seed}"
    assert (at_truth > 0.01).double().mean() < 0.1, f"seed {seed}"
    assert (perturbed_error > 0.01).double().mean() > 0.8, f"seed {seed}"


def test_constant_velocity_and_static_losses(cube_clip, seed):
    """The cube moves at constant velocity without rotating: L_prior is 0 at the truth."""
    clip, i = cube_clip, 2
    now = torch.from_numpy(clip.scene_flow(i, i + 1))
    nxt = torch.from_numpy(clip.scene.world_points_at(i, i + 2) - clip.scene.world_points_at(i, i + 1))
    assert losses.constant_velocity(now, nxt, radius=5.0) < 1e-9
    static = torch.from_numpy(~clip.dynamic_mask[i])
    assert losses.static(now, static, radius=5.0) == 0.0
    assert losses.static(now + 0.01, static, radius=5.0) == pytest.approx(0.03 / 5.0)
    assert losses.constant_velocity(now, nxt * 1.5, radius=5.0) > 1e-4


def test_analytic_scene_flow_matches_the_truth(room_clip):
    clip, i, j = room_clip, 3, 4
    depth_i, depth_j = _gt(clip, i), _gt(clip, j)
    K, poses = torch.from_numpy(clip.K), torch.from_numpy(clip.world_from_cam)
    _, _, target, sampled, valid, points = _terms(clip, i, j, depth_i, depth_j, torch.zeros(1, dtype=torch.float64))
    target_points = unproject_points(target, sampled, K[j], poses[j])
    analytic = AnalyticMotion().scene_flow(points, i, j, target_points)
    truth = torch.from_numpy(clip.scene_flow(i, j))
    error = (analytic - truth).norm(dim=-1)
    moving = valid & torch.from_numpy(clip.dynamic_mask[i])
    assert error[moving].median() < 0.1 * truth.norm(dim=-1)[moving].median()
    assert error[valid & ~moving].median() < 5e-3  # metres, in a room of about 10 m


def test_disparity_never_nan_or_inf():
    z = torch.tensor([-1.0, 0.0, 1e-30, 2.0], requires_grad=True)
    target = torch.tensor([1.0, 1.0, 0.0, 2.0])
    value = losses.disparity(z, target, radius=1.0)
    value.backward()
    assert torch.isfinite(value) and torch.isfinite(z.grad).all()


def test_log_depth_form_is_zero_at_the_truth_and_free_of_scale(room_clip):
    """The scale-free L_disp: ~0 at the truth, grows with a perturbation of one frame's depth, and
    (unlike the disparity form) is unchanged when every depth is scaled by the same factor."""
    clip, i, j = room_clip, 1, 5
    scene_flow = torch.from_numpy(clip.scene_flow(i, j))
    _, z, _, sampled, valid, _ = _terms(clip, i, j, _gt(clip, i), _gt(clip, j), scene_flow)
    at_truth = (z.log() - sampled.log()).abs()[valid]
    assert at_truth.median() < 1e-3  # bilinear sampling at depth edges, as above
    _, z_p, *_ = _terms(clip, i, j, _gt(clip, i) * 1.15, _gt(clip, j), scene_flow)
    assert losses.log_depth(z_p, sampled, 1.0, valid) > 0.1
    noisy = sampled * (1 + 0.05 * torch.rand(sampled.shape, generator=torch.Generator().manual_seed(0),
                                             dtype=sampled.dtype))
    base = losses.log_depth(z, noisy, 0.7, valid)
    assert losses.log_depth(3 * z, 3 * noisy, 0.7, valid) == pytest.approx(float(base), rel=1e-9)
    assert losses.disparity(3 * z, 3 * noisy, 5.0, valid) < 0.5 * losses.disparity(z, noisy, 5.0, valid)
    assert 0.005 < base < 0.7 * 0.05


def test_anchor_cost_is_the_square_or_a_smooth_absolute_value():
    from dynadepth.losses import ANCHOR_SMOOTH, anchor_per_pixel

    e = ANCHOR_SMOOTH
    d = torch.tensor([-1.0, -0.1, -1e-3, 0.0, 1e-3, 0.1, 1.0], dtype=torch.float64)
    torch.testing.assert_close(anchor_per_pixel(d, "l2"), d * d)
    l1 = anchor_per_pixel(d, "l1")
    assert l1[3] == 0 and torch.equal(l1, l1.flip(0))  # zero at no deviation, symmetric
    small, large = d.abs() <= 1e-3, d.abs() >= 0.1
    torch.testing.assert_close(l1[small], d[small] ** 2 / (2 * e), rtol=1e-3, atol=0)  # quadratic near 0
    # beyond e a constant pull: within e^2 / (2 |d|) of |d| - e
    assert torch.all((l1[large] - (d[large].abs() - e)).abs() <= e * e / (2 * d[large].abs()) + 1e-12)


def test_robust_prior_cost_is_l1_for_small_residuals_and_fades_for_large_ones():
    from dynadepth.losses import robust

    c = 1e-3
    r = torch.tensor([0.0, 1e-6, 1e-5, 1e-3, 1e-2, 1e-1], dtype=torch.float64, requires_grad=True)
    cost = robust(r, c)
    cost.sum().backward()
    assert cost[0] == 0
    torch.testing.assert_close(cost[1:3], r[1:3].detach(), rtol=1e-2, atol=0)  # L1 well below the scale
    torch.testing.assert_close(cost[3], torch.tensor(c * math.log(2.0), dtype=torch.float64))  # by hand: c ln 2
    torch.testing.assert_close(r.grad, 1.0 / (1.0 + r.detach() / c))  # the pull: 1 / (1 + r / c)
    assert r.grad[-1] < 0.011 and r.grad[1] > 0.99
    assert torch.equal(robust(r.detach(), 0.0), r.detach())  # off: the paper's L1
