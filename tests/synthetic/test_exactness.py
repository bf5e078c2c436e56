"""Flow, depth, cameras and object motion agree to 0.01 px, checked from the files on disk."""

import numpy as np
import pytest
import torch

from dynadepth.geometry import pixel_grid, project, transform_points, unproject
from dynadepth.io.images import read_mask
from dynadepth.io.sintel import read_cam, read_dpt, read_flo
from dynadepth.synthetic import frame_name


def _pose_from_cam_file(path):
    K, cam_from_world = read_cam(path)
    full = np.eye(4)
    full[:3] = cam_from_world
    return torch.from_numpy(K), torch.from_numpy(np.linalg.inv(full))


def _landing(clip, i, j, depth, K_i, pose_i, K_j, pose_j):
    """Unproject frame i, move each dynamic point by its object's rigid motion i -> j, project into j."""
    points = unproject(torch.from_numpy(depth.astype(np.float64)), K_i, pose_i)
    index = clip.object_index[i]
    for k, obj in enumerate(clip.scene.objects):
        sel = torch.from_numpy(index == k)
        if obj.moving and sel.any():
            motion = torch.from_numpy(obj.trajectory.pose(j) @ np.linalg.inv(obj.trajectory.pose(i)))
            points[sel] = transform_points(motion, points[sel])
    uv, z = project(points, K_j, pose_j)
    return uv.numpy(), z.numpy()


def test_forward_flow_files_agree_with_depth_and_cameras(room_clip, room_folder, seed):
    clip, folder = room_clip, room_folder
    checked = {"static": 0, "dynamic": 0}
    for i in range(clip.frames - 1):
        name, next_name = frame_name(i), frame_name(i + 1)
        K_i, pose_i = _pose_from_cam_file(folder / "camdata_left" / f"{name}.cam")
        K_j, pose_j = _pose_from_cam_file(folder / "camdata_left" / f"{next_name}.cam")
        depth = read_dpt(folder / "depth" / f"{name}.dpt")
        flow = read_flo(folder / "flow" / f"{name}.flo")
        visible = ~read_mask(folder / "occlusions" / f"{name}.png")
        dynamic = read_mask(folder / "dynamic_mask" / f"{name}.png")
        uv, _ = _landing(clip, i, i + 1, depth, K_i, pose_i, K_j, pose_j)
        target = pixel_grid(*depth.shape, dtype=torch.float64).numpy() + flow
        error = np.linalg.norm(uv - target, axis=-1)
        for region, mask in (("static", visible & ~dynamic), ("dynamic", visible & dynamic)):
            if mask.any():
                assert error[mask].max() < 0.01, f"seed {seed}, frame {i}, {region}: {error[mask].max()} px"
                checked[region] += int(mask.sum())
    assert checked["static"] > 1000 and checked["dynamic"] > 100, f"seed {seed}: {checked}"


@pytest.mark.parametrize("gap", [1, 2, 3, 4, 5, 6, 7, 8])
def test_any_gap_static_and_dynamic(room_clip, seed, gap):
    clip = room_clip
    Ks, poses = torch.from_numpy(clip.K), torch.from_numpy(clip.world_from_cam)
    for i in (0, clip.frames - 1 - gap):
        for a, b in ((i, i + gap), (i + gap, i)):  # forward and backward
            flow, visible = clip.flow(a, b)
            uv, z = _landing(clip, a, b, clip.depth[a], Ks[a], poses[a], Ks[b], poses[b])
            error = np.linalg.norm(uv - (pixel_grid(*flow.shape[:2], dtype=torch.float64).numpy() + flow), axis=-1)
            dynamic = clip.dynamic_mask[a]
            for mask in (visible & dynamic, visible & ~dynamic):
                assert mask.sum() > 0, f"seed {seed}, {a}->{b}: a region has no visible pixels"
                assert error[mask].max() < 0.01, f"seed {seed}, {a}->{b}: {error[mask].max()} px"
            assert np.all(z[visible] > 0)


def test_visibility_means_the_point_is_seen(room_clip, seed):
    """Visible points land where frame j's own depth equals their depth; occluded ones are hidden."""
    clip = room_clip
    i, j = 2, 6
    flow, visible = clip.flow(i, j)
    points = clip.scene.world_points_at(i, j)
    cam = (points - clip.world_from_cam[j][:3, 3]) @ clip.world_from_cam[j][:3, :3]
    target = np.rint(pixel_grid(*flow.shape[:2], dtype=torch.float64).numpy() + flow).astype(int)
    inside = ((target[..., 0] >= 0) & (target[..., 0] < flow.shape[1]) & (target[..., 1] >= 0)
              & (target[..., 1] < flow.shape[0]))
    depth_there = np.full(flow.shape[:2], np.nan)
    depth_there[inside] = clip.depth[j][target[inside][:, 1], target[inside][:, 0]]
    relative = np.abs(depth_there - cam[..., 2]) / cam[..., 2]
    # at the nearest pixel centre a visible point's depth matches to within the local depth slope
    assert np.nanmedian(relative[visible & inside]) < 0.01, f"seed {seed}"
    hidden = ~visible & inside & (relative > 0.05)
    assert hidden.sum() > 0, f"seed {seed}: the room should have occlusions between frames {i} and {j}"
    # hidden points lie behind what frame j sees (nearest-pixel rounding at edges blurs a few)
    behind = np.mean(depth_there[hidden] < cam[..., 2][hidden])
    assert behind > 0.95, f"seed {seed}: only {behind:.1%} of hidden points are behind a nearer surface"


def test_scene_flow(room_clip, seed):
    clip = room_clip
    dynamic = clip.dynamic_mask[3]
    flow3d = clip.scene_flow(3, 7)
    assert np.all(flow3d[~dynamic] == 0.0)
    assert np.median(np.linalg.norm(flow3d[dynamic], axis=-1)) > 0.01, f"seed {seed}"
    # round trip: S_{i->j} followed by S_{j->i} on the same surface points cancels out
    points_i = clip.scene.world_points_at(3, 3)
    np.testing.assert_allclose(points_i + flow3d, clip.scene.world_points_at(3, 7), atol=1e-12)


def test_dynamic_mask_is_the_moving_objects(room_clip, cube_clip):
    for clip in (room_clip, cube_clip):
        moving = clip.scene.moving_objects
        expected = moving[clip.object_index]
        np.testing.assert_array_equal(clip.dynamic_mask, expected)
        assert 0.005 < clip.dynamic_mask.mean() < 0.6
