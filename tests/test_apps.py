"""Editing effects, checked against closed-form geometry."""

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dynadepth.apps.insert import InsertedObject, composite, flicker, insert, render, visibility_agreement
from dynadepth.apps.keyframes import interpolate
from dynadepth.apps.light import PointLight, relight, shadowed
from dynadepth.apps.segment import Proxy, load_proxies, segment
from dynadepth.export import Results, load_results, world_points

F = 50.0


def _K(height, width):
    return np.array([[F, 0, (width - 1) / 2], [0, F, (height - 1) / 2], [0, 0, 1.0]])


def test_a_known_box_covers_the_pixels_its_front_face_projects_to():
    height, width = 40, 48
    K = _K(height, width)
    box = InsertedObject("box", (0.5, 0.5, 0.5), [{"frame": 0, "position": [0, 0, 4.0]}])
    z, colour = render(box, 0, K, np.eye(4), (height, width))
    ys, xs = np.mgrid[0:height, 0:width]
    # Rays x / z = (u - cx) / f reach the front face z = 3.5 inside |x|, |y| <= 0.5 (the sides are hidden).
    front = (np.abs(xs - K[0, 2]) / F <= 0.5 / 3.5) & (np.abs(ys - K[1, 2]) / F <= 0.5 / 3.5)
    assert np.array_equal(np.isfinite(z), front)
    assert np.allclose(z[front], 3.5)
    assert colour[front].min() > 0 and colour[~front].max() == 0


def test_the_depth_test_hides_the_object_behind_nearer_scene_parts_and_the_trajectory_moves_it():
    height, width = 40, 48
    K = _K(height, width)
    box = InsertedObject("box", (0.5, 0.5, 0.5), [{"frame": 0, "position": [0, 0, 4.0]},
                                                  {"frame": 2, "position": [1.0, 0, 4.0]}])
    xs = np.mgrid[0:height, 0:width][1]
    scene = np.where(xs <= K[0, 2], 3.0, 5.0)  # a person at 3 m on the left, a wall at 5 m
    z, colour = render(box, 0, K, np.eye(4), (height, width))
    image = np.full((height, width, 3), 100, np.uint8)
    out, visible = composite(image, scene, z, colour)
    assert np.array_equal(visible, np.isfinite(z) & (xs > K[0, 2]))
    assert np.array_equal(out[~visible], image[~visible])
    # Halfway between the keyframes the box is at x = 0.5: its footprint's centre moves 0.5 f / 3.5 px.
    z1, _ = render(box, 1, K, np.eye(4), (height, width))
    shift = xs[np.isfinite(z1)].mean() - xs[np.isfinite(z)].mean()
    assert shift == pytest.approx(0.5 * F / 3.5, abs=0.6)


def test_visibility_agreement_and_flicker_count_what_they_say():
    coverage = np.ones((3, 1, 4), bool)
    reference = np.zeros((3, 1, 4), bool)
    visible = reference.copy()
    visible[1, 0, :2] = True  # two pixels pop out in the middle frame only
    assert visibility_agreement(visible, reference, coverage) == pytest.approx(10 / 12)
    # Flips 0->1 and 1->0 for those two pixels over the 2 frame pairs x 4 pixels.
    assert flicker(visible, reference, coverage) == pytest.approx(4 / 8)
    assert flicker(reference, reference, coverage) == 0.0


def _results(depth, height, width):
    n = len(depth)
    return Results([f"frame_{i + 1:04d}" for i in range(n)], np.full((n, height, width, 3), 128, np.uint8),
                   depth.astype(np.float32), np.repeat(_K(height, width)[None], n, 0),
                   np.repeat(np.eye(4)[None], n, 0), None)


def test_box_and_plane_proxies_segment_exactly_the_points_they_hold(tmp_path):
    height, width = 30, 40
    depth = np.full((2, height, width), 4.0)
    depth[:, 10:20, 12:24] = 2.0  # an object at 2 m in front of a wall at 4 m
    results = _results(depth, height, width)
    points = world_points(depth[0], results.K[0], np.eye(4))[10:20, 12:24]
    centre = (points.min((0, 1)) + points.max((0, 1))) / 2
    spec = {"proxies": [
        {"name": "object", "kind": "box",
         "keyframes": [{"frame": 0, "position": centre.tolist(),
                        "size": (points.max((0, 1)) - points.min((0, 1)) + 0.02).tolist()}]},
        {"name": "wall", "kind": "plane", "thickness": 0.05,
         "keyframes": [{"frame": 0, "position": [0, 0, 4.0], "normal": [0, 0, 1]}]}]}
    (tmp_path / "proxies.json").write_text(json.dumps(spec))
    proxies = load_proxies(tmp_path / "proxies.json")
    labels = segment(results, proxies)
    expected = np.where(depth == 2.0, 0, 1)
    assert np.array_equal(labels, expected)
    with pytest.raises(ValueError, match="kind"):
        Proxy("bad", "cone", [{"frame": 0, "position": [0, 0, 0]}]).contains(points, 0)

    # A network's depth blurs the object's outline: in-between depths fall in neither proxy (made
    # looser here, +-0.3 m in depth, as a user draws them around an imperfect depth).
    from scipy.ndimage import gaussian_filter

    from dynadepth.export import clean_results

    spec["proxies"][0]["keyframes"][0]["size"][2] += 0.6
    spec["proxies"][1]["thickness"] = 0.6
    (tmp_path / "loose.json").write_text(json.dumps(spec))
    loose = load_proxies(tmp_path / "loose.json")
    blurred = np.stack([1.0 / gaussian_filter(1.0 / d, 1.5) for d in depth])
    raw = segment(_results(blurred, height, width), loose)
    cleaned = segment(clean_results(_results(blurred, height, width)), loose)
    raw_wrong, cleaned_wrong = (raw != expected).sum(), (cleaned != expected).sum()
    assert raw_wrong > 2 * 2 * (10 + 12)  # about a ring of the outline, in each of the two frames
    assert cleaned_wrong < 0.25 * raw_wrong, (raw_wrong, cleaned_wrong)
    # With the object a colour of its own in the frames, the clean-up puts the step on the outline.
    coloured = _results(blurred, height, width)
    coloured.images[:, 10:20, 12:24] = (200, 60, 40)
    guided_wrong = (segment(clean_results(coloured), loose) != expected).sum()
    assert guided_wrong <= 0.05 * raw_wrong, (raw_wrong, guided_wrong)


def test_keyframes_interpolate_and_hold():
    keys = [{"frame": 2, "position": [0, 0, 0]}, {"frame": 6, "position": [4, 0, 8]}]
    assert np.allclose(interpolate(keys, "position", 4), [2, 0, 4])
    assert np.allclose(interpolate(keys, "position", 0), [0, 0, 0]) and np.allclose(interpolate(keys, "position", 9),
                                                                                   [4, 0, 8])
    spin = [{"frame": 0, "rotation": [0, 0, 0]}, {"frame": 2, "rotation": [0, 1.0, 0]}]
    assert np.allclose(interpolate(spin, "rotation", 1), [0, 0.5, 0])


def test_a_light_shades_a_plane_by_the_inverse_square_law_and_its_angle():
    height, width = 20, 30
    K = _K(height, width)
    depth = np.full((height, width), 2.0)
    image = np.full((height, width, 3), 200, np.uint8)
    light = PointLight([{"frame": 0, "position": [0, 0, 1.0]}], color=(1.0, 1.0, 1.0), intensity=0.2)
    out = relight(image, depth, K, np.eye(4), light, 0, ambient=0.0)
    X = world_points(depth, K, np.eye(4))
    to_light = np.array([0, 0, 1.0]) - X
    d = np.linalg.norm(to_light, axis=-1)
    expected = 200 / 255 * 0.2 * (-to_light[..., 2] / d) / d**2  # n = (0, 0, -1) faces the camera and the light
    assert np.abs(out[..., 0] / 255 - np.clip(expected, 0, 1)).max() <= 1 / 255 + 1e-9
    assert out[height // 2, width // 2, 0] > out[0, 0, 0]  # brightest where the light is nearest


def test_ray_marched_shadows_cover_the_true_shadow_and_nothing_on_the_lit_side():
    height, width = 64, 160
    K = _K(height, width)
    depth = np.full((height, width), 2.0)
    ys, xs = np.mgrid[0:height, 0:width]
    plate = (np.abs(xs - K[0, 2]) <= 0.2 * F) & (np.abs(ys - K[1, 2]) <= 0.2 * F)
    depth[plate] = 1.0  # a plate at 1 m, 0.4 m wide, in front of a wall at 2 m
    light = np.array([1.0, 0.0, 0.5])
    X = world_points(depth, K, np.eye(4))
    shadow = shadowed(X, depth, K, np.eye(4), light, samples=256)
    # The segment from a wall point to the light crosses z = 1 at s = 2/3: inside the plate there.
    crossing = X + (2 / 3) * (light - X)
    true_shadow = ~plate & (np.abs(crossing[..., 0]) <= 0.2) & (np.abs(crossing[..., 1]) <= 0.2)
    well_inside = ~plate & (np.abs(crossing[..., 0]) <= 0.08) & (np.abs(crossing[..., 1]) <= 0.08)
    # Where the segment passes well inside the plate the point is found shadowed (at the plate's rim the
    # march's 5% depth margin and its rounding to pixels decide), and the found shadow is mostly true.
    assert well_inside.sum() > 50 and shadow[well_inside].all()
    # A depth map cannot tell that the plate is thin: it shadows every point whose segment to the light
    # passes behind the plate (its frustum beyond 1 m), and only those.
    s_ = np.linspace(0, 1, 400)[:, None, None, None]
    samples = X[None] + s_ * (light - X)[None]
    behind = (samples[..., 2] > 1.0) & (np.abs(samples[..., 0] / samples[..., 2]) <= 0.2) & \
        (np.abs(samples[..., 1] / samples[..., 2]) <= 0.2)
    assert not (shadow & ~plate & ~behind.any(axis=0)).any()
    assert true_shadow.sum() > 50
    assert not shadow[:, xs[0] > K[0, 2] + 0.25 * F].any()  # the side towards the light is lit
    assert not shadow[plate].any()


def test_insertion_with_ground_truth_depth_agrees_with_itself_and_not_with_a_wrong_depth():
    height, width = 30, 40
    depth = np.full((3, height, width), 4.0)
    depth[:, :, :20] = 2.0  # left half near
    results = _results(depth, height, width)
    sphere = InsertedObject("sphere", (0.4,), [{"frame": 0, "position": [0, 0, 3.0]}])
    truth = insert(results, sphere)
    wrong = insert(results, sphere, depth=np.full_like(depth, 4.0))
    assert visibility_agreement(truth["visible"], truth["visible"], truth["coverage"]) == 1.0
    agreement = visibility_agreement(wrong["visible"], truth["visible"], truth["coverage"])
    assert 0.3 < agreement < 0.7  # the wrong depth shows the half of the sphere that the near half hides


def test_overlapping_proxies_give_each_point_to_the_one_that_holds_it_most_deeply():
    height, width = 10, 10
    results = _results(np.full((1, height, width), 2.0), height, width)
    X = world_points(results.depth[0], results.K[0], np.eye(4))
    big = Proxy("big", "box", [{"frame": 0, "position": [0, 0, 2.0], "size": [10, 10, 1.0]}])
    small = Proxy("small", "box", [{"frame": 0, "position": [X[5, 5, 0], X[5, 5, 1], 2.0], "size": [0.05, 0.05, 1.0]}])
    labels = segment(results, [big, small])[0]
    assert labels[5, 5] == 1 and (labels == 1).sum() == 1  # the small box's one pixel, though 'big' is first
    assert (labels == 0).sum() == height * width - 1


def test_a_box_fitted_to_a_spheres_visible_surface_holds_the_whole_sphere():
    from dynadepth.apps.segment import fit_box

    rng = np.random.default_rng(0)
    centre, radius = np.array([0.4, -0.2, 3.0]), 0.5
    # The hemisphere a camera at the origin sees (normals towards it), the only points one view gives.
    normals = rng.normal(size=(4000, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    seen = normals @ (centre / np.linalg.norm(centre)) < 0
    surface = centre + radius * normals[seen]
    box = fit_box(surface, np.zeros(3), np.array([1.0, 0, 0]), margin=0.1, depth_margin=0.05)
    proxy = Proxy("sphere", "box", [{"frame": 0, **box}])
    inside = rng.uniform(-1, 1, size=(20000, 3))
    inside = centre + radius * inside[np.linalg.norm(inside, axis=1) <= 1]
    assert proxy.contains(inside, 0).all()  # the hidden back half too: the box is as deep as it is wide
    size = np.array(box["size"])
    # Across: the silhouette (2r) grown by 10% per side; along: as deep as it is narrow, and 5% of the
    # distance (to the seen points' median) beyond both ends.
    assert size[:2] == pytest.approx([2 * radius * 1.2] * 2, rel=0.01)
    assert size[2] == pytest.approx(min(size[:2]) + 2 * 0.05 * np.linalg.norm(np.median(surface, axis=0)), rel=1e-6)
    # Not much more than the sphere: a point 0.1 r beyond a face is out.
    axes = Rotation.from_rotvec(box["rotation"]).as_matrix()
    for axis, half in zip(axes.T, size / 2, strict=True):
        for sign in (-1, 1):
            assert not proxy.contains(np.asarray(box["position"]) + sign * (half + 0.1 * radius) * axis, 0)
    assert axes[:, 2] @ (centre / np.linalg.norm(centre)) > 0.999  # its depth axis along the camera ray


def _moving_square(n, height, width, flicker_scale=1.0):
    """A 12 x 12 px square at 2 m crossing a wall at 5 m, 1 px per frame; its depth scaled on odd frames."""
    depth = np.full((n, height, width), 5.0)
    masks = np.zeros((n, height, width), bool)
    for i in range(n):
        masks[i, 10:22, 5 + i:17 + i] = True
        depth[i][masks[i]] = 2.0 * (flicker_scale if i % 2 else 1.0)
    return depth, masks


def test_boxes_fitted_on_keyframes_carry_the_segmentation_between_them_when_the_depth_is_consistent():
    from dynadepth.apps.segment import fit_box_proxies

    n, height, width = 9, 32, 40
    depth, masks = _moving_square(n, height, width)
    results = _results(depth, height, width)
    keys = (0, 4, 8)
    proxies = fit_box_proxies(results, {"square": {t: masks[t] for t in keys}})
    labels = segment(results, proxies)
    between = [1, 2, 3, 5, 6, 7]
    iou = (labels[between] == 0)[masks[between]].sum() / ((labels[between] == 0) | masks[between]).sum()
    assert iou > 0.97, iou  # a straight path is interpolated between keyframes; the wall is far behind
    # A depth that puts the square 40% farther on every other frame (a flickering single-frame prior):
    # the keyframes' boxes no longer hold it there.
    flickering, _ = _moving_square(n, height, width, flicker_scale=1.4)
    results = _results(flickering, height, width)
    labels = segment(results, fit_box_proxies(results, {"square": {t: masks[t] for t in keys}}))
    odd = [1, 3, 5, 7]
    assert (labels[odd] == 0)[masks[odd]].mean() < 0.05
    with pytest.raises(ValueError, match="no keyframe mask"):
        fit_box_proxies(results, {"square": {0: np.zeros((height, width), bool)}})


def test_keyframe_masks_are_read_by_frame_name_or_index_and_bad_names_are_refused(tmp_path):
    import cv2

    from dynadepth.apps.segment import read_keyframe_masks
    from dynadepth.io.errors import FormatError

    names = [f"frame_{i + 1:04d}" for i in range(6)]
    mask = np.zeros((16, 20), np.uint8)
    mask[4:8, 5:10] = 255
    (tmp_path / "masks" / "dog").mkdir(parents=True)
    cv2.imwrite(str(tmp_path / "masks" / "dog" / "frame_0003.png"), mask)
    cv2.imwrite(str(tmp_path / "masks" / "dog" / "5.png"), cv2.resize(mask, (40, 32), interpolation=cv2.INTER_NEAREST))
    read = read_keyframe_masks(tmp_path / "masks", names, (16, 20))
    assert sorted(read["dog"]) == [2, 5]
    assert np.array_equal(read["dog"][2], mask > 0) and np.array_equal(read["dog"][5], mask > 0)  # resized back
    cv2.imwrite(str(tmp_path / "masks" / "dog" / "frame_0099.png"), mask)
    with pytest.raises(FormatError, match=r"frame_0099\.png: names no frame"):
        read_keyframe_masks(tmp_path / "masks", names, (16, 20))
    with pytest.raises(FileNotFoundError, match="no such folder"):
        read_keyframe_masks(tmp_path / "nothing", names, (16, 20))


@pytest.mark.needs("yaml")
def test_segment_from_keyframe_masks_through_the_cli_follows_the_moving_objects(truth_workspace, room_clip, seed):
    import cv2

    from dynadepth.cli import main

    clip, ws = room_clip, truth_workspace
    names = [f"frame_{i + 1:04d}" for i in range(clip.frames)]
    keys = [0, 4, 8, clip.frames - 1]
    # The moving objects in view on every keyframe (at 48 x 80 one may be off-screen or a few pixels).
    moving = [k for k, o in enumerate(clip.scene.objects)
              if o.moving and all((clip.object_index[t] == k).sum() >= 30 for t in keys)]
    assert moving, f"seed {seed}: no moving object in view"
    masks = ws / "keyframe_masks"
    for k in moving:
        (masks / f"object_{k}").mkdir(parents=True)
        for t in keys:
            mask = (clip.object_index[t] == k).astype(np.uint8) * 255
            cv2.imwrite(str(masks / f"object_{k}" / f"{names[t]}.png"), mask)
    out = ws / "out" / "segment_fitted"
    assert main(["apps", "segment", str(ws), "--keyframe-masks", str(masks), "-o", str(out)]) == 0
    labels = np.load(out / "labels.npz")["labels"]
    truth = np.isin(clip.object_index, moving)
    between = [t for t in range(clip.frames) if t not in keys]
    inside = labels[between] >= 0
    iou = (inside & truth[between]).sum() / (inside | truth[between]).sum()
    assert iou > 0.9, f"seed {seed}: IoU {iou:.3f} between keyframes with the exact depth"
    # The fitted proxies are written for editing, and reading them back gives the same segmentation.
    proxies = load_proxies(out / "proxies.yaml")
    assert [p.name for p in proxies] == [f"object_{k}" for k in moving]
    assert all([key["frame"] for key in p.keyframes] == keys for p in proxies)
    assert np.array_equal(segment(load_results(ws), proxies), labels)
