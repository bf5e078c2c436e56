"""Exports of a finished workspace, checked by reading the files back independently."""

import json

import numpy as np
import pytest

from dynadepth.cli import main
from dynadepth.export import clean_depth_edges, projected_scene_flow
from dynadepth.io.atomic import save_npz
from dynadepth.io.images import read_png16, write_image
from dynadepth.prepare.cameras import Cameras
from dynadepth.prepare.priors import read_exr

F, H, W = 50.0, 12, 16


def _workspace(tmp_path, n=3):
    """A workspace with a fronto-parallel wall at depth 2 + i, a camera sliding along x, random colours."""
    rng = np.random.default_rng(0)
    K = np.array([[F, 0, (W - 1) / 2], [0, F, (H - 1) / 2], [0, 0, 1.0]])
    poses, names = [], [f"frame_{i + 1:04d}" for i in range(n)]
    for i, name in enumerate(names):
        pose = np.eye(4)
        pose[0, 3] = 0.1 * i
        poses.append(pose)
        write_image(tmp_path / "frames" / f"{name}.png", rng.integers(0, 256, (H, W, 3), dtype=np.uint8))
        save_npz(tmp_path / "depth" / f"{name}.npz", depth=np.full((H, W), 2.0 + i, np.float32))
        if i < n - 1:
            save_npz(tmp_path / "scene_flow" / f"{name}.npz",
                     scene_flow=np.broadcast_to(np.array([0.0, 0.05 * i, 0.0], np.float32), (H, W, 3)).copy())
    Cameras(np.repeat(K[None], n, 0), np.array(poses), names, W, H).save(tmp_path / "cameras.json")
    return tmp_path, names, K


def _read_ply(path):
    data = path.read_bytes()
    header, _, body = data.partition(b"end_header\n")
    lines = header.decode().splitlines()
    assert lines[1] == "format binary_little_endian 1.0"
    count = int(next(line for line in lines if line.startswith("element vertex")).split()[-1])
    dtype = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"), ("g", "u1"), ("b", "u1")])
    vertex = np.frombuffer(body, dtype, count=count)
    return np.stack([vertex["x"], vertex["y"], vertex["z"]], 1), np.stack([vertex["r"], vertex["g"], vertex["b"]], 1)


def test_every_depth_format_reads_back_to_the_workspace_depth(tmp_path):
    ws, names, _ = _workspace(tmp_path)
    assert main(["export", str(ws), "--format", "exr", "--format", "png16", "--format", "scene-flow"]) == 0
    unit = json.loads((ws / "out" / "depth_png16" / "scale.json").read_text())["depth_per_unit"]
    for i, name in enumerate(names):
        assert np.allclose(read_exr(ws / "out" / "depth_exr" / f"{name}.exr"), 2.0 + i)
        png = read_png16(ws / "out" / "depth_png16" / f"{name}.png").astype(np.float64) * unit
        assert np.abs(png - (2.0 + i)).max() <= unit / 2 + 1e-9
    flow = np.load(ws / "out" / "scene_flow.npz")
    assert flow["scene_flow"].shape == (2, H, W, 3) and np.allclose(flow["scene_flow"][1][..., 1], 0.05)
    assert list(flow["names"]) == names[:2]


def test_point_clouds_are_the_pixels_in_world_coordinates_with_their_colours(tmp_path):
    from dynadepth.io.images import read_image

    ws, _, K = _workspace(tmp_path)
    assert main(["export", str(ws), "--format", "ply"]) == 0
    points, colours = _read_ply(ws / "out" / "points" / "frame_0002.ply")
    assert len(points) == H * W
    # Frame 2: wall at z = 3, camera shifted 0.1 along x: pixel (u, v) lies at ((u - cx) 3 / f + 0.1, ...).
    v, u = np.divmod(np.arange(H * W), W)
    expected = np.stack([(u - K[0, 2]) * 3 / F + 0.1, (v - K[1, 2]) * 3 / F, np.full(H * W, 3.0)], 1)
    assert np.allclose(points, expected, atol=1e-5)
    assert np.array_equal(colours, read_image(ws / "frames" / "frame_0002.png").reshape(-1, 3))
    assert main(["export", str(ws), "--format", "ply", "--stride", "2", "-o", str(tmp_path / "half")]) == 0
    assert len(_read_ply(tmp_path / "half" / "points" / "frame_0001.ply")[0]) == (H // 2) * (W // 2)


def test_scene_flow_projects_to_the_image_motion_it_causes():
    K = np.array([[F, 0, (W - 1) / 2], [0, F, (H - 1) / 2], [0, 0, 1.0]])
    depth = np.full((H, W), 2.0)
    motion = projected_scene_flow(np.broadcast_to([0.1, 0.0, 0.0], (H, W, 3)), depth, K, np.eye(4))
    assert np.allclose(motion[..., 0], 0.1 * F / 2.0) and np.allclose(motion[..., 1], 0.0)  # 2.5 px


def test_clean_edges_turns_a_blurred_step_into_a_step_and_leaves_the_rest():
    width = 40
    x = np.arange(width, dtype=np.float64)
    # Foreground at 2 m (x < 20), background at 5 m, a 5-pixel linear ramp between (a blurred edge).
    row = np.interp(x, [17.5, 22.5], [2.0, 5.0])
    depth = np.tile(row, (10, 1))
    moving = np.tile(x < 20, (10, 1))
    clean = clean_depth_edges(depth, moving, radius=3)
    assert set(np.round(np.unique(clean), 9)) <= {2.0, 5.0}  # no depth left between the two surfaces
    step = np.argmax(clean[0] > 3.5)
    assert abs(step - 20) <= 1  # the step sits where the regions meet
    far = (x < 12) | (x > 28)
    assert np.array_equal(clean[:, far], depth[:, far])
    # A depth edge inside the static scene (nothing moving) is sharpened too.
    static = clean_depth_edges(depth, np.zeros_like(moving), radius=3)
    assert set(np.round(np.unique(static), 9)) <= {2.0, 5.0}
    # Without masks (what the CLI does): the same clean step, at the ramp's middle.
    alone = clean_depth_edges(depth, radius=3)
    assert set(np.round(np.unique(alone), 9)) <= {2.0, 5.0}
    assert abs(np.argmax(alone[0] > 3.5) - 20) <= 1
    assert np.array_equal(alone[:, far], depth[:, far])


def test_clean_edges_guided_by_the_frame_puts_the_step_on_the_colour_edge():
    """A network's blur is not centred on the outline: the frame's colours say where the object ends."""
    width = 40
    x = np.arange(width, dtype=np.float64)
    # The object (2 m) covers x < 20; its depth bleeds 5 px out and 2 in (a ramp over 18-25).
    depth = np.tile(np.interp(x, [17.5, 25.5], [2.0, 5.0]), (10, 1))
    rng = np.random.default_rng(0)
    image = np.where((x < 20)[None, :, None], [0.8, 0.3, 0.2], [0.2, 0.4, 0.7]) + rng.normal(0, 0.02, (10, width, 3))
    image = np.rint(np.clip(image, 0, 1) * 255).astype(np.uint8)
    guided = clean_depth_edges(depth, radius=3, image=image)
    assert set(np.round(np.unique(guided), 9)) <= {2.0, 5.0}
    assert np.array_equal(guided == 2.0, np.tile(x < 20, (10, 1)))  # exactly the object's pixels
    middle = clean_depth_edges(depth, radius=3)  # without the frame: the ramp's middle, 1-2 px off
    assert np.argmax(middle[0] > 3.5) in (21, 22)
    far = (x < 10) | (x > 30)
    assert np.array_equal(guided[:, far], depth[:, far])
    # A frame of one colour leaves distance alone to decide: the same step as without it.
    flat = clean_depth_edges(depth, radius=3, image=np.full((10, width), 0.5))
    assert np.argmax(flat[0] > 3.5) == np.argmax(middle[0] > 3.5)
    with pytest.raises(ValueError, match="40x9 for a depth map of 40x10"):
        clean_depth_edges(depth, image=image[:9])


def test_clean_edges_leaves_smooth_slanted_surfaces_alone():
    """A floor seen at a grazing angle changes depth fast but smoothly: it is no edge."""
    rows = np.arange(60, dtype=np.float64)[:, None]
    K_fy, horizon, height = 100.0, -12.0, 1.5  # a ground plane: z = fy * h / (v - horizon)
    depth = np.tile(K_fy * height / (rows - horizon), (1, 30))
    assert np.abs(np.diff(np.log(depth), axis=0)).max() > 0.075  # up to 8% per pixel near the horizon
    assert np.array_equal(clean_depth_edges(depth), depth)


def test_exporting_an_unfinished_workspace_says_what_to_do(tmp_path, capsys):
    assert main(["export", str(tmp_path), "--format", "exr"]) == 2
    assert "dynadepth run" in capsys.readouterr().err
    with pytest.raises(ValueError, match="colmap, tum or json"):
        from dynadepth.cli import build_parser
        from dynadepth.cli.results import cmd_export

        cmd_export(build_parser().parse_args(["export", "cameras", str(tmp_path), "--format", "exr"]))
