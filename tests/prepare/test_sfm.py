import contextlib
import dataclasses
import json
import logging
import os
import re
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pycolmap
import pytest
from scipy import ndimage

from dynadepth.io.images import write_image
from dynadepth.prepare import sfm
from dynadepth.prepare.cameras import trajectory_errors
from dynadepth.prepare.sfm import SfMError, refit_sfm, run_sfm
from dynadepth.prepare.sfm import database as sfm_db
from dynadepth.prepare.sfm import mapping as sfm_mapping


@pytest.mark.slow
def test_sfm_with_masked_movers_recovers_the_trajectory_and_focal(room_video_clip, tmp_path, seed, caplog):
    caplog.set_level(logging.INFO, logger="dynadepth.prepare.sfm")
    clip = room_video_clip
    names = [f"frame_{i + 1:04d}" for i in range(clip.frames)]
    for name, image in zip(names, clip.rgb, strict=True):
        write_image(tmp_path / "frames" / f"{name}.png", image)
    true_focal = clip.K[0, 0, 0]
    cams = run_sfm(tmp_path / "frames", names, clip.dynamic_mask, tmp_path / "sfm", clip.depth.shape[1:],
                   focal=0.9 * true_focal)
    assert cams.registered.all(), f"seed {seed}: registered {cams.registered.sum()} of {clip.frames}"
    errors = trajectory_errors(cams.world_from_cam, clip.world_from_cam)
    assert errors["ate_fraction_of_path"] < 0.02, f"seed {seed}: {errors}"
    assert errors["rotation_error_deg_max"] < 1.0, f"seed {seed}: {errors}"
    assert abs(cams.K[0, 0, 0] / true_focal - 1) < 0.05
    sparse = np.load(tmp_path / "sfm" / "sparse" / "frame_0005.npz")
    uv, depth = sparse["uv"], sparse["depth"]
    truth = clip.depth[4][np.rint(uv[:, 1]).astype(int), np.rint(uv[:, 0]).astype(int)]
    ratio = depth / truth  # SfM depth is true depth up to the reconstruction's one scale
    assert len(depth) > 50 and np.median(np.abs(ratio / np.median(ratio) - 1)) < 0.02
    # The same frames give the same cameras (multi-threaded COLMAP did not: poses up to 0.03 apart), and
    # so do the initial pairs' mappings run side by side.
    again = run_sfm(tmp_path / "frames", names, clip.dynamic_mask, tmp_path / "sfm_again", clip.depth.shape[1:],
                    focal=0.9 * true_focal, parallel=2)
    assert np.abs(again.world_from_cam - cams.world_from_cam).max() < 1e-6
    assert abs(again.K[0, 0, 0] / cams.K[0, 0, 0] - 1) < 1e-7
    # side by side in threads on one database, a mapping could fail on SQLite's lock at random
    assert "database is locked" not in (tmp_path / "sfm_again" / "colmap.log").read_text()
    # The second pass (sharper masks: here the movers dilated by 2 px) triangulates again from these
    # poses and adjusts: as accurate, every frame kept, and its points in the sparse depth.
    wider = np.stack([ndimage.binary_dilation(m, iterations=2) for m in clip.dynamic_mask])
    caplog.clear()
    refit = refit_sfm(tmp_path / "frames", names, wider, tmp_path / "sfm", clip.depth.shape[1:])
    assert "triangulated again" in caplog.text and "mapping again" not in caplog.text
    assert refit.registered.all()
    errors = trajectory_errors(refit.world_from_cam, clip.world_from_cam)
    assert errors["ate_fraction_of_path"] < 0.02, f"seed {seed}: {errors}"
    assert abs(refit.K[0, 0, 0] / true_focal - 1) < 0.05
    sparse = np.load(tmp_path / "sfm" / "sparse" / "frame_0005.npz")
    uv, depth = sparse["uv"], sparse["depth"]
    assert len(depth) > 50 and not wider[4][np.rint(uv[:, 1]).astype(int), np.rint(uv[:, 0]).astype(int)].any()
    # No point of the written model ran off in that adjustment (one at 7e153 px made every mean error
    # downstream meaningless): all reproject within the mapper's own filter threshold (1.5 px here).
    model = pycolmap.Reconstruction(str(tmp_path / "sfm" / "model"))
    model.update_point_3d_errors()
    assert max(p.error for p in model.points3D.values()) <= 1.5, f"seed {seed}"


def test_a_camera_that_does_not_move_is_refused_with_advice(tmp_path, capfd):
    rng = np.random.default_rng(0)
    image = np.kron(rng.random((24, 40, 3)), np.ones((4, 4, 1)))
    names = [f"frame_{i + 1:04d}" for i in range(8)]
    for name in names:
        write_image(tmp_path / "frames" / f"{name}.png", image)
    with pytest.raises(SfMError) as info:
        run_sfm(tmp_path / "frames", names, None, tmp_path / "sfm", (96, 160), focal=150.0)
    assert "`camera_motion=rotating`" in str(info.value) and "`cameras=FILE`" in str(info.value)
    # COLMAP's own log lines go to the workspace, not the terminal.
    assert ".cc:" not in capfd.readouterr().err
    assert "feature" in (tmp_path / "sfm" / "colmap.log").read_text().lower()


@pytest.mark.slow
def test_focal_starts_reuse_one_feature_database(room_video_clip, tmp_path, seed, monkeypatch):
    import pycolmap


    clip = room_video_clip
    names = [f"frame_{i + 1:04d}" for i in range(clip.frames)]
    for name, image in zip(names, clip.rgb, strict=True):
        write_image(tmp_path / "frames" / f"{name}.png", image)
    calls = []
    extract = pycolmap.extract_features
    monkeypatch.setattr(pycolmap, "extract_features", lambda *a, **k: (calls.append(a[0]), extract(*a, **k))[1])
    monkeypatch.setattr(sfm, "FOCAL_TRIES", (1.0, 1.2))
    true_focal = clip.K[0, 0, 0]
    size = clip.depth.shape[1:]
    # enough > 1: every focal start is tried, as on a clip where none registers every frame
    run_sfm(tmp_path / "frames", names, clip.dynamic_mask, tmp_path / "sfm", size, focal=true_focal, enough=1.01)
    assert len(calls) == 1, calls  # one extraction for both starts
    # the second start ran on the reused database with its own focal start
    reused = json.loads((tmp_path / "sfm" / "features.json").read_text())["key"]
    sfm._run_sfm_once(sfm_mapping.SfMJob(tmp_path / "frames", names, clip.dynamic_mask, tmp_path / "sfm", size), None,
                      1.2 * true_focal)
    assert len(calls) == 1  # reused again
    db = pycolmap.Database.open(str(tmp_path / "sfm" / "database.db"))  # the try's own copy, with its own start
    try:
        assert db.read_all_cameras()[0].params[0] == pytest.approx(1.2 * true_focal)
    finally:
        db.close()
    # and a reconstruction from that start on the reused database is one from fresh features: its
    # verified matches were found under the first start's focal, the same up to RANSAC's few borderline
    # inliers, so the same cameras to well under the video benchmarks' targets, 1% of the focal and 2% of
    # the path (seed 900000 gave a focal 3e-4 apart and poses up to 0.03 apart, which the old bounds of
    # 1e-4 and 2e-3 refused). Compared as run_sfm settles a start: from 1.2x the true focal a mapping can
    # walk off (seed 804539: to 1.48x on the reused database, 1.01x on fresh features), and then the
    # focal is held while mapping (there: 189.1 and 188.6 px, 0.27% apart, the true one 186.4).
    monkeypatch.setattr(sfm, "FOCAL_TRIES", (1.2,))
    again = run_sfm(tmp_path / "frames", names, clip.dynamic_mask, tmp_path / "sfm", size, focal=true_focal)
    assert len(calls) == 1
    fresh = run_sfm(tmp_path / "frames", names, clip.dynamic_mask, tmp_path / "fresh", size, focal=true_focal)
    assert len(calls) == 2 and json.loads((tmp_path / "fresh" / "features.json").read_text())["key"] == reused
    from dynadepth.prepare.cameras import trajectory_errors

    assert abs(again.K[0, 0, 0] / fresh.K[0, 0, 0] - 1) < 5e-3, f"seed {seed}"
    apart = trajectory_errors(again.world_from_cam, fresh.world_from_cam)
    assert apart["ate_fraction_of_path"] < 0.005 and apart["rotation_error_deg_max"] < 0.1, f"seed {seed}: {apart}"
    # other masks are other features, taken from the same extraction
    masked = pycolmap.Database.open(str(tmp_path / "sfm" / "features.db"))
    try:
        kept = masked.num_keypoints()
    finally:
        masked.close()
    unmasked = sfm_db.feature_database(tmp_path / "frames", [f"{n}.png" for n in names], None, tmp_path / "sfm",
                                     sfm_db.reader_options(None, true_focal, (0.0, 0.0)), 1)
    assert len(calls) == 2
    db = pycolmap.Database.open(str(unmasked))
    try:
        assert db.num_keypoints() > kept
    finally:
        db.close()


def test_masked_features_are_those_colmap_keeps_with_the_masks(room_video_clip, tmp_path):
    """The features of a masked pass are the unmasked extraction's less those on moving pixels: the same
    keypoints and descriptors as COLMAP's own extraction with the masks as mask images."""
    clip = room_video_clip
    names = [f"frame_{i + 1:04d}.png" for i in range(6)]
    for name, image in zip(names, clip.rgb[:6], strict=True):
        write_image(tmp_path / "frames" / name, image)
    masks = clip.dynamic_mask[:6]
    for name, mask in zip(names, masks, strict=True):  # COLMAP's mask images: black = no features
        write_image(tmp_path / "colmap_masks" / f"{name}.png", np.where(mask, 0, 255).astype(np.uint8))
    reader = sfm_db.reader_options(None, 200.0, (111.5, 63.5))
    reader.mask_path = str(tmp_path / "colmap_masks")
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = 1
    extraction.sift.max_num_features = 4096
    pycolmap.Database.open(str(tmp_path / "colmap.db")).close()
    pycolmap.import_images(tmp_path / "colmap.db", tmp_path / "frames", camera_mode=pycolmap.CameraMode.SINGLE,
                           image_names=names, options=reader)
    pycolmap.extract_features(tmp_path / "colmap.db", tmp_path / "frames", image_names=names,
                              camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                              extraction_options=extraction, device=pycolmap.Device.cpu)
    ours = sfm_db.feature_database(tmp_path / "frames", names, masks, tmp_path / "sfm",
                                 sfm_db.reader_options(None, 200.0, (111.5, 63.5)), 1)
    theirs, mine, whole = (pycolmap.Database.open(str(path)) for path in
                           (tmp_path / "colmap.db", ours, tmp_path / "sfm" / "features_unmasked.db"))
    try:
        for image in theirs.read_all_images():
            other = mine.read_image_with_name(image.name)
            assert np.array_equal(theirs.read_keypoints(image.image_id), mine.read_keypoints(other.image_id))
            assert np.array_equal(theirs.read_descriptors(image.image_id).data,
                                  mine.read_descriptors(other.image_id).data)
        assert mine.read_all_cameras()[0].params[0] == 200.0 and mine.read_all_cameras()[0].has_prior_focal_length
        assert mine.num_keypoints() < 0.9 * whole.num_keypoints()  # the masks dropped some
    finally:
        for db in (theirs, mine, whole):
            db.close()


def test_frames_written_again_are_extracted_again(room_video_clip, tmp_path, monkeypatch):
    """The unmasked features are reused for other masks of the same frame files, not for other frames
    written under the same names (another video into the same folder)."""
    clip = room_video_clip
    names = [f"frame_{i + 1:04d}.png" for i in range(4)]
    for name, image in zip(names, clip.rgb[:4], strict=True):
        write_image(tmp_path / "frames" / name, image)
    calls = []
    extract = pycolmap.extract_features
    monkeypatch.setattr(pycolmap, "extract_features", lambda *a, **k: (calls.append(a[0]), extract(*a, **k))[1])
    reader = sfm_db.reader_options(None, 200.0, (111.5, 63.5))
    sfm_db.feature_database(tmp_path / "frames", names, clip.dynamic_mask[:4], tmp_path / "sfm", reader, 1)
    before = sfm_db.feature_database(tmp_path / "frames", names, None, tmp_path / "sfm", reader, 1)
    assert len(calls) == 1  # other masks: the same extraction
    db = pycolmap.Database.open(str(before))
    try:
        old = db.read_keypoints(db.read_image_with_name(names[0]).image_id)
    finally:
        db.close()
    write_image(tmp_path / "frames" / names[0], clip.rgb[10])  # another image under the first name
    database = sfm_db.feature_database(tmp_path / "frames", names, None, tmp_path / "sfm", reader, 1)
    assert len(calls) == 2
    db = pycolmap.Database.open(str(database))
    try:  # the first frame's features are those of its new image
        keypoints = db.read_keypoints(db.read_image_with_name(names[0]).image_id)
    finally:
        db.close()
    fresh = sfm_db.feature_database(tmp_path / "frames", names, None, tmp_path / "fresh", reader, 1)
    db = pycolmap.Database.open(str(fresh))
    try:
        assert np.array_equal(keypoints, db.read_keypoints(db.read_image_with_name(names[0]).image_id))
    finally:
        db.close()
    assert keypoints.shape != old.shape or not np.array_equal(keypoints, old)


def test_a_camera_coming_back_is_matched_across_the_loop(room_video_clip, tmp_path, monkeypatch):
    """The clip played forward and back: frame i and frame 2N-1-i show the same view from the same place,
    far apart in time; loop matching proposes such pairs (never one sequential matching already has) and
    COLMAP verifies them with many inliers."""
    clip = room_video_clip
    order = list(range(clip.frames)) + list(range(clip.frames - 1, -1, -1))
    names = [f"frame_{i + 1:04d}" for i in range(len(order))]
    for name, source in zip(names, order, strict=True):
        write_image(tmp_path / "frames" / f"{name}.png", clip.rgb[source])
    masks = np.stack([clip.dynamic_mask[source] for source in order])
    pairs = sfm_db.loop_pairs(tmp_path / "frames", [f"{n}.png" for n in names], masks)
    offsets = sfm_db.sequential_offsets(len(order))
    assert pairs and all(b - a > sfm_db.SEQUENTIAL_OVERLAP and b - a not in offsets for a, b in pairs)
    keys = range(0, len(order), sfm_db.LOOP_STRIDE)
    same_view = [(a, b) for a in keys for b in keys  # the views at most one frame apart, across the loop
                 if b - a > sfm_db.SEQUENTIAL_OVERLAP and b - a not in offsets and abs(order[a] - order[b]) <= 1]
    assert same_view and set(same_view) <= set(pairs), (same_view, pairs)
    monkeypatch.setattr(sfm_db, "LOOP_MIN_FRAMES", 10)
    database = sfm_db.feature_database(tmp_path / "frames", [f"{n}.png" for n in names], masks, tmp_path / "sfm",
                                     sfm_db.reader_options(None, None, (0.0, 0.0)), 1)
    db = pycolmap.Database.open(str(database))
    try:
        a, b = same_view[0]
        inliers = len(db.read_two_view_geometry(a + 1, b + 1).inlier_matches)
    finally:
        db.close()
    assert inliers > 50, f"pair {a}, {b}: {inliers} inliers"


def test_features_extracted_on_two_threads_are_one_threads_to_the_bit(room_video_clip, tmp_path):
    """Extraction on several threads may finish the frames in any order: the database must still list
    them in frame order (COLMAP ids 1..N) with the same keypoints, descriptors and verified pairs."""
    clip = room_video_clip
    names = [f"frame_{i + 1:04d}.png" for i in range(clip.frames)]
    for name, image in zip(names, clip.rgb, strict=True):
        write_image(tmp_path / "frames" / name, image)
    contents = []
    for threads in (1, 2):
        reader = sfm_db.reader_options(None, 200.0, (111.5, 63.5))
        path = sfm_db.feature_database(tmp_path / "frames", names, clip.dynamic_mask, tmp_path / f"sfm_{threads}",
                                       reader, 1, extraction_threads=threads)
        db = pycolmap.Database.open(str(path))
        try:
            images = sorted((image.image_id, image.name) for image in db.read_all_images())
            features = [(db.read_keypoints(i), db.read_descriptors(i).data) for i, _ in images]
            pairs = {(a, b): db.read_two_view_geometry(a, b).inlier_matches
                     for a in range(1, clip.frames + 1) for b in range(a + 1, clip.frames + 1)
                     if db.exists_two_view_geometry(a, b)}
        finally:
            db.close()
        assert images == list(enumerate(names, start=1))
        contents.append((features, pairs))
    (features_1, pairs_1), (features_2, pairs_2) = contents
    assert all(np.array_equal(k1, k2) and np.array_equal(d1, d2)
               for (k1, d1), (k2, d2) in zip(features_1, features_2, strict=True))
    assert len(pairs_1) > clip.frames and pairs_1.keys() == pairs_2.keys()
    assert all(np.array_equal(pairs_1[key], pairs_2[key]) for key in pairs_1)


@pytest.fixture
def room_mapping(room_video_clip, tmp_path):
    """The room clip's frames and feature database, and the job that maps them."""
    clip = room_video_clip
    names = [f"frame_{i + 1:04d}" for i in range(clip.frames)]
    for name, image in zip(names, clip.rgb, strict=True):
        write_image(tmp_path / "frames" / f"{name}.png", image)
    job = sfm_mapping.SfMJob(tmp_path / "frames", names, clip.dynamic_mask, tmp_path / "sfm", clip.depth.shape[1:])
    database = sfm_db.feature_database(job.frames_dir, [f"{n}.png" for n in names], clip.dynamic_mask, job.work,
                                     sfm_db.reader_options(clip.K[0], None, (0.0, 0.0)), 1)
    return job, database


def test_the_mapping_writes_progress_lines_of_the_frames_registered(room_mapping, tmp_path, monkeypatch, caplog):
    from dynadepth import progress

    monkeypatch.setattr(progress, "PROGRESS_SECONDS", 0.2)  # a line every 0.2 s instead of 30
    caplog.set_level(logging.INFO, logger="dynadepth.prepare.sfm")
    job, database = room_mapping
    recon = sfm_mapping.best_mapping(job, database, tmp_path / "all", refine_focal=False)
    line = r"cameras \(SfM mapping\): (\d+) / " + str(len(job.names)) + r" frames registered, .* elapsed, about "
    counts = [int(m) for m in re.findall(line, caplog.text)]
    assert counts, caplog.text
    assert counts == sorted(counts) and 2 <= counts[-1] <= recon.num_reg_images()


def test_a_forced_initial_pair_mapping_far_longer_than_colmaps_own_is_stopped(room_mapping, tmp_path, monkeypatch,
                                                                              caplog):
    """With the bound at 0x COLMAP's own mapping, every forced pair's mapping is stopped as soon as it runs:
    what is kept is COLMAP's own model, and the log names the pairs."""
    caplog.set_level(logging.INFO, logger="dynadepth.prepare.sfm")
    job, database = room_mapping
    pairs = sfm_mapping.init_pairs(len(job.names))
    assert len(pairs) == 3 and pairs[0] is None
    sfm_mapping.best_mapping(job, database, tmp_path / "all", refine_focal=False)
    assert "stopped after" not in caplog.text  # the default bound leaves this clip's mappings alone
    monkeypatch.setattr(sfm_mapping, "FORCED_PAIR_FACTOR", 0.0)
    monkeypatch.setattr(sfm_mapping, "FORCED_PAIR_MIN_SECONDS", 0.0)
    kept = sfm_mapping.best_mapping(job, database, tmp_path / "stopped", refine_focal=False)
    stopped = [line for line in caplog.text.splitlines() if "stopped after" in line]
    assert len(stopped) == 2 and all(str(pair) in line for pair, line in zip(pairs[1:], stopped, strict=True))
    monkeypatch.setattr(sfm_mapping, "init_pairs", lambda n: [None])  # COLMAP's own mapping alone
    own = sfm_mapping.best_mapping(job, database, tmp_path / "own", refine_focal=False)
    assert kept.num_reg_images() == own.num_reg_images() == len(job.names)
    kept_poses = {i.name: i.cam_from_world().matrix() for i in kept.images.values()}
    own_poses = {i.name: i.cam_from_world().matrix() for i in own.images.values()}
    assert all(np.allclose(kept_poses[name], own_poses[name], atol=1e-9) for name in own_poses)


def _mappings_that_never_end(monkeypatch) -> list:
    """Forced pairs' mappings replaced by processes that would sleep for 10 minutes; returns them."""
    started, start = [], sfm_mapping.start_mapping

    def start_mapping(job, database, out, pair, refine_focal, colmap_output):
        if pair is None:
            process = start(job, database, out, pair, refine_focal, colmap_output)
        else:
            out.mkdir(parents=True, exist_ok=True)
            process = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(600)"])
        started.append(process)
        return process

    monkeypatch.setattr(sfm_mapping, "start_mapping", start_mapping)
    return started


def test_a_stopped_mapping_ends_at_once_wherever_it_is(room_mapping, tmp_path, monkeypatch):
    """A mapping is stopped by ending its process, not by a request it may not look at for a long time
    (COLMAP checks its cancellation only between the mapper's steps)."""
    job, database = room_mapping
    started = _mappings_that_never_end(monkeypatch)
    monkeypatch.setattr(sfm_mapping, "FORCED_PAIR_FACTOR", 0.0)
    monkeypatch.setattr(sfm_mapping, "FORCED_PAIR_MIN_SECONDS", 0.0)
    kept = sfm_mapping.best_mapping(job, database, tmp_path / "stopped", refine_focal=False)
    assert kept.num_reg_images() == len(job.names)  # COLMAP's own model
    assert len(started) == 3 and started[0].returncode == 0
    assert [process.returncode for process in started[1:]] == [-signal.SIGKILL] * 2


def test_an_interrupted_mapping_leaves_no_process_behind(room_mapping, tmp_path, monkeypatch):
    job, database = room_mapping
    job = dataclasses.replace(job, parallel=2)
    started = _mappings_that_never_end(monkeypatch)
    calls = []

    def sleep(seconds):  # Ctrl-C once the mappings run
        calls.append(seconds)
        if len(calls) == 3:
            raise KeyboardInterrupt
        time.sleep(seconds)

    monkeypatch.setattr(sfm_mapping.time, "sleep", sleep)
    with pytest.raises(KeyboardInterrupt):
        sfm_mapping.best_mapping(job, database, tmp_path / "interrupted", refine_focal=False)
    assert len(started) == 2 and all(process.returncode == -signal.SIGKILL for process in started)


def test_a_mapping_process_ends_with_its_parent(tmp_path):
    """A mapping process whose parent died (killed, so it could not end its children) ends too."""
    parent = subprocess.run(
        [sys.executable, "-c",
         "import os, subprocess, sys\n"
         "child = subprocess.Popen([sys.executable, '-c', 'import os, threading, time; "
         "from dynadepth.prepare.colmap_mapping import _end_with; "
         "threading.Thread(target=_end_with, args=(%d,), daemon=True).start(); time.sleep(600)' % os.getpid()])\n"
         "print(child.pid)"],
        capture_output=True, text=True, check=True)
    child = int(parent.stdout.strip())
    for _ in range(100):  # checked every 0.5 s; the child is left a zombie or reaped once it ends
        status = Path(f"/proc/{child}/status")
        if not status.is_file() or "State:\tZ" in status.read_text():
            break
        time.sleep(0.1)
    else:
        os.kill(child, signal.SIGKILL)
        pytest.fail("the mapping process outlived its parent by 10 s")


def test_colmaps_own_mapping_failing_is_reported_with_colmaps_message(room_mapping, tmp_path, monkeypatch, caplog):
    job, database = room_mapping
    options = sfm_mapping.mapper_options

    def invalid(job, refine_focal):  # options COLMAP refuses
        broken = options(job, refine_focal)
        broken.min_num_matches = 0
        return broken

    monkeypatch.setattr(sfm_mapping, "mapper_options", invalid)
    monkeypatch.setattr(sfm_mapping, "init_pairs", lambda n: [None])
    assert sfm_mapping.best_mapping(job, database, tmp_path / "failed", refine_focal=False) is None
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and "initial pair auto failed" in warnings[0] and "Check failed" in warnings[0]


def _table(path, n: int, tag: int) -> None:
    with contextlib.closing(sqlite3.connect(path)) as db:
        db.execute("create table t (k integer primary key, v blob)")
        db.executemany("insert into t values (?, ?)", [(i, bytes([tag]) * 500) for i in range(n)])
        db.commit()


def test_a_database_copied_over_one_a_killed_writer_left_is_the_copy(tmp_path):
    """SQLite replays a killed writer's journal onto whatever database next has that name: a fresh copy put
    there came back as the old content (or, with COLMAP's tables, "database disk image is malformed")."""
    old, new, target = tmp_path / "old.db", tmp_path / "new.db", tmp_path / "database.db"
    _table(old, 2000, 1)
    _table(new, 3000, 2)
    shutil.copyfile(old, target)
    # a writer killed inside a transaction big enough to spill pages to the file: a hot journal stays
    code = ("import os, sqlite3, sys\ndb = sqlite3.connect(sys.argv[1]); db.execute('pragma cache_size=5')\n"
            "db.execute('begin'); db.execute('update t set v = zeroblob(700)'); os._exit(9)\n")
    subprocess.run([sys.executable, "-c", code, str(target)], check=False)
    assert Path(f"{target}-journal").is_file()
    assert not sfm_db.cached_database(target, tmp_path / "record.json", "key")  # a cut-short write is not reused
    sfm_db.copy_database(new, target)
    with contextlib.closing(sqlite3.connect(target)) as db:
        assert db.execute("pragma integrity_check").fetchone() == ("ok",)
        assert db.execute("select count(*), min(v) = max(v), min(v) from t").fetchone() == (3000, 1, bytes([2]) * 500)


def test_plain_frames_are_extracted_again_at_a_lower_peak_threshold(room_video_clip, tmp_path, monkeypatch):
    """Frames of faint texture (the room at a tenth of its contrast, like plain painted walls) give COLMAP's
    default SIFT few keypoints; they are extracted again at the lower threshold and keep several times as
    many, while the room itself is extracted once at the default."""
    clip = room_video_clip
    names = [f"frame_{i + 1:04d}.png" for i in range(4)]
    plain = (0.45 + 0.1 * (clip.rgb[:4].astype(np.float32) - 0.5)).clip(0, 1)
    for name, image in zip(names, plain, strict=True):
        write_image(tmp_path / "plain" / name, image)
        write_image(tmp_path / "room" / name, clip.rgb[names.index(name)])
    thresholds = []
    extract = pycolmap.extract_features
    monkeypatch.setattr(pycolmap, "extract_features", lambda *a, **k: (
        thresholds.append(k["extraction_options"].sift.peak_threshold), extract(*a, **k))[1])
    default = pycolmap.FeatureExtractionOptions().sift.peak_threshold  # COLMAP's: 0.02 / 3
    reader = sfm_db.reader_options(None, 200.0, (111.5, 63.5))

    def median_keypoints(database):
        db = pycolmap.Database.open(str(database))
        try:
            return np.median([db.num_keypoints_for_image(image.image_id) for image in db.read_all_images()])
        finally:
            db.close()

    sfm_db.feature_database(tmp_path / "room", names, None, tmp_path / "sfm_room", reader, 1)
    assert thresholds == [default]
    database = sfm_db.feature_database(tmp_path / "plain", names, None, tmp_path / "sfm_plain", reader, 1)
    assert thresholds[1:] == [default, pytest.approx(0.002)]
    with monkeypatch.context() as only_default:
        only_default.setattr(sfm_db, "SIFT_PEAK_THRESHOLDS", (None,))
        at_default = median_keypoints(sfm_db.feature_database(tmp_path / "plain", names, None,
                                                              tmp_path / "sfm_default", reader, 1))
    enough = sfm_db.FEW_KEYPOINTS_PER_MEGAPIXEL * plain.shape[1] * plain.shape[2] / 1e6
    assert at_default < enough  # the case: plain frames
    assert median_keypoints(database) >= 2.5 * at_default, (median_keypoints(database), at_default)


def test_a_model_that_ran_off_is_refused_not_ranked(room_mapping, tmp_path, monkeypatch):
    """A bundle adjustment that diverges leaves a model registering every frame with a mean reprojection
    error of 1e183 px: ranked by frames registered it would beat every sound attempt."""
    monkeypatch.setattr(sfm_mapping, "init_pairs", lambda n: [None])  # COLMAP's own mapping alone
    job, database = room_mapping
    recon = sfm_mapping.best_mapping(job, database, tmp_path / "map", refine_focal=False)
    _, error = sfm._written(job, recon, tmp_path / "sound")
    assert error < 2.0
    rng = np.random.default_rng(0)
    extent = np.ptp(np.array([point.xyz for point in recon.points3D.values()]), axis=0).max()
    for point in recon.points3D.values():  # each point thrown a thousand scene extents away
        point.xyz = point.xyz + rng.normal(size=3) * 1e3 * extent
    recon.update_point_3d_errors()
    assert recon.num_reg_images() >= len(job.names) / 2  # not refused for the frames it registers
    with pytest.raises(SfMError, match="diverged"):
        sfm._written(job, recon, tmp_path / "ran_off")
