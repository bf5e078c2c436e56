"""Camera refinement with flow tracks, against the synthetic room's exact poses, depth and flow."""

from __future__ import annotations

from itertools import pairwise

import numpy as np
import pytest

from dynadepth.prepare.cameras import from_reconstruction
from dynadepth.prepare.flow import save_pair
from dynadepth.prepare.refine import flow_tracks, refine_with_flow, triangulate, triangulation_angles

GAPS = (1, 2, 4)


def _rotation(axis_angle: np.ndarray) -> np.ndarray:
    angle = np.linalg.norm(axis_angle)
    if angle == 0:
        return np.eye(3)
    k = axis_angle / angle
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * Kx + (1 - np.cos(angle)) * Kx @ Kx


def _world_point(clip, i: int, x: int, y: int) -> np.ndarray:
    K, pose = clip.K[i], clip.world_from_cam[i]
    z = clip.depth[i][y, x]
    cam = np.array([(x - K[0, 2]) / K[0, 0] * z, (y - K[1, 2]) / K[1, 1] * z, z])
    return pose[:3, :3] @ cam + pose[:3, 3]


def _project(clip, i: int, X: np.ndarray) -> np.ndarray:
    cam_from_world = np.linalg.inv(clip.world_from_cam[i])
    c = cam_from_world[:3, :3] @ X + cam_from_world[:3, 3]
    K = clip.K[i]
    return np.array([K[0, 0] * c[0] / c[2] + K[0, 2], K[1, 1] * c[1] / c[2] + K[1, 2]]), c[2]


def _step_errors(world_from_cam: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Each neighbouring step's translation error relative to its length, after one global scale."""
    steps = np.array([np.linalg.solve(a, b)[:3, 3] for a, b in pairwise(world_from_cam)])
    true = np.array([np.linalg.solve(a, b)[:3, 3] for a, b in pairwise(truth)])
    s = np.linalg.norm(true, axis=1).sum() / np.linalg.norm(steps, axis=1).sum()
    return np.linalg.norm(s * steps - true, axis=1) / np.linalg.norm(true, axis=1)


@pytest.fixture(scope="module")
def flow_dir(room_video_clip, tmp_path_factory):
    clip = room_video_clip
    out = tmp_path_factory.mktemp("exact_flow")
    for k in GAPS:
        for i in range(clip.frames - k):
            save_pair(out, i, i + k, clip.flow(i, i + k)[0], clip.flow(i + k, i)[0])
    return out


def _jittered_model(clip, folder, rng, focal_factor: float = 1.0, sift_points: int = 20):
    """A COLMAP model of the clip whose poses are the true ones jittered (15% of a step, 0.3 degrees),
    with a few exactly observed static points standing in for COLMAP's SIFT tracks."""
    import pycolmap

    n = clip.frames
    h, w = clip.depth.shape[1:]
    K = clip.K[0]
    step = np.median(np.linalg.norm(np.diff(clip.world_from_cam[:, :3, 3], axis=0), axis=1))
    recon = pycolmap.Reconstruction()
    camera = pycolmap.Camera(model="SIMPLE_PINHOLE", width=w, height=h, camera_id=1,
                             params=[K[0, 0] * focal_factor, K[0, 2] + 0.5, K[1, 2] + 0.5])
    recon.add_camera_with_trivial_rig(camera)
    points = []
    while len(points) < sift_points:
        x, y = int(rng.integers(8, w - 8)), int(rng.integers(8, h - 8))
        if not clip.dynamic_mask[0][y, x]:
            points.append(_world_point(clip, 0, x, y))
    keypoints = [[] for _ in range(n)]
    tracks = []
    for X in points:
        elements = []
        for i in range(n):
            uv, z = _project(clip, i, X)
            if z > 0 and 0 <= uv[0] < w and 0 <= uv[1] < h:
                keypoints[i].append(uv + 0.5)
                elements.append((i, len(keypoints[i]) - 1))
        tracks.append((X, elements))
    for i in range(n):
        noise = np.eye(4)
        noise[:3, :3] = _rotation(rng.normal(0, np.radians(0.3) / np.sqrt(3), 3))
        noise[:3, 3] = rng.normal(0, 0.15 * step / np.sqrt(3), 3)
        cam_from_world = np.linalg.inv(clip.world_from_cam[i] @ noise)
        image = pycolmap.Image(name=f"frame_{i + 1:04d}.png", keypoints=np.array(keypoints[i]).reshape(-1, 2),
                               camera_id=1, image_id=i + 1)
        recon.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pycolmap.Rotation3d(cam_from_world[:3, :3]),
                                                                   cam_from_world[:3, 3]))
    for X, elements in tracks:
        track = pycolmap.Track()
        for i, k in elements:
            track.add_element(i + 1, k)
        recon.add_point3D(X, track)
    folder.mkdir(parents=True)
    recon.write_text(str(folder))
    return [f"frame_{i + 1:04d}" for i in range(n)]


def test_triangulation_recovers_points_seen_in_some_views_only():
    rng = np.random.default_rng(0)
    K = np.array([[200.0, 0, 100], [0, 200, 60], [0, 0, 1]])
    cam_from_world = np.repeat(np.eye(4)[None], 5, axis=0)
    for i in range(5):
        cam_from_world[i, :3, :3] = _rotation(rng.normal(0, 0.05, 3))
        cam_from_world[i, :3, 3] = [0.3 * i, 0.05 * i, 0]
    X = rng.uniform([-1, -1, 4], [1, 1, 8], (50, 3))
    frames = np.tile(np.arange(5), (50, 1))
    frames[::2, 3] = -1  # half the points miss a view
    frames[1::4, 0] = -1
    c = np.einsum("nij,tj->tni", cam_from_world[:, :3, :3], X) + cam_from_world[:, :3, 3]
    xy = (c[..., :2] / c[..., 2:]) * [K[0, 0], K[1, 1]] + K[:2, 2]
    xy[frames < 0] = 1e4  # what a missing view holds must not matter
    projections = np.einsum("ij,njk->nik", K, cam_from_world[:, :3])
    assert np.abs(triangulate(frames, xy, projections) - X).max() < 1e-6


def test_flow_tracks_follow_the_true_projections_and_avoid_moving_pixels(room_video_clip, flow_dir):
    clip = room_video_clip
    n, (h, w) = clip.frames, clip.depth.shape[1:]
    frames, xy = flow_tracks(flow_dir, n, (h, w), GAPS, clip.dynamic_mask, np.ones(n, bool), spacing=9)
    assert len(frames) > 100 * n  # 14 x 24 grid points a frame, most on static surfaces
    assert ((frames >= 0).sum(axis=1) >= 3).all()
    checked = 0
    for t in range(0, len(frames), 37):
        r, (x, y) = frames[t, 0], xy[t, 0].astype(int)
        assert not clip.dynamic_mask[r][y, x]
        X = _world_point(clip, r, x, y)
        for m in np.flatnonzero(frames[t, 1:] >= 0) + 1:
            j = frames[t, m]
            uv, _ = _project(clip, j, X)
            assert np.abs(uv - xy[t, m]).max() < 0.05  # the flow is stored as float16
            tx, ty = np.rint(xy[t, m]).astype(int)
            assert not clip.dynamic_mask[j][ty, tx]
            checked += 1
    assert checked > 200
    # a frame left out (unregistered) neither starts tracks nor appears in them
    usable = np.ones(n, bool)
    usable[5] = False
    frames, _ = flow_tracks(flow_dir, n, (h, w), GAPS, clip.dynamic_mask, usable, spacing=9)
    assert not (frames == 5).any()


def test_refinement_removes_pose_jitter_and_a_wrong_focal_length(room_video_clip, flow_dir, tmp_path):
    clip = room_video_clip
    rng = np.random.default_rng(1)
    names = _jittered_model(clip, tmp_path / "model", rng, focal_factor=1.04)
    import pycolmap

    before = from_reconstruction(pycolmap.Reconstruction(str(tmp_path / "model")), names, source="sfm")
    error_before = np.median(_step_errors(before.world_from_cam, clip.world_from_cam))
    refined, sift_ids = refine_with_flow(tmp_path / "model", names, flow_dir, clip.dynamic_mask, GAPS,
                                         refine_focal=True)
    assert len(sift_ids) == 20 and refined.num_points3D() > 1000
    after = from_reconstruction(refined, names, source="sfm")
    error_after = np.median(_step_errors(after.world_from_cam, clip.world_from_cam))
    assert error_before > 0.1
    assert error_after < 0.2 * error_before, (error_before, error_after)
    assert abs(after.K[0, 0, 0] / clip.K[0, 0, 0] - 1) < 0.01  # from 4% off


def test_stopping_at_the_function_tolerance_gives_the_adjustment_run_to_the_end(room_video_clip, flow_dir,
                                                                                 tmp_path, monkeypatch):
    """The adjustment stops once the cost falls by less than FUNCTION_TOLERANCE an iteration; run on until
    it stops changing at all (COLMAP's 0), the same jittered model ends at the same cameras."""
    from dynadepth.prepare import refine

    clip = room_video_clip
    names = _jittered_model(clip, tmp_path / "model", np.random.default_rng(1), focal_factor=1.04)
    results = {}
    for tolerance in (refine.FUNCTION_TOLERANCE, 0.0):
        monkeypatch.setattr(refine, "FUNCTION_TOLERANCE", tolerance)
        refined, _ = refine_with_flow(tmp_path / "model", names, flow_dir, clip.dynamic_mask, GAPS, refine_focal=True)
        results[tolerance] = from_reconstruction(refined, names, source="sfm")
    early, full = results.values()
    centres = full.world_from_cam[:, :3, 3]
    extent = np.linalg.norm(centres - centres.mean(axis=0), axis=1).max()
    # measured 0 to 1e-6 of the extent apart (at 1e-2: 2e-4)
    assert np.abs(early.world_from_cam[:, :3, 3] - centres).max() < 1e-5 * extent
    assert early.K[0, 0, 0] == pytest.approx(full.K[0, 0, 0], rel=1e-6)


def test_refinement_keeps_given_intrinsics(room_video_clip, flow_dir, tmp_path):
    clip = room_video_clip
    names = _jittered_model(clip, tmp_path / "model", np.random.default_rng(2), focal_factor=1.02)
    refined, _ = refine_with_flow(tmp_path / "model", names, flow_dir, clip.dynamic_mask, GAPS, refine_focal=False)
    assert next(iter(refined.cameras.values())).params[0] == pytest.approx(1.02 * clip.K[0, 0, 0], rel=1e-12)
    # Run again, the same poses to the last bit (Ceres on one thread; on several they differed at 1e-8).
    again, _ = refine_with_flow(tmp_path / "model", names, flow_dir, clip.dynamic_mask, GAPS, refine_focal=False)
    for image in refined.images.values():
        twin = again.image(image.image_id)
        assert np.array_equal(np.array(image.cam_from_world().matrix()), np.array(twin.cam_from_world().matrix()))


def test_the_pipeline_refines_sfm_poses_unless_told_not_to(room_video_clip, room_video_folder, tmp_path, seed):
    """Through the CLI on the clip's video (DIS flow, SfM): the refined poses' neighbouring steps are closer
    to the true ones than COLMAP's (measured at seeds 11-13: 2.3-3.8% vs 4.8-5.4% median step error)."""
    from dynadepth.cli import main
    from dynadepth.prepare.cameras import load_json

    clip = room_video_clip
    K = clip.K[0]
    args = ["run", str(room_video_folder / "video.mp4"), "--prior", f"folder:{room_video_folder / 'prior'}",
            "--intrinsics", f"{K[0, 0]},{K[1, 1]},{K[0, 2]},{K[1, 2]}",
            "--masks", str(room_video_folder / "dynamic_mask"), "--until", "cameras"]
    errors = {}
    for label, extra in (("refined", []), ("colmap", ["--no-camera-refinement"])):
        assert main([*args, "-o", str(tmp_path / label), *extra]) == 0
        cams = load_json(tmp_path / label / "sfm" / "cameras_raw.json")
        errors[label] = np.median(_step_errors(cams.world_from_cam, clip.world_from_cam))
    assert (tmp_path / "refined" / "sfm" / "model_sfm").is_dir()  # COLMAP's own model is kept beside
    import pycolmap

    written = pycolmap.Reconstruction(str(tmp_path / "refined" / "sfm" / "model"))
    assert written.num_points3D() > 1000
    assert max(p.error for p in written.points3D.values()) < 10  # no track left running off to infinity
    assert not (tmp_path / "colmap" / "sfm" / "model_sfm").exists()
    # The `sfm` prior's points: COLMAP's and the widely triangulated flow tracks', at the true depth up to
    # the reconstruction's one scale (the flow-track points as accurate as COLMAP's own).
    spreads, counts = {}, {}
    for folder in ("sparse", "sparse_tracks"):
        ratios = []
        for i in range(0, clip.frames, 4):
            data = np.load(tmp_path / "refined" / "sfm" / folder / f"frame_{i + 1:04d}.npz")
            u, v = (np.rint(data["uv"][:, k]).astype(int) for k in (0, 1))
            static = ~clip.dynamic_mask[i][v, u]
            ratios.append(data["depth"][static] / clip.depth[i][v, u][static])
        ratios = np.concatenate(ratios)
        spreads[folder] = np.median(np.abs(ratios / np.median(ratios) - 1))
        counts[folder] = len(ratios)
    assert counts["sparse_tracks"] > 3 * counts["sparse"], f"seed {seed}: {counts}"
    assert spreads["sparse_tracks"] < 0.03, f"seed {seed}: {spreads}"  # measured 1.8% (COLMAP 1.5%), seed 5
    assert errors["refined"] < errors["colmap"], f"seed {seed}: {errors}"


def test_triangulation_angle_is_the_widest_angle_between_the_rays():
    import pycolmap

    recon = pycolmap.Reconstruction()
    recon.add_camera_with_trivial_rig(pycolmap.Camera(model="SIMPLE_PINHOLE", width=100, height=100, camera_id=1,
                                                      params=[100.0, 50.0, 50.0]))
    for i, x in enumerate((0.0, 0.4, 1.0)):  # camera centres on the x axis, looking along +z
        image = pycolmap.Image(name=f"{i}.png", keypoints=np.array([[50.0, 50.0]]), camera_id=1, image_id=i + 1)
        recon.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pycolmap.Rotation3d(np.eye(3)), [-x, 0.0, 0.0]))
    track = pycolmap.Track()
    for i in range(3):
        track.add_element(i + 1, 0)
    point = recon.add_point3D(np.array([0.5, 0.0, 4.0]), track)
    # the outer two cameras, 0.5 either side of the point at depth 4: 2 atan(0.5 / 4)
    assert triangulation_angles(recon)[point] == pytest.approx(np.degrees(2 * np.arctan(0.5 / 4)), rel=1e-9)


def test_a_sift_point_lost_by_the_adjustment_is_dropped_not_fatal():
    # Ceres now and then sends one two-view point off to an absurd error (seen: 6.7e153 px, one of 541,
    # with the poses fine); the mean over the points would then discard a good refinement.
    from dynadepth.prepare.refine import SIFT_RUNAWAY, judge_sift_points

    errors = np.full(541, 0.2)
    errors[17] = 6.7e153
    lost, kept, mean = judge_sift_points(0.218, errors)
    assert kept and list(np.flatnonzero(lost)) == [17] and mean == pytest.approx(0.2)
    errors[18], errors[19] = np.nan, SIFT_RUNAWAY + 0.5  # three lost of 541: within 1%
    assert judge_sift_points(0.218, errors)[1]
    errors[20:23] = 50.0  # six: more than 1%
    lost, kept, _ = judge_sift_points(0.218, errors)
    assert not kept and lost.sum() == 6
    assert judge_sift_points(0.218, np.r_[np.full(19, 0.2), 1e9])[1]  # one of 20 lost: a single point may go
    # Nothing lost, but the points as a whole reproject worse: discarded (1.5 x 0.218 + 0.1 = 0.427).
    assert judge_sift_points(0.218, np.full(541, 0.42))[1]
    assert not judge_sift_points(0.218, np.full(541, 0.44))[1]
