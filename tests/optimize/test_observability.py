"""The per-object observability of a moving object's distance, against scenes whose motion is known."""

import dataclasses

import numpy as np
import pytest
import torch

from dynadepth.optimize.inputs import ClipInputs
from dynadepth.optimize.observability import FIT_ERROR_PX, LOG_DEPTH_STD, fit_tracks, observability_map
from dynadepth.synthetic import make_scene, render_clip
from dynadepth.synthetic.scene import Trajectory

GAPS = (1, 2, 4, 6, 8)


def _cameras(frames: int, translating: bool) -> np.ndarray:
    """world_from_cam (frames, 4, 4): a camera walking sideways with a vertical bob and a slight turn, or one
    that only turns (a tripod pan)."""
    poses = np.tile(np.eye(4), (frames, 1, 1))
    for t in range(frames):
        angle = 0.01 * t
        poses[t, :3, :3] = [[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]]
        if translating:
            poses[t, :3, 3] = [0.05 * t, 0.02 * np.sin(t / 3), 0.0]
    return poses


def _observed(points: np.ndarray, poses: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(P, T, 3) world points seen by cameras (T, 4, 4): their pixels (P, T, 2) and z-depths (P, T)."""
    cam = np.einsum("tij,ptj->pti", np.linalg.inv(poses)[:, :3, :3], points) + np.linalg.inv(poses)[None, :, :3, 3]
    uv = cam[..., :2] / cam[..., 2:] * K[0, 0] + K[:2, 2]
    return uv, cam[..., 2]


@pytest.mark.parametrize("translating", [True, False])
def test_a_constant_velocity_track_is_triangulated_exactly_when_the_camera_translates(translating):
    times = np.array([0.0, 1, 2, 4, 6, 8])
    rng = np.random.default_rng(3)
    start = rng.uniform([-1, -0.5, 4], [1, 0.5, 6], (20, 3))
    velocity = rng.uniform(-0.05, 0.05, (20, 3))
    points = start[:, None] + times[None, :, None] * velocity[:, None]
    K = np.array([[200.0, 0, 112], [0, 200, 64], [0, 0, 1]])
    poses = _cameras(9, translating)[times.astype(int)]
    uv, z = _observed(points, poses, K)
    fit = fit_tracks(uv, times, np.ones(z.shape, bool), np.repeat(K[None], len(times), 0), poses)
    assert fit.error_px.max() < 1e-4  # the rays meet a line exactly, at the true depths or along a free scale
    if translating:
        np.testing.assert_allclose(fit.depth, z, rtol=1e-4)
        assert np.median(fit.log_depth_std) * 0.1 < LOG_DEPTH_STD  # at 0.1 px of noise
    else:  # a camera that only turns: every depth scale fits as well (the fit's spread is unbounded)
        assert fit.log_depth_std.min() * 0.1 > 1e3 * LOG_DEPTH_STD


def test_an_accelerating_track_misses_every_line():
    times = np.array([0.0, 1, 2, 4, 6, 8])
    K = np.array([[200.0, 0, 112], [0, 200, 64], [0, 0, 1]])
    poses = _cameras(9, True)[times.astype(int)]
    # sideways at 0.4 a frame, slowing down by 0.05 a frame per frame to a stop at frame 8 (a ball rolling
    # out), 3 units away: 0.06 units, about 4 px, off the best line at frame 4
    x = 0.4 * times - 0.025 * times ** 2
    points = np.stack([x, np.zeros_like(x), 3.0 + 0 * x], -1)[None]
    uv, z = _observed(points, poses, K)
    seen = np.ones(z.shape, bool)
    fit = fit_tracks(uv, times, seen, np.repeat(K[None], len(times), 0), poses)
    assert fit.error_px[0] > FIT_ERROR_PX
    # seen four times, too few to judge: no verdict
    assert np.isinf(fit_tracks(uv[:, :4], times[:4], seen[:, :4], np.repeat(K[None], 4, 0), poses[:4]).error_px[0])


def _inputs(clip) -> ClipInputs:
    flows, valid = {}, {}
    for k in GAPS:
        for i in range(clip.frames - k):
            flow, visible = clip.flow(i, i + k)
            flows[(i, i + k)] = torch.from_numpy(flow)
            valid[(i, i + k)] = torch.from_numpy(visible)
    return ClipInputs(images=torch.from_numpy(clip.rgb).permute(0, 3, 1, 2),
                      prior=torch.from_numpy(clip.prior)[:, None],
                      K=torch.from_numpy(clip.K).float(), world_from_cam=torch.from_numpy(clip.world_from_cam).float(),
                      flows=flows, valid=valid)


def _cube_clip(seed: int, cube_motion=None, camera=None):
    scene = make_scene("cube", frames=16, height=64, width=112, seed=seed)
    objects = [dataclasses.replace(o, trajectory=cube_motion(o.trajectory)) if o.name == "cube" and cube_motion else o
               for o in scene.objects]
    return render_clip(dataclasses.replace(scene, objects=objects, camera=camera or scene.camera))


def _observable_share(clip) -> float:
    """The share of the cube's pixels rated observable, over the frames with every gap's flow."""
    gate = observability_map(_inputs(clip), clip.dynamic_mask, GAPS)
    rated = slice(0, clip.frames - 8)  # frames i seen at all six gaps (a shorter track bends less)
    return float(gate[rated][clip.dynamic_mask[rated]].mean())


def test_the_cube_at_constant_velocity_is_observable_and_not_when_it_accelerates_or_the_camera_stands(seed):
    assert _observable_share(_cube_clip(seed)) > 0.9, f"seed {seed}"
    # the same cube thrown up at 0.4 a frame and falling back at 0.05 a frame per frame (over 8 frames
    # about 0.09 units, 1-3 px, off the best line). Across the camera's sideways path, not along it: there
    # a per-frame depth can absorb part of a bend (a sideways swerve's fit came within 0.2-0.4 px)
    curving = _cube_clip(seed, lambda t: dataclasses.replace(t, velocity=(t.velocity[0], -0.4, t.velocity[2]),
                                                            acceleration=(0.0, 0.05, 0.0)))
    assert _observable_share(curving) < 0.1, f"seed {seed}"
    # the cube as built, the camera on a tripod that turns
    tripod = _cube_clip(seed, camera=Trajectory(rot_wobble=(0.006, 0.012, 0.0), rot_wobble_period=7.0))
    assert _observable_share(tripod) < 0.1, f"seed {seed}"
