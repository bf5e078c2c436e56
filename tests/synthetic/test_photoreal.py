"""The physically rendered scenes: their motions, their exact truth checked independently of the code that
wrote it, the renderer's own geometry against the ray cast, and what the scenes hold."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from dynadepth.geometry import pixel_grid, project, unproject
from dynadepth.io.images import read_mask
from dynadepth.io.sintel import read_cam, read_dpt, read_flo
from dynadepth.synthetic import frame_name, make_scene, render_clip, write_sintel_folder
from dynadepth.synthetic.materials import KINDS, Material, material_maps, periodic_noise
from dynadepth.synthetic.motion import Chain, LookAt, RollBounce, Turn
from dynadepth.synthetic.photoreal import INDOOR, OUTDOOR, PHOTOREAL
from dynadepth.synthetic.scene import Primitive, Trajectory
from dynadepth.synthetic.texture import SolidTexture

pytestmark = pytest.mark.needs("mitsuba", "pyoidn")


# -- motions -----------------------------------------------------------------------------------------
def _velocity(motion, t, h=1e-4):
    return (motion.pose(t + h)[:3, 3] - motion.pose(t - h)[:3, 3]) / (2 * h)


def test_turn_goes_where_it_faces_at_its_speed_and_turns_at_its_rate(seed):
    rng = np.random.default_rng(seed)
    turn = Turn(tuple(rng.uniform(-2, 2, 3)), rng.uniform(-3, 3), rng.uniform(0.02, 0.1), turn_time=10.0,
                turn_rate=rng.uniform(-0.08, 0.08))
    for t in (3.0, 9.5, 10.5, 25.0):
        velocity = _velocity(turn, t)
        forward = turn.pose(t)[:3, 2]
        assert np.linalg.norm(velocity) == pytest.approx(turn.speed, rel=1e-6), f"seed {seed}, t {t}"
        assert np.allclose(velocity / turn.speed, forward, atol=1e-5), f"seed {seed}, t {t}"
    heading = lambda t: math.atan2(turn.pose(t)[0, 2], turn.pose(t)[2, 2])  # noqa: E731
    assert heading(20.0) - heading(15.0) == pytest.approx(5 * turn.turn_rate, abs=1e-9)
    assert np.allclose(turn.pose(10.0 - 1e-9), turn.pose(10.0 + 1e-9), atol=1e-7)  # no jump at the turn


def test_a_rolling_ball_does_not_slip_and_hops_as_under_gravity(seed):
    rng = np.random.default_rng(seed)
    ball = RollBounce(start=(0.0, 0.0, 1.0), heading=rng.uniform(-3, 3), speed=0.05, radius=rng.uniform(0.1, 0.3),
                      ground=1.5, bounce_time=10.0, hop_height=0.4, hop_frames=8.0, damping=0.6)
    # rolling, the point touching the ground is at rest: v_centre + omega x (contact - centre) = 0
    t, h = 5.0, 1e-4
    rotation_rate = (ball.pose(t + h)[:3, :3] @ ball.pose(t - h)[:3, :3].T - np.eye(3)) / (2 * h)
    contact = np.array([0.0, ball.radius, 0.0])  # below the centre (y points down)
    assert np.allclose(_velocity(ball, t) + rotation_rate @ contact, 0.0, atol=1e-5), f"seed {seed}"
    assert ball.pose(t)[1, 3] == pytest.approx(1.5 - ball.radius)
    # each hop a parabola (constant second difference) and 0.6 times the one before it
    heights = [ball.height(10.0 + s) for s in (1.0, 2.0, 3.0)]
    assert heights[0] - 2 * heights[1] + heights[2] == pytest.approx(-8 * 0.4 / 64, rel=1e-9)
    assert ball.height(14.0) / ball.height(22.0) == pytest.approx(1 / 0.6)


def test_look_at_keeps_the_subject_in_the_image_centre(seed):
    rng = np.random.default_rng(seed)
    subject = Trajectory(position=(0.0, 1.0, 5.0), velocity=tuple(rng.uniform(-0.1, 0.1, 3)))
    camera = LookAt(Trajectory(wobble=(0.02, 0.02, 0.0)), subject, offset=(0.0, -0.5, 0.0))
    for t in (0.0, 7.0, 20.0):
        cam_from_world = np.linalg.inv(camera.pose(t))
        aim = subject.pose(t)[:3, 3] + np.array([0.0, -0.5, 0.0])
        local = cam_from_world[:3, :3] @ aim + cam_from_world[:3, 3]
        assert np.allclose(local[:2], 0.0, atol=1e-9) and local[2] > 0
        rotation = camera.pose(t)[:3, :3]
        assert np.allclose(rotation.T @ rotation, np.eye(3)) and np.linalg.det(rotation) == pytest.approx(1.0)
        assert abs(rotation[1, 0]) < 1e-12  # no roll: the image's x axis stays horizontal


def test_a_chain_is_the_product_of_its_parts():
    a = Trajectory(position=(1.0, 0.0, 0.0), angular_velocity=(0.0, 0.1, 0.0))
    b = Trajectory(position=(0.0, 0.5, 0.0), rot_wobble=(0.3, 0.0, 0.0), rot_wobble_period=7.0)
    chain = Chain((a, b))
    assert np.allclose(chain.pose(3.3), a.pose(3.3) @ b.pose(3.3))
    assert not chain.is_static and Chain((Trajectory(), Trajectory(position=(1.0, 2.0, 3.0)))).is_static


# -- new primitives ----------------------------------------------------------------------------------
def _brute_force_hit(inside, origin, direction, far=20.0, steps=200000):
    """The first ray parameter at which ``inside`` turns true, by marching (no closed form involved)."""
    s = np.linspace(1e-6, far, steps)
    points = origin + s[:, None] * direction
    hit = np.flatnonzero(inside(points))
    return s[hit[0]] if hit.size else np.inf


def test_cylinder_and_dome_intersections_agree_with_marching(seed):
    rng = np.random.default_rng(seed)
    cylinder = Primitive("c", "cylinder", (0.4, 0.7), Trajectory(), SolidTexture(0))
    dome = Primitive("d", "dome", (6.0,), Trajectory(), SolidTexture(0))
    origin = np.array([rng.uniform(-0.3, 0.3), rng.uniform(-2.0, -1.0), -3.0])
    aims = rng.uniform([-0.5, -0.9, -0.5], [0.5, 0.9, 0.5], (12, 3))  # at and around the cylinder
    directions = aims - origin
    s, _ = cylinder.intersect(origin, directions)
    inside_cyl = lambda p: (p[:, 0] ** 2 + p[:, 2] ** 2 <= 0.16) & (np.abs(p[:, 1]) <= 0.7)  # noqa: E731
    for k in range(12):
        expected = _brute_force_hit(inside_cyl, origin, directions[k])
        assert (s[k] == np.inf and expected == np.inf) or abs(s[k] - expected) < 2e-4, f"seed {seed}, ray {k}"
    assert np.isfinite(s).sum() >= 3, f"seed {seed}: too few rays hit the cylinder"
    s, normal = dome.intersect(np.zeros(3), directions)
    outside_dome = lambda p: np.linalg.norm(p, axis=1) >= 6.0  # noqa: E731
    for k in range(12):
        assert abs(s[k] - _brute_force_hit(outside_dome, np.zeros(3), directions[k])) < 2e-4
    assert np.all(np.einsum("ij,ij->i", normal, directions) < 0)  # a dome's normal faces its inside


# -- materials ---------------------------------------------------------------------------------------
def test_material_maps_tile_without_a_seam(seed):
    rng = np.random.default_rng(seed)
    noise = periodic_noise(rng, 128, 6.0, octaves=2)
    inner = np.abs(np.diff(noise, axis=1)).mean()
    seam = np.abs(noise[:, 0] - noise[:, -1]).mean()
    assert seam < 2 * inner, f"seed {seed}: the wrap-around step {seam:.3f} against {inner:.3f} inside"
    for kind in KINDS:
        maps = material_maps(Material(kind, seed), 64)
        assert maps.albedo.shape == (64, 64, 3) and 0 <= maps.albedo.min() and maps.albedo.max() <= 1
        assert maps.roughness.min() > 0 and maps.height.max() <= 1
        again = material_maps(Material(kind, seed), 64)
        assert np.array_equal(maps.albedo, again.albedo)  # drawn from the seed alone


# -- the scenes --------------------------------------------------------------------------------------
def _kinds_of_motion(scene):
    groups = {o.group for o in scene.objects if o.moving and o.group}
    return {g.rstrip("0123456789") for g in groups}


def test_the_scenes_hold_what_casual_video_has(seed):
    assert len(INDOOR) >= 4 and len(OUTDOOR) >= 2 and set(INDOOR) | set(OUTDOOR) == set(PHOTOREAL)
    seen: dict[str, int] = {}
    for name in PHOTOREAL:
        scene = make_scene(name, frames=24, height=36, width=64, seed=seed)
        for kind in _kinds_of_motion(scene):
            seen[kind] = seen.get(kind, 0) + 1
        for i in (0, 12, 23):  # the camera sees something moving in every part of the clip, and no pixel is empty
            assert scene.dynamic_mask(i).mean() > 0.002, f"seed {seed}: {name} frame {i} shows nothing moving"
            assert (scene.truth(i).object_index >= 0).all()
    for kind in ("person", "dog", "ball", "car"):
        assert seen.get(kind, 0) >= 2, f"seed {seed}: {kind} in {seen.get(kind, 0)} scenes"
    assert seen.get("cup", 0) + seen.get("phone", 0) >= 2  # carried with the camera


@pytest.fixture(scope="module")
def photoreal_clip(seed):
    """A tiny physical render with its truth, written to a Sintel folder."""
    clip = render_clip(make_scene("living", frames=5, height=36, width=64, seed=seed), spp=4)
    return clip


@pytest.fixture(scope="module")
def photoreal_folder(photoreal_clip, tmp_path_factory):
    return write_sintel_folder(photoreal_clip, tmp_path_factory.mktemp("living"), flow_gaps=(1, 2, 4))


def test_static_flow_files_agree_with_depth_and_cameras(photoreal_clip, photoreal_folder, seed):
    """On static pixels, the flow from the written depth and cameras (an independent unprojection and
    projection) equals the written flow to 0.01 px."""
    folder, checked = photoreal_folder, 0
    for i in range(photoreal_clip.frames - 1):
        def camera(k):
            K, cam_from_world = read_cam(folder / "camdata_left" / f"{frame_name(k)}.cam")
            full = np.eye(4)
            full[:3] = cam_from_world
            return torch.from_numpy(K), torch.from_numpy(np.linalg.inv(full))

        (K_i, pose_i), (K_j, pose_j) = camera(i), camera(i + 1)
        depth = read_dpt(folder / "depth" / f"{frame_name(i)}.dpt").astype(np.float64)
        flow = read_flo(folder / "flow" / f"{frame_name(i)}.flo")
        static = ~read_mask(folder / "occlusions" / f"{frame_name(i)}.png") & \
            ~read_mask(folder / "dynamic_mask" / f"{frame_name(i)}.png") & (depth < 80.0)
        uv, _ = project(unproject(torch.from_numpy(depth), K_i, pose_i), K_j, pose_j)
        target = pixel_grid(*depth.shape, dtype=torch.float64).numpy() + flow
        error = np.linalg.norm(uv.numpy() - target, axis=-1)[static]
        assert error.max() <= 0.01, f"seed {seed}, frame {i}: {error.max():.4f} px"
        checked += error.size
    assert checked > 1000, f"seed {seed}: only {checked} static pixels checked"


def test_surface_points_carried_forward_and_back_return_to_themselves(photoreal_clip, seed):
    """Frame i's surface points moved to frame j by their own object's motion, found again there by a ray
    cast through where they land, and moved back, project onto their own pixel centres (1e-4 px). Besides two
    fixed pairs, the frame where the moving objects cover most pixels goes to its neighbour, so that moving
    points are checked whatever the seed puts in view."""
    scene = photoreal_clip.scene
    covered = [int(scene.dynamic_mask(k).sum()) for k in range(scene.frames)]
    busiest = int(np.argmax(covered))
    pairs = ((0, 4), (3, 1), (busiest, busiest - 1 if busiest > 0 else 1))
    moving = 0
    for i, j in pairs:
        flow, visible = scene.flow(i, j)
        centres = scene.pixel_centres()
        hits = scene.cast(j, (centres + flow.reshape(-1, 2))[visible.ravel()])
        back = np.empty((len(hits.depth), 3))
        for index in np.unique(hits.object_index):
            sel = hits.object_index == index
            pose = scene.objects[index].trajectory.pose(i)
            back[sel] = hits.local_point[sel] @ pose[:3, :3].T + pose[:3, 3]
        cam = (back - scene.world_from_cam(i)[:3, 3]) @ scene.world_from_cam(i)[:3, :3]
        uv = (cam / cam[:, 2:]) @ scene.K.T
        error = np.linalg.norm(uv[:, :2] - centres[visible.ravel()], axis=1)
        assert visible.mean() > 0.5 and error.max() <= 1e-4, f"seed {seed}, {i}->{j}: {error.max():.2e} px"
        moving += int(scene.dynamic_mask(i).ravel()[visible.ravel()].sum())
    assert moving > 20, f"seed {seed}: {moving} moving points checked in {pairs}"


def test_the_renderers_geometry_is_the_ray_casts(photoreal_clip, seed):
    """Mitsuba's own camera rays through our pixel centres hit its own geometry at our z-depth: the camera
    model, the pose convention and every primitive's placement agree (relative 1e-4)."""
    from dynadepth.synthetic.render import MitsubaRenderer

    scene = photoreal_clip.scene
    renderer = MitsubaRenderer(scene, spp=1, denoise=False)
    for i in (0, scene.frames - 1):
        points = renderer.surface_points(i, scene.pixel_centres())
        cam = (points - scene.world_from_cam(i)[:3, 3]) @ scene.world_from_cam(i)[:3, :3]
        depth = scene.depth(i).ravel()
        near = depth < 80.0  # the sky dome and the sun are far, in float32 there
        relative = np.abs(cam[:, 2] - depth) / depth
        missed = int((~np.isfinite(relative)).sum())
        assert missed == 0, f"seed {seed}: the renderer missed {missed} rays"
        assert np.percentile(relative[near], 99.5) <= 1e-4, f"seed {seed}, frame {i}: {relative[near].max():.2e}"
        # the rare pixel whose centre grazes an edge may see the neighbouring surface in float32: a handful
        assert (relative[near] > 1e-4).mean() < 0.005, f"seed {seed}, frame {i}"


def test_a_physical_render_is_a_photo_of_its_scene(photoreal_clip, seed):
    """Lit, not flat: shading varies across one material, colours stay in range, frames differ as things move."""
    rgb = photoreal_clip.rgb
    assert rgb.dtype == np.float32 and rgb.min() >= 0.0 and rgb.max() <= 1.0
    assert 0.1 < rgb.mean() < 0.8, f"seed {seed}: exposure gives a mean of {rgb.mean():.2f}"
    assert np.abs(rgb[-1] - rgb[0]).mean() > 0.005
    assert photoreal_clip.render_info["renderer"] == "mitsuba"


def test_the_photoreal_suite_is_written_once_and_evaluated_like_any_sequence(tmp_path, seed):
    from dynadepth.evaluate.harness import EvalSettings, evaluate_all
    from dynadepth.synthetic.suite import SUITES, write_suite

    scenes = ("hallway", "park")
    folders = write_suite(tmp_path / "suite", seed=seed, frames=3, size=(24, 40), scenes=scenes, kind="photoreal")
    assert [f.name for f in folders] == list(scenes) and len(SUITES["photoreal"][0]) >= 8
    stamp = [(f / "meta.json").stat().st_mtime_ns for f in folders]
    write_suite(tmp_path / "suite", seed=seed, frames=3, size=(24, 40), scenes=scenes, kind="photoreal")
    assert [(f / "meta.json").stat().st_mtime_ns for f in folders] == stamp  # finished: not rendered again
    results = evaluate_all(folders, tmp_path / "eval", EvalSettings(methods=("prior",), flow="gt"))
    for name in scenes:
        scores = results["methods"]["prior"]["sequences"][name]
        assert "error" not in scores, f"seed {seed}: {scores}"
        assert 0.0 < scores["full"]["l1_rel"] < 1.0 and scores["field"]["tae"] is not None
