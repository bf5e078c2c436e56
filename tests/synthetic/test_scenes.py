"""The scenes have the character their documentation promises, for any seed."""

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
    with pytest.raises(ValueError, match="known scenes: cube, follow, hallway, kitchen, living, nearpan, office, "
                       "orbit, pan, park, parking, playroom, room, street, traffic, walker"):
        make_scene("kitchen_sink")
    with pytest.raises(ValueError, match="at least 2 frames"):
        make_scene("room", frames=1)


def _image_motion(name, seed, frames=12):
    """Per frame pair: median |flow| of moving and of static pixels, moving fraction, the camera's path
    length, and the moving pixels' median world speed over the camera's mean speed."""
    scene = make_scene(name, frames=frames, height=48, width=80, seed=seed)
    moving, static, fraction, world = [], [], [], []
    for i in range(frames - 1):
        flow, visible = scene.flow(i, i + 1)
        speed = np.linalg.norm(flow, axis=2)
        mask = scene.dynamic_mask(i)
        fraction.append(mask.mean())
        if (mask & visible).any():
            moving.append(np.median(speed[mask & visible]))
            world.append(np.median(np.linalg.norm(scene.scene_flow(i, i + 1)[mask], axis=1)))
        static.append(np.median(speed[~mask & visible]))
    centres = np.array([scene.world_from_cam(t)[:3, 3] for t in range(frames)])
    path = np.linalg.norm(np.diff(centres, axis=0), axis=1).sum()
    return np.array(moving), np.array(static), np.array(fraction), path, np.median(world) / (path / (frames - 1))


def test_the_suite_scenes_differ_in_what_the_issue_asks(seed):
    """Measured from the exact ground truth, not read off the scene definitions."""
    walker = _image_motion("walker", seed)
    traffic = _image_motion("traffic", seed)
    orbit = _image_motion("orbit", seed)
    # A large foreground vs small ones.
    assert walker[2].max() > 0.09 and walker[2].max() > 2 * traffic[2].max(), f"seed {seed}"
    # Fast objects under a weak camera: moving pixels move several times faster than the background,
    # and the objects several times faster than the camera.
    assert np.median(traffic[0]) > 3 * np.median(traffic[1]) and traffic[4] > 3, f"seed {seed}: {traffic}"
    # Strong camera motion, slow objects: the orbit's camera travels far more than the traffic camera,
    # and much faster than its objects.
    assert orbit[3] > 3 * traffic[3] and orbit[4] < 0.5, f"seed {seed}: {orbit}"
    # Objects along the camera's direction: in 'follow' one moving object travels the way the camera
    # does, nearly as fast (the lead box), over the whole clip, from the rendered pixels' scene flow.
    scene = make_scene("follow", frames=12, height=48, width=80, seed=seed)
    index = scene.truth(0).object_index
    motion = scene.scene_flow(0, 11)
    camera = scene.world_from_cam(11)[:3, 3] - scene.world_from_cam(0)[:3, 3]
    along = []
    for k in np.flatnonzero(scene.moving_objects):
        if (index == k).sum() >= 4:
            v = np.median(motion[index == k], axis=0)
            along.append((v @ camera / np.linalg.norm(v) / np.linalg.norm(camera),
                          np.linalg.norm(v) / np.linalg.norm(camera)))
    assert any(cos > 0.95 and 0.6 < ratio < 1.0 for cos, ratio in along), f"seed {seed}: {along}"


def test_the_suite_writes_six_seeded_sequences(tmp_path):
    from dynadepth.synthetic.suite import SUITE, write_suite

    folders = write_suite(tmp_path, seed=3, frames=4, size=(24, 40))
    assert [f.name for f in folders] == list(SUITE) and len(SUITE) >= 6
    metas = [__import__("json").loads((f / "meta.json").read_text()) for f in folders]
    assert [m["scene"] for m in metas] == list(SUITE)
    assert len({m["seed"] for m in metas}) == len(SUITE)  # each its own seed, derived from the suite's
    assert all(len(list((f / "depth").glob("*.dpt"))) == 4 for f in folders)
