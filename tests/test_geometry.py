import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from dynadepth.geometry import (
    backward_warp,
    invert_pose,
    pixel_grid,
    pixels_to_grid,
    project,
    transform_points,
    unproject,
    unproject_points,
)

K = torch.tensor([[80.0, 0.0, 31.5], [0.0, 82.0, 23.5], [0.0, 0.0, 1.0]], dtype=torch.float64)


def random_pose(rng, batch=None) -> torch.Tensor:
    n = 1 if batch is None else batch
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = Rotation.from_rotvec(rng.normal(scale=0.3, size=(n, 3))).as_matrix()
    poses[:, :3, 3] = rng.normal(size=(n, 3))
    out = torch.from_numpy(poses)
    return out[0] if batch is None else out


class TestPixelGrid:
    def test_convention(self):
        grid = pixel_grid(3, 4)
        assert grid.shape == (3, 4, 2)
        assert grid[2, 1].tolist() == [1.0, 2.0]  # (u, v) = (column, row)

    def test_grid_sample_normalisation_pinned(self):
        """Pixel centre 0 -> -1, centre W-1 -> +1, and sampling a ramp returns the coordinate."""
        uv = torch.tensor([[0.0, 0.0], [63.0, 47.0]])
        torch.testing.assert_close(pixels_to_grid(uv, 48, 64), torch.tensor([[-1.0, -1.0], [1.0, 1.0]]))
        ramp = pixel_grid(48, 64, dtype=torch.float64).permute(2, 0, 1)[None]  # channel 0 = u, 1 = v
        points = torch.tensor([[[[2.5, 7.25], [40.0, 0.5]]]], dtype=torch.float64)
        sampled, valid = backward_warp(ramp, points)
        np.testing.assert_allclose(sampled[0, :, 0].T.numpy(), points[0, 0].numpy(), atol=1e-12)
        assert valid.all()


class TestProjectUnproject:
    def test_round_trip(self):
        rng = np.random.default_rng(0)
        pose = random_pose(rng)
        depth = torch.from_numpy(rng.uniform(0.5, 20.0, (48, 64)))
        points = unproject(depth, K, pose)
        uv, z = project(points, K, pose)
        torch.testing.assert_close(uv, pixel_grid(48, 64, dtype=torch.float64), atol=1e-9, rtol=0)
        torch.testing.assert_close(z, depth, atol=1e-9, rtol=0)

    def test_batched_matches_unbatched(self):
        rng = np.random.default_rng(1)
        poses = random_pose(rng, batch=3)
        depth = torch.from_numpy(rng.uniform(1.0, 5.0, (3, 6, 8)))
        batched = unproject(depth, K.expand(3, 3, 3), poses)
        for b in range(3):
            torch.testing.assert_close(batched[b], unproject(depth[b], K, poses[b]))

    def test_paper_formula(self):
        """X = R (D K^-1 x~) + t, written out by hand for one pixel."""
        rng = np.random.default_rng(2)
        pose = random_pose(rng)
        uv = torch.tensor([10.0, 3.0], dtype=torch.float64)
        depth = torch.tensor(4.0, dtype=torch.float64)
        expected = pose[:3, :3] @ (4.0 * torch.linalg.inv(K) @ torch.tensor([10.0, 3.0, 1.0], dtype=torch.float64))
        expected = expected + pose[:3, 3]
        torch.testing.assert_close(unproject_points(uv, depth, K, pose), expected)

    def test_gradcheck(self):
        rng = np.random.default_rng(3)
        pose = random_pose(rng).requires_grad_(True)
        depth = torch.from_numpy(rng.uniform(1.0, 5.0, (3, 4))).requires_grad_(True)
        intr = K.clone().requires_grad_(True)

        def fn(d, k, p):
            uv, z = project(unproject(d, k, p) + 0.1, k, p)
            return uv, z

        assert torch.autograd.gradcheck(fn, (depth, intr, pose), eps=1e-6, atol=1e-5)

    def test_behind_camera_is_negative_and_finite(self):
        uv, z = project(torch.tensor([[0.0, 0.0, -2.0], [0.0, 0.0, 0.0]], dtype=torch.float64), K,
                        torch.eye(4, dtype=torch.float64))
        assert z[0] < 0 and torch.isfinite(uv).all()


def test_invert_pose_and_transform():
    rng = np.random.default_rng(4)
    pose = random_pose(rng, batch=2)
    identity = pose @ invert_pose(pose)
    torch.testing.assert_close(identity, torch.eye(4, dtype=torch.float64).expand(2, 4, 4))
    points = torch.from_numpy(rng.normal(size=(2, 5, 3)))
    back = transform_points(invert_pose(pose), transform_points(pose, points))
    torch.testing.assert_close(back, points)


class TestBackwardWarp:
    def test_identity(self):
        image = torch.rand(2, 3, 10, 12)
        uv = pixel_grid(10, 12).expand(2, 10, 12, 2)
        out, valid = backward_warp(image, uv)
        torch.testing.assert_close(out, image)
        assert valid.all()

    def test_integer_shift_and_validity(self):
        image = torch.rand(1, 1, 10, 12, dtype=torch.float64)
        uv = pixel_grid(10, 12, dtype=torch.float64) + torch.tensor([2.0, 1.0], dtype=torch.float64)
        out, valid = backward_warp(image, uv[None])
        torch.testing.assert_close(out[0, 0, :-1, :-2], image[0, 0, 1:, 2:])
        assert not valid[0, -1, :].any() and not valid[0, :, -2:].any() and valid[0, :-1, :-2].all()


def test_geometry_reproduces_synthetic_flow(room_clip):
    """Flow from depth + poses + exact scene flow, through geometry.py, equals the generator's flow."""
    clip = room_clip
    for i, j in [(0, 1), (2, 7), (9, 3)]:
        depth = torch.from_numpy(clip.depth[i].astype(np.float64))
        points = unproject(depth, torch.from_numpy(clip.K[i]), torch.from_numpy(clip.world_from_cam[i]))
        moved = points + torch.from_numpy(clip.scene_flow(i, j))
        uv, _ = project(moved, torch.from_numpy(clip.K[j]), torch.from_numpy(clip.world_from_cam[j]))
        flow, visible = clip.flow(i, j)
        error = (uv - pixel_grid(*depth.shape, dtype=torch.float64)).numpy() - flow
        assert np.abs(error[visible]).max() < 0.01, f"frames {i}->{j}"


@pytest.mark.parametrize("shape", [(2, 3), (5,)])
def test_transform_points_unbatched_shapes(shape):
    pose = torch.eye(4, dtype=torch.float64)
    pose[:3, 3] = torch.tensor([1.0, 2.0, 3.0])
    points = torch.zeros(*shape, 3, dtype=torch.float64)
    out = transform_points(pose, points)
    assert out.shape == (*shape, 3) and torch.all(out == torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64))


def test_the_numpy_twins_agree_with_the_torch_functions(seed):
    """np_unproject / np_unproject_points / np_project / np_pixel_rays are the torch conventions in numpy."""
    from dynadepth.geometry import np_pixel_rays, np_project, np_unproject, np_unproject_points

    rng = np.random.default_rng(seed)
    K = np.array([[70.0 + 30 * rng.random(), 0.3, 31.5 + rng.random()], [0, 80.0, 23.0], [0, 0, 1]])
    pose = random_pose(rng).numpy().astype(np.float64)
    depth = 1.0 + 4.0 * rng.random((6, 9))
    world = np_unproject(depth, K, pose)
    torch_world = unproject(torch.from_numpy(depth), torch.from_numpy(K), torch.from_numpy(pose))
    np.testing.assert_allclose(world, torch_world.numpy(), rtol=1e-12, atol=1e-12)
    uv = rng.random((5, 2)) * [9, 6]
    z = 1.0 + rng.random(5)
    points = np_unproject_points(uv, z, K, pose)
    np.testing.assert_allclose(points, unproject_points(torch.from_numpy(uv), torch.from_numpy(z), torch.from_numpy(K),
                                                        torch.from_numpy(pose)).numpy(), rtol=1e-12, atol=1e-12)
    back, depth_back = np_project(points, K, pose)
    np.testing.assert_allclose(back, uv, atol=1e-9)  # a round trip returns the pixels and their depths
    np.testing.assert_allclose(depth_back, z, rtol=1e-12)
    rays = np_pixel_rays(uv, K)
    np.testing.assert_allclose(rays[:, 2], 1.0)  # unit camera z
    np.testing.assert_allclose((rays @ K.T)[:, :2], uv, atol=1e-9)


def test_resized_intrinsics_keep_pixel_centres_aligned():
    """A pixel's footprint maps onto the same scene ray at either resolution: the centre of the top-left
    pixel of a 2x downsampled image covers the corner 2x2 block, whose centre is (0.5, 0.5) at full size."""
    from dynadepth.geometry import np_pixel_rays, resize_intrinsics

    K = np.array([[100.0, 0, 63.5], [0, 100.0, 47.5], [0, 0, 1]])
    half = resize_intrinsics(K, 0.5, 0.5)
    np.testing.assert_allclose(np_pixel_rays(np.array([0.0, 0.0]), half), np_pixel_rays(np.array([0.5, 0.5]), K))
    np.testing.assert_allclose(half[[0, 1], [0, 1]], [50.0, 50.0])
    np.testing.assert_allclose(resize_intrinsics(half, 2, 2), K)
    from dynadepth.geometry import resize_pixels

    uv = np.array([[10.0, 7.0], [0.5, 0.5]])  # a pixel maps onto the same ray at the other resolution
    np.testing.assert_allclose(np_pixel_rays(resize_pixels(uv, 0.5, 0.5), half), np_pixel_rays(uv, K))
