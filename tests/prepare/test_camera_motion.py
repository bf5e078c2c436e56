"""Pans and overlays: the camera-motion classifier, the rotation path and the overlay mask, against the
exact cameras, flow and logo of the synthetic pan scenes."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy import ndimage

from dynadepth.io.atomic import save_npz
from dynadepth.io.flow_files import pair_path
from dynadepth.io.images import read_mask, to_uint8
from dynadepth.prepare.camera_motion import classify_camera_motion, detect_overlay
from dynadepth.prepare.cameras import trajectory_errors
from dynadepth.prepare.flow import compute_flow
from dynadepth.prepare.rotation import rotation_cameras
from dynadepth.synthetic import Trajectory, make_scene, render_clip, write_sintel_folder

GAPS = (1, 2, 4, 8)
SIZE = (96, 160)


def _render(name: str, seed: int, camera: Trajectory | None = None):
    scene = make_scene(name, frames=20, height=SIZE[0], width=SIZE[1], seed=seed)
    scene.supersample = 1  # colour only; the ground truth is cast through pixel centres either way
    if camera is not None:
        scene = dataclasses.replace(scene, camera=camera, _truth_cache={})
    return render_clip(scene)


def _exact_flow(clip, folder):
    n = clip.frames
    for k in GAPS:
        for i in range(n - k):
            for a, b in ((i, i + k), (i + k, i)):
                flow, visible = clip.flow(a, b)
                save_npz(pair_path(folder, a, b), flow=flow.astype(np.float32), valid=visible)
    return folder


@pytest.fixture(scope="module")
def pan(seed):
    return _render("pan", seed)


@pytest.fixture(scope="module")
def nearpan(seed):
    return _render("nearpan", seed)


@pytest.fixture(scope="module")
def pan_flow(pan, tmp_path_factory):
    return _exact_flow(pan, tmp_path_factory.mktemp("pan_flow"))


def test_the_pan_scenes_turn_and_hold_still_or_drift_as_described(pan, nearpan):
    """Independent of the code under test: the scenes' own cameras. The pan's centre never moves; the
    near-pan's drifts about 1% of the scene's median depth; both turn 24-30 degrees; the logo is burnt in."""
    assert np.abs(pan.world_from_cam[:, :3, 3]).max() == 0.0
    drift = np.linalg.norm(nearpan.world_from_cam[-1, :3, 3] - nearpan.world_from_cam[0, :3, 3])
    assert 0.005 < drift / np.median(nearpan.depth) < 0.02
    R0, R1 = pan.world_from_cam[0, :3, :3], pan.world_from_cam[-1, :3, :3]
    turn = np.degrees(np.arccos((np.trace(R0.T @ R1) - 1) / 2))
    assert 22 < turn < 32
    logo = pan.overlay_mask
    assert logo is not None and 0.005 < logo.mean() < 0.05
    assert np.all(pan.rgb[:, logo] == pan.rgb[0, logo][None])  # fixed in the image


def test_the_classifier_tells_a_pan_from_a_dolly_and_a_tripod(pan, pan_flow, room_video_clip, tmp_path, seed):
    moving = pan.dynamic_mask
    motion = classify_camera_motion(pan_flow, pan.frames, SIZE, moving, GAPS)
    assert motion["kind"] == "rotating", motion
    assert abs(motion["homography_focal"] / pan.K[0, 0, 0] - 1) < 0.03
    room = _exact_flow(room_video_clip, tmp_path / "room")
    motion = classify_camera_motion(room, room_video_clip.frames, room_video_clip.depth.shape[1:],
                                    room_video_clip.dynamic_mask, GAPS)
    assert motion["kind"] == "translating", motion
    tripod = _render("pan", seed, camera=Trajectory(rotation=(0.02, 0.1, 0.0)))
    still = _exact_flow(tripod, tmp_path / "tripod")
    assert classify_camera_motion(still, tripod.frames, SIZE, tripod.dynamic_mask, GAPS)["kind"] == "static"
    # A tripod still gets a camera per frame: no turn, the focal length a logged guess (nothing measures it).
    names = [f"frame_{i + 1:04d}" for i in range(tripod.frames)]
    cams, record = rotation_cameras(still, names, SIZE, tripod.dynamic_mask, GAPS, "static", prior=tripod.prior)
    assert cams.registered.all() and record["focal_from"].startswith("a guess")
    assert cams.K[0, 0, 0] == pytest.approx(1.2 * max(SIZE))
    relative = [R0.T @ R for R0 in cams.world_from_cam[:1, :3, :3] for R in cams.world_from_cam[:, :3, :3]]
    assert max(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))) for R in relative) < 0.05
    assert np.abs(cams.world_from_cam[:, :3, 3]).max() == 0.0


def test_a_camera_that_turns_too_little_keeps_the_guessed_focal_length_under_a_noisy_flow(seed, tmp_path):
    # A tripod judged rotating (a slight turn, as the classifier judges a tripod with drift): nothing in the
    # flow measures the focal length, so the adjustments must keep the guess rather than fit the flow's
    # noise with it (a free focal length ran from the guess to a tenth of it on a denoised render).
    tripod = _render("pan", seed, camera=Trajectory(rotation=(0.02, 0.1, 0.0)))
    folder = _exact_flow(tripod, tmp_path / "tripod")
    rng = np.random.default_rng(seed)
    for path in sorted(folder.glob("*.npz")):
        with np.load(path) as data:
            flow, valid = data["flow"], data["valid"]
        noise = ndimage.gaussian_filter(rng.normal(0.0, 3.0, flow.shape), (4, 4, 0))  # smooth, ~0.3 px
        save_npz(path, flow=(flow + noise).astype(np.float32), valid=valid)
    names = [f"frame_{i + 1:04d}" for i in range(tripod.frames)]
    cams, record = rotation_cameras(folder, names, SIZE, tripod.dynamic_mask, GAPS, "rotating", prior=tripod.prior)
    assert record["focal_from"].startswith("a guess"), record
    assert cams.K[0, 0, 0] == pytest.approx(1.2 * max(SIZE)), record
    assert record["rotation_only"]["focal"] == pytest.approx(1.2 * max(SIZE))


def test_a_pan_gets_its_focal_length_and_rotations_from_the_homographies(pan, pan_flow):
    names = [f"frame_{i + 1:04d}" for i in range(pan.frames)]
    cams, record = rotation_cameras(pan_flow, names, SIZE, pan.dynamic_mask, GAPS, "rotating", prior=pan.prior)
    assert cams.registered.all()
    assert abs(cams.K[0, 0, 0] / pan.K[0, 0, 0] - 1) < 0.02, record
    errors = trajectory_errors(cams.world_from_cam, pan.world_from_cam)
    assert errors["rotation_error_deg_max"] < 0.3, errors
    # A pure rotation: the translation fitted to the prior's (wrong) depth does not pay for itself.
    assert not record["depth_aware"]["translation_kept"]
    assert np.abs(cams.world_from_cam[:, :3, 3]).max() == 0.0


def test_a_near_pan_keeps_its_small_translation(nearpan, tmp_path):
    flow = _exact_flow(nearpan, tmp_path)
    names = [f"frame_{i + 1:04d}" for i in range(nearpan.frames)]
    cams, record = rotation_cameras(flow, names, SIZE, nearpan.dynamic_mask, GAPS, "rotating",
                                    prior=nearpan.depth)
    assert record["depth_aware"]["translation_kept"], record
    est = cams.world_from_cam[-1, :3, 3] - cams.world_from_cam[0, :3, 3]
    true = nearpan.world_from_cam[-1, :3, 3] - nearpan.world_from_cam[0, :3, 3]
    assert est @ true / (np.linalg.norm(est) * np.linalg.norm(true)) > 0.9
    assert 0.5 < np.linalg.norm(est) / np.linalg.norm(true) < 1.5  # in the (here exact) depth's units
    assert abs(cams.K[0, 0, 0] / nearpan.K[0, 0, 0] - 1) < 0.02
    assert trajectory_errors(cams.world_from_cam, nearpan.world_from_cam)["rotation_error_deg_max"] < 0.5


def test_the_logo_is_found_from_the_video_and_a_dolly_has_none(pan, room_video_clip, tmp_path):
    frames = to_uint8(pan.rgb)
    compute_flow(frames, tmp_path / "pan", "dis", GAPS)
    overlay, record = detect_overlay(frames, tmp_path / "pan", GAPS)
    logo = pan.overlay_mask
    assert (overlay & logo).sum() >= 0.9 * logo.sum(), record
    assert (overlay & ~logo).sum() <= 0.02 * (~logo).sum(), record
    room = to_uint8(room_video_clip.rgb)
    compute_flow(room, tmp_path / "room", "dis", GAPS)
    overlay, _ = detect_overlay(room, tmp_path / "room", GAPS)
    assert not overlay.any()


def test_black_borders_on_every_side_are_an_overlay_and_the_picture_inside_is_not(room_video_clip, tmp_path):
    """An undistorted frame's black border (a ring on all four sides) is kept out like letterbox bars; the
    picture it encloses is not filled in as a hole of the overlay."""
    frames = to_uint8(room_video_clip.rgb).copy()
    h, w = frames.shape[1:3]
    ys, xs = np.mgrid[0:h, 0:w]
    r = np.hypot((xs - (w - 1) / 2) / (w / 2), (ys - (h - 1) / 2) / (h / 2))
    ring = (r > 1.12) | (ys < 3) | (ys >= h - 3) | (xs < 3) | (xs >= w - 3)  # curved corners, thin sides
    frames[:, ring] = 0
    compute_flow(frames, tmp_path, "dis", GAPS)
    overlay, record = detect_overlay(frames, tmp_path, GAPS)
    assert (overlay & ring).sum() >= 0.9 * ring.sum(), record
    inside = ~ndimage.binary_dilation(ring, iterations=3)  # the overlay grows by 2 px on purpose
    assert (overlay & inside).sum() <= 0.01 * inside.sum(), record


@pytest.fixture(scope="module")
def pan_folder(pan, tmp_path_factory):
    return write_sintel_folder(pan, tmp_path_factory.mktemp("pan_folder"))


@pytest.mark.slow
def test_a_panning_video_runs_to_its_scale_without_sfm(pan, pan_folder, tmp_path):
    import json

    from dynadepth.config import make_config
    from dynadepth.pipeline import RunOptions, run

    ws = tmp_path / "ws"
    options = RunOptions(prior=f"folder:{pan_folder / 'prior'}", until="scale")
    run(pan_folder / "video.mp4", ws, make_config("smoke"), preset="smoke", options=options)
    cams = json.loads((ws / "cameras.json").read_text())
    assert cams["source"] == "rotation" and cams["camera_motion"]["kind"] == "rotating"
    assert all(f["registered"] for f in cams["frames"]) and len(cams["frames"]) == pan.frames
    assert json.loads((ws / "scale.json").read_text())["scale"] == 1.0
    assert not (ws / "sfm" / "features.db").exists() and not (ws / "sfm" / "model").exists()  # SfM never ran
    overlay = read_mask(ws / "masks" / "overlay.png")
    assert (overlay & pan.overlay_mask).sum() >= 0.9 * pan.overlay_mask.sum()
    assert all(read_mask(ws / "masks" / f"frame_{i + 1:04d}.png")[pan.overlay_mask].all() for i in range(pan.frames))
    # Without parallax the moving objects are held at the prior's depth (L_anchor), unless set by hand.
    from dynadepth.optimize.train_config import trained_config
    from dynadepth.prepare.cameras import load_json

    config = make_config("fast")
    assert config.losses.anchor == 0.0
    adjusted = trained_config(config, load_json(ws / "cameras.json"), options.fields_set)
    assert adjusted.losses.anchor == 1.0 and adjusted.losses.anchor_form == "l2"
    kept = trained_config(config, load_json(ws / "cameras.json"), ("anchor",))
    assert kept.losses.anchor == 0.0 and kept.losses.anchor_form == "l2"

    with pytest.raises(ValueError, match="only turns"):
        run(pan_folder / "video.mp4", tmp_path / "ws_sfm", make_config("smoke"), preset="smoke",
            options=RunOptions(prior="sfm", until="cameras"))


def test_a_pan_misjudged_as_translating_takes_the_rotation_path_without_sfm(pan_folder, tmp_path, monkeypatch):
    # The classifier's parallax can be the flow's own errors added up (a hand-held pan on a denoised render:
    # 2.3 degrees, homographies winning 20 of 30 pairs). Where the homographies win most pairs, the cameras come
    # from the rotation path and SfM is not run, the judgement recorded; where they did not win, SfM runs (and
    # here its error stands).
    import json

    from dynadepth.config import make_config
    from dynadepth.pipeline import RunOptions, run
    from dynadepth.prepare import camera_sources
    from dynadepth.prepare.sfm.colmap import SfMError
    from dynadepth.stages import masks as masks_stage

    calls = []

    def sfm_fails(frames_dir, names, *args, **kwargs):  # COLMAP's own outcome on this pan varies with load
        calls.append(frames_dir)
        raise SfMError(f"{frames_dir}: COLMAP registered only 5 of {len(names)} frames (fewer than half)")

    monkeypatch.setattr(camera_sources, "run_sfm", sfm_fails)
    measured = masks_stage.camera_motion.classify_camera_motion
    for wins, name in ((1.0, "ws"), (0.2, "ws_lost")):
        def misjudged(*args, share=wins, **kwargs):
            record = measured(*args, **kwargs)
            return record | {"kind": "translating", "parallax_deg": 2.3,
                             "homography_wins": round(share * record["judged_pairs"])}

        monkeypatch.setattr(masks_stage.camera_motion, "classify_camera_motion", misjudged)
        options = RunOptions(prior=f"folder:{pan_folder / 'prior'}", until="scale")
        if wins < 0.5:
            with pytest.raises(SfMError, match="registered only"):
                run(pan_folder / "video.mp4", tmp_path / name, make_config("smoke"), preset="smoke", options=options)
            assert len(calls) == 1
            continue
        run(pan_folder / "video.mp4", tmp_path / name, make_config("smoke"), preset="smoke", options=options)
        assert calls == []  # no SfM
        cams = json.loads((tmp_path / name / "cameras.json").read_text())
        assert cams["source"] == "rotation", cams["source"]
        assert cams["camera_motion"]["kind"] == "rotating" and cams["camera_motion"]["judged"] == "translating"
        assert all(f["registered"] for f in cams["frames"])


def test_a_given_overlay_mask_and_a_forced_camera_motion_are_followed(pan, pan_folder, tmp_path):
    import json

    from PIL import Image

    from dynadepth.config import make_config
    from dynadepth.pipeline import RunOptions, run

    given = np.zeros(SIZE, np.uint8)
    given[-10:, :30] = 255  # a timestamp in the other corner
    Image.fromarray(given).save(tmp_path / "overlay.png")
    ws = tmp_path / "ws"
    options = RunOptions(prior=f"folder:{pan_folder / 'prior'}", overlay_mask=str(tmp_path / "overlay.png"),
                         camera_motion="translating", until="masks")
    run(pan_folder / "video.mp4", ws, make_config("smoke"), preset="smoke", options=options)
    assert np.array_equal(read_mask(ws / "masks" / "overlay.png"), given > 0)
    record = json.loads((ws / "masks" / "camera_motion.json").read_text())
    assert record["camera_motion"]["kind"] == "translating" and record["camera_motion"]["measured"] == "rotating"
    with pytest.raises(FileNotFoundError, match="`overlay_mask="):
        run(pan_folder / "video.mp4", tmp_path / "ws2", make_config("smoke"), preset="smoke",
            options=RunOptions(prior=f"folder:{pan_folder / 'prior'}", overlay_mask=str(tmp_path / "missing.png"),
                               until="masks"))


def test_a_pan_whose_prior_covers_part_of_the_frame_still_drops_the_translation(pan, pan_flow):
    """The translation's cost drop is judged on the correspondences both fits use: with the prior defined
    on the lower 40% of the frame only, comparing a cost over all of them with one over those had kept it."""
    names = [f"frame_{i + 1:04d}" for i in range(pan.frames)]
    prior = pan.prior.copy()
    prior[:, : int(0.6 * SIZE[0])] = 0.0  # no depth there (a relative network's sky, say)
    cams, record = rotation_cameras(pan_flow, names, SIZE, pan.dynamic_mask, GAPS, "rotating", prior=prior)
    assert not record["depth_aware"]["translation_kept"], record
    assert np.abs(cams.world_from_cam[:, :3, 3]).max() == 0.0


def test_the_rotation_problems_cost_is_the_one_least_squares_minimises(pan_flow, pan):
    from dynadepth.prepare import rotation

    corr = rotation._correspondences(pan_flow, pan.frames, GAPS, pan.dynamic_mask, SIZE)
    problem = rotation._Problem(corr, pan.frames, ((SIZE[1] - 1) / 2, (SIZE[0] - 1) / 2), None, None)
    x0 = np.concatenate([np.zeros(3 * (pan.frames - 1)), [np.log(200.0)]])
    x, cost = problem.solve(x0)
    assert problem.cost(x) == pytest.approx(cost, rel=1e-9) and problem.cost(x0) > cost


def test_a_turning_camera_with_non_square_pixels_given_as_intrinsics_gets_its_rotations(tmp_path):
    """Flow made from a pan-and-tilt's rotations through a K with fy = 1.1 fx (a pure rotation's flow is the
    homography K R_j^T R_i K^-1, depth-free): the residuals must use fy as the output K does."""
    from scipy.spatial.transform import Rotation

    frames = 20
    K = np.array([[150.0, 0.0, 81.0], [0.0, 165.0, 46.0], [0.0, 0.0, 1.0]])
    ys, xs = np.mgrid[0:SIZE[0], 0:SIZE[1]].astype(np.float64)
    pixels = np.stack([xs, ys, np.ones_like(xs)], axis=-1)
    t = np.linspace(0.0, 1.0, frames)[:, None]
    R = Rotation.from_euler("xyz", np.hstack([12 * t, 20 * t, 3 * t]), degrees=True).as_matrix()
    truth = np.repeat(np.eye(4)[None], frames, axis=0)
    truth[:, :3, :3] = R
    for k in GAPS:
        for i in range(frames - k):
            for a, b in ((i, i + k), (i + k, i)):
                H = K @ R[b].T @ R[a] @ np.linalg.inv(K)
                moved = pixels @ H.T
                flow = moved[..., :2] / moved[..., 2:] - pixels[..., :2]
                save_npz(pair_path(tmp_path, a, b), flow=flow.astype(np.float32), valid=np.ones(SIZE, bool))
    names = [f"frame_{i + 1:04d}" for i in range(frames)]
    cams, record = rotation_cameras(tmp_path, names, SIZE, None, GAPS, "rotating", K_hint=K)
    np.testing.assert_allclose(cams.K[0], K)
    assert trajectory_errors(cams.world_from_cam, truth)["rotation_error_deg_max"] < 0.05, record
    assert record["rotation_only"]["median_reprojection_px"] < 0.05, record
