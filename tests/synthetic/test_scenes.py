"""The scenes have the character the issue asks for, for any seed."""

import cv2
import numpy as np
import pytest

from dynadepth.io.images import to_uint8
from dynadepth.synthetic import make_scene


def test_cube_is_the_papers_experiment(seed):
    scene = make_scene("cube", frames=48, seed=seed)
    cube = scene.objects[_object_in(scene, "cube")]
    centres = np.array([cube.trajectory.translation(t) for t in range(48)])
    steps = np.diff(centres, axis=0)
    np.testing.assert_allclose(steps, np.broadcast_to(steps[0], steps.shape), atol=1e-12)  # constant velocity
    camera_centres = np.array([scene.world_from_cam(t)[:3, 3] for t in range(48)])
    toward = camera_centres - centres
    assert np.all(np.diff(np.linalg.norm(toward, axis=1)) < 0), f"seed {seed}: cube must approach the camera"
    x = camera_centres[:, 0]
    assert x.max() > 0.15 and x.min() < -0.15, f"seed {seed}: camera must move side to side"
    assert np.sum(np.diff(np.sign(np.diff(x))) != 0) >= 1  # it turns back at least once (a sine)
    assert sum(o.moving for o in scene.objects) == 1


def _object_in(scene, name):
    return next(k for k, o in enumerate(scene.objects) if o.name == name)


def test_room_has_the_three_kinds_of_motion(seed):
    scene = make_scene("room", frames=48, seed=seed)
    assert sum(o.moving for o in scene.objects) >= 3
    depth = {t: scene.depth(t) for t in (0, 12, 47)}
    index = {t: scene.truth(t).object_index for t in depth}

    approaching = _object_in(scene, "approaching_box")
    assert np.median(depth[47][index[47] == approaching]) < 0.8 * np.median(depth[0][index[0] == approaching])

    crossing = _object_in(scene, "crossing_sphere")
    u_start = np.nonzero(index[0] == crossing)[1].mean()
    u_end = np.nonzero(index[47] == crossing)[1].mean()
    assert u_end - u_start > scene.width / 3, f"seed {seed}: the sphere must cross the view"

    # the aligned box keeps its offset from the camera (parallel rays: analytic scene flow is
    # ill-posed there) for the first half of the clip, then veers away
    aligned = scene.objects[_object_in(scene, "aligned_box")].trajectory
    offset = np.array([aligned.translation(t) - scene.camera.translation(t) for t in range(48)])
    kink = int(aligned.kink_time)
    np.testing.assert_allclose(offset[:kink + 1], np.broadcast_to(offset[0], (kink + 1, 3)), atol=1e-12)
    assert np.linalg.norm(offset[-1] - offset[0]) > 0.5
    assert 0.4 * 47 < kink < 0.7 * 47
    index_early = scene.truth(12).object_index
    assert (index_early == _object_in(scene, "aligned_box")).mean() > 0.01, f"seed {seed}: box out of view"


def test_texture_feeds_features_and_flow(seed):
    """Rich enough for SfM features (SIFT) and optical flow (DIS): checked with OpenCV itself."""
    scene = make_scene("room", frames=48, seed=seed)
    gray = [cv2.cvtColor(to_uint8(scene.render_rgb(i)), cv2.COLOR_RGB2GRAY) for i in (0, 1)]
    assert len(cv2.SIFT_create().detect(gray[0])) > 150, f"seed {seed}"
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    estimate = dis.calc(gray[0], gray[1], None)
    exact, visible = scene.flow(0, 1)
    error = np.linalg.norm(estimate - exact, axis=-1)[visible]
    assert np.median(error) < 0.3, f"seed {seed}: DIS median error {np.median(error):.3f} px"


def test_anti_aliasing():
    """Supersampling gives edge pixels colours between their two sides; 1 sample per pixel does not."""
    scene = make_scene("cube", frames=2, height=48, width=80, seed=1)
    index = scene.truth(0).object_index
    cube = _object_in(scene, "cube")
    edge = (index == cube) & (np.roll(index, 1, axis=1) != cube)
    smooth = scene.render_rgb(0)
    scene.supersample = 1
    sharp = scene.render_rgb(0)
    assert np.abs(smooth[edge] - sharp[edge]).mean() > 0.01


@pytest.mark.parametrize("name", ["cube", "room"])
def test_large_frames(name, seed):
    scene = make_scene(name, frames=48, height=436, width=1024, seed=seed)
    scene.supersample = 1  # the test is about geometry at this size, not anti-aliasing
    rgb = scene.render_rgb(0)
    assert rgb.shape == (436, 1024, 3) and np.isfinite(scene.depth(0)).all()
    flow, visible = scene.flow(0, 1)
    assert flow.shape == (436, 1024, 2) and visible.mean() > 0.8


def test_bad_arguments():
    with pytest.raises(ValueError, match="known scenes: cube, room"):
        make_scene("kitchen")
    with pytest.raises(ValueError, match="at least 2 frames"):
        make_scene("room", frames=1)
