import logging

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dynadepth.io.errors import FormatError
from dynadepth.prepare.cameras import (
    Cameras,
    export,
    fill_unregistered,
    load_colmap,
    load_json,
    load_tum,
    registered_range,
    trajectory_errors,
)


def _trajectory(n=8, seed=0):
    rng = np.random.default_rng(seed)
    poses = np.repeat(np.eye(4)[None], n, axis=0)
    poses[:, :3, :3] = Rotation.from_rotvec(rng.normal(0, 0.2, (n, 3))).as_matrix()
    poses[:, :3, 3] = np.cumsum(rng.normal(0, 0.3, (n, 3)), axis=0)
    K = np.array([[200.0, 0, 63.5], [0, 210.0, 47.5], [0, 0, 1]])
    return Cameras(np.repeat(K[None], n, axis=0), poses, [f"frame_{i + 1:04d}" for i in range(n)], 128, 96)


@pytest.mark.parametrize("fmt", ["json", "colmap", "tum"])
def test_exported_cameras_read_back_equal(tmp_path, fmt):
    cams = _trajectory()
    out = export(cams, fmt, tmp_path / {"json": "c.json", "colmap": "colmap", "tum": "c.txt"}[fmt])
    if fmt == "json":
        back = load_json(out)
    elif fmt == "colmap":
        back = load_colmap(out, cams.names)
    else:
        back = load_tum(out, cams.names, list(range(len(cams))), cams.K[0], (96, 128))
    np.testing.assert_allclose(back.world_from_cam, cams.world_from_cam, atol=1e-7)
    np.testing.assert_allclose(back.K, cams.K, atol=1e-7)


def test_colmap_files_carry_colmap_s_pixel_convention(tmp_path):
    """COLMAP puts the image centre of a W x H image at (W / 2, H / 2), dynadepth at ((W - 1) / 2, (H - 1) / 2):
    the exported principal point is the image centre in COLMAP's terms, and reads back as ours."""
    cams = _trajectory(2)  # 128 x 96, principal point (63.5, 47.5): the centre
    out = export(cams, "colmap", tmp_path / "colmap")
    line = next(li for li in (out / "cameras.txt").read_text().splitlines() if li and not li.startswith("#"))
    fx, fy, cx, cy = (float(v) for v in line.split()[4:8])
    assert (cx, cy) == (64.0, 48.0) and (fx, fy) == (200.0, 210.0)


def test_resized_intrinsics_keep_the_pixel_centre_convention():
    cams = _trajectory(2)
    half = cams.resized(48, 64)
    # The top-left half-size pixel covers full-size pixels 0 and 1: its centre is full-size (0.5, 0.5).
    ray = np.linalg.inv(cams.K[0]) @ np.array([0.5, 0.5, 1.0])
    uv = half.K[0] @ ray
    np.testing.assert_allclose(uv[:2] / uv[2], [0.0, 0.0], atol=1e-9)


def test_unregistered_frames_are_interpolated_in_the_middle_and_trimmed_at_the_ends():
    cams = _trajectory(8)
    truth = cams.world_from_cam.copy()
    cams.registered = np.array([False, True, True, False, True, True, True, False])
    filled = fill_unregistered(cams)
    assert registered_range(filled) == (1, 7)
    mid = filled.world_from_cam[3]
    np.testing.assert_allclose(mid[:3, 3], (truth[2, :3, 3] + truth[4, :3, 3]) / 2, atol=1e-9)
    halfway = Rotation.from_matrix(truth[2, :3, :3]) * Rotation.from_rotvec(
        (Rotation.from_matrix(truth[2, :3, :3]).inv() * Rotation.from_matrix(truth[4, :3, :3])).as_rotvec() / 2)
    np.testing.assert_allclose(mid[:3, :3], halfway.as_matrix(), atol=1e-9)


def test_trajectory_errors_ignore_a_similarity_and_see_a_perturbation():
    cams = _trajectory(10)
    R = Rotation.from_rotvec([0.3, -0.2, 0.5]).as_matrix()
    moved = cams.world_from_cam.copy()
    moved[:, :3, :3] = R @ moved[:, :3, :3]
    moved[:, :3, 3] = 2.5 * (R @ moved[:, :3, 3].T).T + [1, 2, 3]
    e = trajectory_errors(moved, cams.world_from_cam)
    assert e["ate_rmse"] < 1e-9 and e["rotation_error_deg_max"] < 1e-6 and e["scale"] == pytest.approx(0.4)
    moved[4, :3, 3] += 0.5
    assert trajectory_errors(moved, cams.world_from_cam)["ate_rmse"] > 0.01


def test_tum_needs_intrinsics_and_eight_fields(tmp_path):
    path = tmp_path / "t.txt"
    path.write_text("1.0 0 0 0 0 0 0 1\n2.0 0 0 0 0 0 1\n")
    with pytest.raises(ValueError, match="`intrinsics="):
        load_tum(path, ["a", "b"], [1.0, 2.0], None, (10, 10))
    with pytest.raises(FormatError, match="line 2 has 7 fields"):
        load_tum(path, ["a", "b"], [1.0, 2.0], np.eye(3), (10, 10))


@pytest.mark.needs("evo")
def test_the_trajectory_error_is_the_standard_one(seed):
    """Against evo's APE (translation part, Sim(3) Umeyama alignment with scale), on a noisy trajectory."""
    from evo.core import metrics
    from evo.core.trajectory import PoseTrajectory3D
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    n = 30
    truth = np.tile(np.eye(4), (n, 1, 1))
    truth[:, :3, :3] = Rotation.from_rotvec(rng.normal(0, 0.2, (n, 3))).as_matrix()
    truth[:, :3, 3] = np.cumsum(rng.normal(0, 0.3, (n, 3)), axis=0)
    R_sim, s_sim, t_sim = Rotation.from_rotvec(rng.normal(0, 1, 3)).as_matrix(), 2.5, rng.normal(0, 5, 3)
    estimate = truth.copy()  # a similarity of the truth, with noisy centres
    estimate[:, :3, :3] = R_sim @ truth[:, :3, :3]
    estimate[:, :3, 3] = s_sim * truth[:, :3, 3] @ R_sim.T + t_sim + rng.normal(0, 0.05, (n, 3))

    ours = trajectory_errors(estimate, truth)
    ref, est = (PoseTrajectory3D(poses_se3=list(p), timestamps=np.arange(n, dtype=float)) for p in (truth, estimate))
    est.align(ref, correct_scale=True)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    assert ours["ate_rmse"] == pytest.approx(ape.get_statistic(metrics.StatisticsType.rmse), rel=1e-6), f"seed {seed}"
    assert ours["ate_rmse"] > 0.02  # the noise shows
    assert ours["scale"] == pytest.approx(1 / 2.5, rel=0.05)


def test_a_tum_trajectory_is_matched_by_time_and_frames_without_a_pose_are_named(tmp_path, caplog):
    cams = _trajectory()
    n = len(cams)
    times = [i / 30 for i in range(n)]
    # the same number of poses as frames, but one before the clip and none for frame 3: matched by position,
    # every frame from 3 on would get its predecessor's pose
    rows = [(-1 / 30, cams.world_from_cam[0])] + [(t + 0.004, cams.world_from_cam[i]) for i, t in enumerate(times)
                                                   if i != 3]
    lines = []
    for t, pose in rows:
        q = Rotation.from_matrix(pose[:3, :3]).as_quat()
        lines.append(" ".join(f"{v:.9f}" for v in (t, *pose[:3, 3], *q)))
    path = tmp_path / "groundtruth.txt"
    path.write_text("\n".join(lines) + "\n")
    assert len(rows) == n
    caplog.set_level(logging.WARNING)
    back = load_tum(path, cams.names, times, cams.K[0], (96, 128))
    keep = [i for i in range(n) if i != 3]
    np.testing.assert_allclose(back.world_from_cam[keep], cams.world_from_cam[keep], atol=1e-7)
    assert list(np.flatnonzero(~back.registered)) == [3] and cams.names[3] in caplog.text
    between = 0.5 * (cams.world_from_cam[2, :3, 3] + cams.world_from_cam[4, :3, 3])
    np.testing.assert_allclose(back.world_from_cam[3, :3, 3], between, atol=1e-7)  # interpolated
    with pytest.raises(FormatError, match="no pose within"):  # another clock altogether
        load_tum(path, cams.names, [1e9 + t for t in times], cams.K[0], (96, 128))


def test_a_camera_source_is_added_with_one_registry_entry(room_folder, tmp_path, monkeypatch, capsys):
    """A `still:FOCAL` source (a camera standing at the origin with that focal length) through `dynadepth
    run`: the help lists it, the cameras stage writes its cameras and fingerprints its setting, and a
    different argument recomputes the stage."""
    import json

    from dynadepth.cli import main
    from dynadepth.prepare import camera_sources
    from dynadepth.prepare.cameras import intrinsics_matrix

    def still(arg, ctx):
        h, w = ctx.size
        K = intrinsics_matrix(float(arg), float(arg), (w - 1) / 2, (h - 1) / 2)
        n = len(ctx.names)
        return Cameras(np.repeat(K[None], n, axis=0), np.repeat(np.eye(4)[None], n, axis=0), ctx.names, w, h)

    source = camera_sources.CameraSource("still", "still:FOCAL", "a camera standing still", still,
                                         settings=lambda arg, refine: {"focal": float(arg)})
    monkeypatch.setitem(camera_sources.CAMERA_SOURCES, "still", source)
    with pytest.raises(SystemExit):
        main(["run", "--help"])
    assert "still:FOCAL: a camera standing still" in " ".join(capsys.readouterr().out.split())
    ws = tmp_path / "ws"
    for focal in (60.0, 70.0):
        assert main(["run", str(room_folder), "-o", str(ws), "--cameras", f"still:{focal:g}", "--until",
                     "cameras"]) == 0
        cams = load_json(ws / "sfm" / "cameras_raw.json")
        assert len(cams) == 12 and np.allclose(cams.K[:, 0, 0], focal) and np.allclose(cams.world_from_cam, np.eye(4))
        assert cams.extra["masks"] == "masks"  # no SfM pass refined the masks stage's
        record = json.loads((ws / "stages.json").read_text())["cameras"]
        assert record["settings"]["focal"] == focal and record["finished"]
