"""Structure from motion with pycolmap, moving regions masked out of the features.

SIFT features (COLMAP skips pixels where its mask is black: our moving regions), sequential matching
with quadratic overlap (frames i+1, i+2, i+4, i+8, ...: the wide-baseline pairs), incremental mapping
with one shared pinhole camera, fixed when ``--intrinsics`` are given, refined otherwise. Writes the
COLMAP database and model under WS/sfm/, the sparse depth of each registered frame
(WS/sfm/sparse/frame_0001.npz: ``uv`` (M, 2) pixel coordinates, ``depth`` (M,)) and returns the
cameras. Unregistered frames at the ends are flagged for trimming; in the middle their poses are
interpolated; fewer than half registered is an error that says what to try. COLMAP's own log goes to
WS/sfm/colmap.log.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import pickle
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dynadepth.io.atomic import atomic_write_json, save_npz
from dynadepth.io.errors import DynadepthError
from dynadepth.io.images import read_image
from dynadepth.prepare.cameras import Cameras, from_colmap, from_reconstruction, to_colmap
from dynadepth.prepare.colmap_mapping import PROGRESS_FILE
from dynadepth.progress import Progress

log = logging.getLogger(__name__)

SFM_HELP = ("what to try: if the camera mostly turns or stands still, --camera-motion rotating (no SfM: "
            "rotations and focal length from the flow's homographies), give the intrinsics with --intrinsics "
            "fx,fy,cx,cy, give moving-object masks "
            "with --masks DIR if large parts of the frame move, use --stride 2 for more baseline between "
            "frames, or bring your own poses with --cameras FILE (COLMAP model, TUM trajectory or cameras.json)")


@contextlib.contextmanager
def colmap_log(path: Path):
    """Send COLMAP's own (C++) log lines to ``path`` instead of the terminal while the block runs."""
    path.parent.mkdir(parents=True, exist_ok=True)
    sys.stderr.flush()
    saved = os.dup(2)
    with open(path, "a") as handle:
        os.dup2(handle.fileno(), 2)
        try:
            yield
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)


class SfMError(DynadepthError, RuntimeError):
    """COLMAP could not reconstruct enough of the clip."""


FOCAL_TRIES = (1.0, 0.85, 1.2, 0.7, 1.45)
"""Multiples of the self-calibrated focal length tried in turn until COLMAP registers enough frames."""

FOCAL_DRIFT = 0.1
"""A refined focal length further than this (relative) from its start is checked by a second mapping
(the self-calibrated start is within a few percent; a 10% drift is already suspect)."""


def run_sfm(frames_dir: Path, names: list[str], masks: np.ndarray | None, work: Path, size: tuple[int, int],
            K: np.ndarray | None = None, focal: float | None = None, threads: int = 1,
            enough: float = 0.95, parallel: int = 1) -> Cameras:
    """Reconstruct; without ``K`` try focal lengths around ``focal`` (or COLMAP's guess) until at least
    ``enough`` of the frames register, keeping the best attempt.

    On short clips the focal length is weakly constrained, and COLMAP's bundle adjustment can walk off to
    a wrong focal length with a wrong trajectory (seen on a 20-frame room: 1.5x the true focal, 9%
    trajectory error, 0.38 px reprojection error). When the refined focal drifts more than FOCAL_DRIFT
    from its start, the clip is mapped again with the focal held at the start and refined only in a final
    bundle adjustment, and the attempt with more registered frames, then the smaller reprojection error,
    is kept (there: 1.02x, 0.5%, 0.16 px).

    COLMAP runs on ``threads`` threads, one by default: with several, its extraction, matching and bundle
    adjustments run in a varying order, and the same frames gave focals 185.0-185.9 and poses 0.03 apart
    from run to run (the synthetic room, 2 cores); on one thread runs repeat exactly, for 10% more time
    (35 s vs 32 s). The mappings from the different initial pairs run ``parallel`` at a time, each on its
    own ``threads``: side by side they give the same reconstructions as one after the other (the
    synthetic room's 60 frames at 224x384: three mappings in 35 s instead of 45 on 2 cores).
    """
    job = SfMJob(frames_dir, names, masks, work, size, threads, parallel)
    if K is not None:
        return _run_sfm_once(job, K, None)[0]
    starts = [focal * m for m in FOCAL_TRIES] if focal else [None]
    attempts: list[tuple[tuple[int, float], Cameras, Path]] = []  # (registered, -error), cameras, folder
    first_error: Exception | None = None
    for n, start in enumerate(starts):
        try:
            for refine in (True, False):
                folder = work / "attempts" / f"{n}{'' if refine else '_held'}"
                cams, reproj = _run_sfm_once(job, None, start, refine, folder)
                attempts.append(((int(cams.registered.sum()), -reproj), cams, folder))
                log.info("sfm: focal start %s%s: %d of %d registered, %.3f px, focal %.1f",
                         f"{start:.1f}" if start else "auto", "" if refine else " (held until the final adjustment)",
                         attempts[-1][0][0], len(names), reproj, cams.K[0, 0, 0])
                if not refine or start is None or abs(cams.K[0, 0, 0] / start - 1) <= FOCAL_DRIFT:
                    break
                log.info("sfm: the focal length drifted from %.1f to %.1f px; mapping again with it held",
                         start, cams.K[0, 0, 0])
        except SfMError as exc:
            first_error = first_error or exc
            log.info("sfm: focal start %s failed: %s", f"{start:.1f}" if start else "auto", str(exc).split(" (")[0])
            continue
        best = max(attempts, key=lambda attempt: attempt[0])[1]  # the first of equals
        if best.registered.mean() >= enough:
            break
        log.info("sfm: best so far registers %d of %d frames; trying another focal start",
                 int(best.registered.sum()), len(names))
    if not attempts:
        assert first_error is not None  # every attempt failed with an error
        raise first_error
    _, best, folder = max(attempts, key=lambda attempt: attempt[0])
    for name in ("model", "sparse"):  # the best attempt's files, where the later stages read them
        shutil.rmtree(work / name, ignore_errors=True)
        shutil.move(folder / name, work / name)
    shutil.rmtree(work / "attempts", ignore_errors=True)
    return best


@dataclass(frozen=True)
class SfMJob:
    """What every reconstruction of one clip shares: its frames, their masks, the working folder (the
    feature database, COLMAP's log), the frame size, COLMAP's threads and how many mappings run at once."""

    frames_dir: Path
    names: list[str]
    masks: np.ndarray | None
    work: Path
    size: tuple[int, int]
    threads: int = 1
    parallel: int = 1


def _run_sfm_once(job: SfMJob, K: np.ndarray | None, focal: float | None, refine_focal: bool = True,
                  out: Path | None = None) -> tuple[Cameras, float]:
    """One reconstruction into ``out`` (default the working folder): model/ and sparse/, and the try's own
    copy of the feature database; returns the cameras and the mean reprojection error (px)."""
    import pycolmap

    out = out or job.work
    out.mkdir(parents=True, exist_ok=True)
    pycolmap.set_random_seed(0)
    centre = ((job.size[1] - 1) / 2, (job.size[0] - 1) / 2)  # a guessed principal point: the image centre
    reader = _reader_options(K, focal, centre)
    database = out / "database.db"
    _copy_database(_feature_database(job.frames_dir, [f"{n}.png" for n in job.names], job.masks, job.work, reader,
                                     job.threads, job.threads * job.parallel), database)
    if K is None and focal is not None:  # this try's focal start, on the features and matches of the first
        db = pycolmap.Database.open(str(database))
        try:
            _set_camera(db, [focal, *to_colmap(centre)])
        finally:
            db.close()
    recon = _best_mapping(job, database, out, refine_focal=K is None and refine_focal)
    if recon is None:
        raise SfMError(f"{job.work}: COLMAP reconstructed nothing from {len(job.names)} frames ({SFM_HELP})")
    if K is None and not refine_focal:  # the focal held during mapping is refined once, at the end
        adjustment = pycolmap.BundleAdjustmentOptions()
        adjustment.refine_focal_length = True
        adjustment.print_summary = False
        with colmap_log(job.work / "colmap.log"):
            pycolmap.bundle_adjustment(recon, adjustment)
        recon.update_point_3d_errors()
    return _written(job, recon, out)


def _written(job: SfMJob, recon, out: Path) -> tuple[Cameras, float]:
    """``recon`` written to out/model and out/sparse; its cameras and mean reprojection error, refused
    (SfMError) when it registers fewer than half the frames."""
    model_dir = out / "model"
    shutil.rmtree(model_dir, ignore_errors=True)
    model_dir.mkdir(parents=True)
    recon.write_text(str(model_dir))
    cams = cameras_from_reconstruction(recon, job.names)
    shutil.rmtree(out / "sparse", ignore_errors=True)
    write_sparse_depth(recon, job.names, out / "sparse")
    count, n = int(cams.registered.sum()), len(job.names)
    log.info("sfm: %d of %d frames registered, %d points, mean reprojection error %.2f px", count, n,
             recon.num_points3D(), recon.compute_mean_reprojection_error())
    if count < n / 2:
        raise SfMError(f"{job.work}: COLMAP registered only {count} of {n} frames (fewer than half), too few "
                       f"to trust the poses ({SFM_HELP})")
    return cams, float(recon.compute_mean_reprojection_error())


def refit_sfm(frames_dir: Path, names: list[str], masks: np.ndarray | None, work: Path, size: tuple[int, int],
              K: np.ndarray | None = None, threads: int = 1, parallel: int = 1) -> Cameras:
    """A second pass over a reconstruction in ``work`` (its model/ from :func:`run_sfm`) with sharper
    ``masks``: features extracted and matched again with them, the points triangulated anew from the
    first pass's poses, then one bundle adjustment of poses, points and (without ``K``) the focal length.

    Mapping the clip again from scratch with the new masks took 40 s of the cameras stage's 110 on the
    synthetic room (60 frames, 224x384) and came out no better: trajectory error 0.30% of the path against
    0.15% after the first pass; triangulated from the first pass's poses it took 2 s after the features,
    0.12%, focal 320.1 px against 319.5 and 326.8. Where the first pass left frames unregistered, or the
    triangulation fails, the clip is mapped again (:func:`run_sfm`, ``threads`` and ``parallel`` as there).
    """
    import pycolmap

    first = pycolmap.Reconstruction(str(work / "model"))
    camera = next(iter(first.cameras.values()))
    focal = float(camera.params[0])

    def again(reason: str) -> Cameras:
        log.info("sfm: %s; mapping again with the sharper masks", reason)
        return run_sfm(frames_dir, names, masks, work, size, K=K, focal=None if K is not None else focal,
                       threads=threads, parallel=parallel)

    if first.num_reg_images() < len(names):
        return again(f"the first pass registered {first.num_reg_images()} of {len(names)} frames")
    job = SfMJob(frames_dir, names, masks, work, size, threads)
    centre = ((size[1] - 1) / 2, (size[0] - 1) / 2)
    database = _feature_database(frames_dir, [f"{n}.png" for n in names], masks, work,
                                 _reader_options(K, None if K is not None else focal, centre), threads,
                                 threads * parallel)
    out = work / "refit"
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    try:
        with colmap_log(work / "colmap.log"):
            recon = pycolmap.triangulate_points(first, database, frames_dir, out / "triangulated", clear_points=True,
                                                options=_mapper_options(job, refine_focal=False))
            adjustment = pycolmap.BundleAdjustmentOptions()
            adjustment.refine_focal_length = K is None
            adjustment.refine_principal_point = adjustment.refine_extra_params = False
            adjustment.print_summary = False
            pycolmap.bundle_adjustment(recon, adjustment)
        # as COLMAP's mapper does after each adjustment: points that ran off (one at 7e153 px on a 16-frame
        # room) or stand behind a camera or on too narrow an angle leave the model, the others' errors updated
        mapper = _mapper_options(job, refine_focal=False)
        pycolmap.ObservationManager(recon).filter_all_points3D(mapper.mapper.filter_max_reproj_error,
                                                               mapper.mapper.filter_min_tri_angle)
        recon.update_point_3d_errors()
    except Exception as exc:  # a database COLMAP cannot triangulate from: map the clip again instead
        shutil.rmtree(out, ignore_errors=True)
        return again(f"triangulating from the first poses failed ({exc})")
    log.info("sfm: points triangulated again from the first poses with the sharper masks, then adjusted")
    cams, _ = _written(job, recon, work)
    shutil.rmtree(out, ignore_errors=True)
    return cams


def _reader_options(K: np.ndarray | None, focal: float | None, centre: tuple[float, float]):
    """The camera model COLMAP reads the frames with: PINHOLE with ``K`` held, else SIMPLE_PINHOLE with the
    focal start (when given) and the principal point at ``centre``."""
    import pycolmap

    reader = pycolmap.ImageReaderOptions()
    if K is not None:
        reader.camera_model = "PINHOLE"
        reader.camera_params = ",".join(f"{v:.6f}" for v in (K[0, 0], K[1, 1], *to_colmap(K[:2, 2])))
    else:
        reader.camera_model = "SIMPLE_PINHOLE"
        if focal is not None:  # a self-calibrated start; bundle adjustment refines it
            reader.camera_params = ",".join(f"{v:.6f}" for v in (focal, *to_colmap(centre)))
    return reader


MAPPING_SECONDS, MAPPING_SECONDS_PER_FRAME = 30, 2
"""The most one incremental mapping may run: this plus this per frame (a 20-frame clip maps in a few
seconds, a 300-frame one in about 3 minutes)."""


def _mapper_options(job: SfMJob, refine_focal: bool):
    """COLMAP's incremental mapper as dynadepth runs it: repeatable (one seed), several models tried, pixel
    thresholds scaled to the frame size; the intrinsics held unless ``refine_focal``."""
    import pycolmap

    height, width = job.size
    options = pycolmap.IncrementalPipelineOptions()
    options.num_threads = job.threads
    options.multiple_models = True  # when a first model stops growing, later ones start from other pairs
    options.min_model_size = 3
    options.random_seed = 0
    # COLMAP 4's structure-less registration fallback can cycle without end on a clip whose last frames
    # will not register (a global adjustment after every failed round: seen on a 20-frame synthetic room,
    # 700 adjustments in 6 minutes); a mapping that runs this long keeps what it has registered
    options.max_runtime_seconds = MAPPING_SECONDS + MAPPING_SECONDS_PER_FRAME * len(job.names)
    options.mapper.init_min_tri_angle = 4.0
    options.mapper.init_min_num_inliers = 50
    # COLMAP's pixel thresholds suit photos of ~1000-3000 px; on video frames a few hundred px wide they
    # let moving features that escaped the masks in. Scale them with the image (floors keep them sane).
    side = max(width, height) / 1000.0
    options.mapper.abs_pose_max_error = max(2.0, 12.0 * side)
    options.mapper.filter_max_reproj_error = max(1.5, 4.0 * side)
    options.triangulation.merge_max_reproj_error = max(1.5, 4.0 * side)
    options.triangulation.complete_max_reproj_error = max(1.5, 4.0 * side)
    if not refine_focal:
        options.ba_refine_focal_length = False
        options.ba_refine_extra_params = False
        options.ba_refine_principal_point = False
    return options


FEATURES_VERSION = 3
"""Part of the feature database's key: bumped when extraction or matching options change (2: loop pairs,
3: masked from one unmasked extraction)."""

SEQUENTIAL_OVERLAP = 10
"""Sequential matching: every frame against the next 10, and (quadratic overlap) those 16, 32, 64, ... on."""

LOOP_MIN_FRAMES, LOOP_STRIDE, LOOP_CANDIDATES, LOOP_MIN_SIMILARITY = 100, 5, 3, 0.6
"""Loop matching, on clips longer than LOOP_MIN_FRAMES (shorter ones are covered by the sequential
offsets): every LOOP_STRIDE-th frame against the LOOP_CANDIDATES most similar others of those (beyond
the sequential overlap, not already matched), when their thumbnails correlate this well."""


def _feature_database(frames_dir: Path, image_names: list[str], masks: np.ndarray | None, work: Path, reader,
                      threads: int, extraction_threads: int = 1) -> Path:
    """WS/sfm/features.db: SIFT features (moving regions masked) and sequentially matched, verified pairs,
    computed once for these frames, masks and camera model and reused by every later try (focal starts,
    the held-focal mapping, initial pairs): each try copies it and sets its own focal start. Written
    under another name and renamed when complete, so an interrupted extraction is redone, not reused.

    The features come from :func:`_unmasked_features`, those in moving regions dropped as COLMAP's own
    masking drops them (the same keypoints and descriptors: COLMAP masks after extracting): a second SfM
    pass with sharper masks extracts nothing again. The matching runs on ``threads``; on several it is
    not repeatable (its verified geometries differed in 2 of 297 pairs)."""
    import pycolmap

    frame_files = _frame_files(frames_dir, image_names)
    digest = hashlib.blake2b(digest_size=12)
    digest.update(json.dumps([FEATURES_VERSION, frame_files, reader.camera_model,
                              reader.camera_params if reader.camera_model == "PINHOLE" else None]).encode())
    if masks is not None:
        digest.update(np.packbits(np.asarray(masks, bool)).tobytes())
    key = digest.hexdigest()
    cached, record = work / "features.db", work / "features.json"
    if _cached_database(cached, record, key):
        log.info("sfm: features and matches reused from %s", cached)
        return cached
    start = time.perf_counter()
    unmasked = _unmasked_features(frames_dir, frame_files, work, reader, extraction_threads)
    partial = work / "features.partial.db"
    _copy_database(unmasked, partial)
    db = pycolmap.Database.open(str(partial))
    try:
        if reader.camera_params:  # this camera, as COLMAP enters given parameters: a prior focal length
            _set_camera(db, [float(v) for v in reader.camera_params.split(",")])
        if masks is not None:
            _drop_masked_features(db, image_names, masks)
    finally:
        db.close()
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = threads
    pairing = pycolmap.SequentialPairingOptions()
    pairing.overlap = SEQUENTIAL_OVERLAP
    pairing.quadratic_overlap = True
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = 0  # COLMAP's default (-1) seeds from the clock: runs would differ
    with colmap_log(work / "colmap.log"):
        pycolmap.match_sequential(partial, matching_options=matching, pairing_options=pairing,
                                  verification_options=verification, device=pycolmap.Device.cpu)
    loops = loop_pairs(frames_dir, image_names, masks) if len(image_names) > LOOP_MIN_FRAMES else []
    if loops:
        pair_list = work / "loop_pairs.txt"
        pair_list.write_text("".join(f"{image_names[a]} {image_names[b]}\n" for a, b in loops))
        imported = pycolmap.ImportedPairingOptions()
        imported.match_list_path = str(pair_list)
        with colmap_log(work / "colmap.log"):
            pycolmap.match_image_pairs(partial, matching_options=matching, pairing_options=imported,
                                       verification_options=verification, device=pycolmap.Device.cpu)
        log.info("sfm: %d loop pairs matched (frames far apart that look alike)", len(loops))
    _store_database(partial, cached, record, key)
    log.info("sfm: features extracted and matched in %.1f s", time.perf_counter() - start)
    return cached


SQLITE_SIDECARS = ("-journal", "-wal", "-shm")
"""What SQLite keeps beside a database while it writes. A process killed mid-write leaves its journal; SQLite
replays a journal onto whatever database then has that name, so a fresh copy put there reads as "database disk
image is malformed"."""


def _remove_database(path: Path) -> None:
    """A database file and its SQLite side files gone."""
    for suffix in ("", *SQLITE_SIDECARS):
        Path(f"{path}{suffix}").unlink(missing_ok=True)


def _copy_database(source: Path, target: Path) -> None:
    """``target`` a fresh copy of the database ``source``, without any side file an earlier ``target`` left."""
    _remove_database(target)
    shutil.copyfile(source, target)


def _cached_database(cached: Path, record: Path, key: str) -> bool:
    """Whether ``cached`` is a complete database for ``key``: its record (JSON) says so and no write to it was
    cut short (no side file beside it)."""
    if not cached.is_file() or any(Path(f"{cached}{suffix}").exists() for suffix in SQLITE_SIDECARS):
        return False
    try:
        return json.loads(record.read_text()).get("key") == key
    except (OSError, ValueError, AttributeError):
        return False


def _store_database(partial: Path, cached: Path, record: Path, key: str) -> None:
    """The complete database ``partial`` becomes ``cached`` for ``key``. The old record goes first, so that a
    stop between the two steps leaves no record naming content the file no longer has."""
    record.unlink(missing_ok=True)
    _remove_database(cached)
    os.replace(partial, cached)
    atomic_write_json(record, {"key": key})


def _frame_files(frames_dir: Path, image_names: list[str]) -> list:
    """Each frame file's name, size and modification time: part of the feature databases' keys, so that
    frames written again (another video in the same folder) are extracted again."""
    stats = [(frames_dir / name).stat() for name in image_names]
    return [(name, stat.st_size, stat.st_mtime_ns) for name, stat in zip(image_names, stats, strict=True)]


def _set_camera(db, params: list[float]) -> None:
    """Every camera of an open database given ``params`` as a prior (COLMAP's own entry of given parameters)."""
    for camera in db.read_all_cameras():
        camera.params = params
        camera.has_prior_focal_length = True
        db.update_camera(camera)


def _unmasked_features(frames_dir: Path, frame_files: list, work: Path, reader, extraction_threads: int) -> Path:
    """WS/sfm/features_unmasked.db: the frames (``frame_files``: :func:`_frame_files`) and their SIFT
    features over the whole frame, no matches; extracted once for these frame files and camera model
    (its parameters are set per use). The features are extracted on ``extraction_threads``; the frames
    are entered into the database in order first, so that the ids do not depend on which thread
    finishes first: the database is then the same to the last bit as one thread's (the 60-frame room at
    224x384: extraction 10.0 -> 5.3 s on 2 threads)."""
    import pycolmap

    key = hashlib.blake2b(json.dumps([FEATURES_VERSION, frame_files, reader.camera_model,
                                      bool(reader.camera_params)]).encode(), digest_size=12).hexdigest()
    image_names = [name for name, *_ in frame_files]
    cached, record = work / "features_unmasked.db", work / "features_unmasked.json"
    if _cached_database(cached, record, key):
        return cached
    work.mkdir(parents=True, exist_ok=True)
    partial = work / "features_unmasked.partial.db"
    _remove_database(partial)
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = extraction_threads
    extraction.sift.max_num_features = 4096
    pycolmap.Database.open(str(partial)).close()  # an empty database, for the frames to be entered in order
    with colmap_log(work / "colmap.log"):
        pycolmap.import_images(partial, frames_dir, camera_mode=pycolmap.CameraMode.SINGLE, image_names=image_names,
                               options=reader)
        pycolmap.extract_features(partial, frames_dir, image_names=image_names,
                                  camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                                  extraction_options=extraction, device=pycolmap.Device.cpu)
    _store_database(partial, cached, record, key)
    return cached


def _drop_masked_features(db, image_names: list[str], masks: np.ndarray) -> None:
    """Remove the keypoints (and descriptors) on moving pixels from an open database, as COLMAP's
    ``mask_path`` does: a keypoint at (x, y) in COLMAP's pixel coordinates is dropped when the mask is
    set at (int(y), int(x))."""
    import pycolmap

    moving = {name: np.asarray(mask, bool) for name, mask in zip(image_names, masks, strict=True)}
    features = {}
    for image in db.read_all_images():
        keypoints, descriptors = db.read_keypoints(image.image_id), db.read_descriptors(image.image_id)
        mask = moving[image.name]
        x = np.clip(keypoints[:, 0].astype(int), 0, mask.shape[1] - 1)
        y = np.clip(keypoints[:, 1].astype(int), 0, mask.shape[0] - 1)
        keep = ~mask[y, x]
        features[image.image_id] = (keypoints[keep],
                                    pycolmap.FeatureDescriptors(descriptors.type, descriptors.data[keep]))
    db.clear_keypoints()
    db.clear_descriptors()
    for image_id, (keypoints, descriptors) in features.items():
        db.write_keypoints(image_id, keypoints)
        db.write_descriptors(image_id, descriptors)


def sequential_offsets(n: int, overlap: int = SEQUENTIAL_OVERLAP) -> set[int]:
    """Frame offsets sequential matching with quadratic overlap pairs: 1..overlap and the powers of two."""
    return {k for k in range(1, n) if k <= overlap or (k & (k - 1)) == 0}


def loop_pairs(frames_dir: Path, image_names: list[str], masks: np.ndarray | None) -> list[tuple[int, int]]:
    """Loop-closure candidates: pairs of frames far apart in the clip that look alike (a camera coming back
    to where it was), which sequential matching never pairs; COLMAP's verification then keeps those
    whose features agree geometrically. Every LOOP_STRIDE-th frame is compared, by the correlation of a
    40 x 24 grey thumbnail of its static pixels, with every other one more than the sequential overlap
    away; each keeps its LOOP_CANDIDATES best above LOOP_MIN_SIMILARITY. COLMAP's own loop detection
    needs a vocabulary-tree file; this needs nothing and costs a few milliseconds a frame."""
    import cv2

    n = len(image_names)
    keys = list(range(0, n, LOOP_STRIDE))
    if len(keys) < 3:
        return []
    thumbs = []
    for k in keys:
        grey = cv2.cvtColor(read_image(frames_dir / image_names[k]), cv2.COLOR_RGB2GRAY).astype(np.float32)
        weight = np.ones_like(grey) if masks is None else (~np.asarray(masks[k], bool)).astype(np.float32)
        small, small_weight = (cv2.resize(x, (40, 24), interpolation=cv2.INTER_AREA) for x in (grey, weight))
        value = np.where(small_weight > 0.5, small / np.maximum(small_weight, 1e-6), np.nan)
        value = np.nan_to_num(value - np.nanmean(value)) if np.isfinite(value).any() else np.zeros_like(value)
        norm = np.linalg.norm(value)
        thumbs.append(value.ravel() / norm if norm > 0 else value.ravel())
    similarity = np.stack(thumbs) @ np.stack(thumbs).T
    matched = sequential_offsets(n)
    pairs = set()
    for a, i in enumerate(keys):
        far = [(similarity[a, b], j) for b, j in enumerate(keys)
               if abs(j - i) > SEQUENTIAL_OVERLAP and abs(j - i) not in matched]
        for value, j in sorted(far, reverse=True)[:LOOP_CANDIDATES]:
            if value >= LOOP_MIN_SIMILARITY:
                pairs.add((min(i, j), max(i, j)))
    return sorted(pairs)


def init_pairs(n: int, overlap: int = SEQUENTIAL_OVERLAP) -> list[tuple[int, int] | None]:
    """Initial image pairs to try (COLMAP ids, 1-based): COLMAP's own choice, then wide pairs.

    COLMAP's choice on short video can be a narrow pair that converges to a wrong solution (seen on the
    TUM desk clip: 23% trajectory error, 1.45% from a wide pair), so wide pairs are mapped too and the
    reconstruction that registers most frames with the smallest reprojection error is kept. The offsets
    are ones sequential matching with quadratic overlap has matched (<= overlap, or a power of two).
    """
    offsets = sorted(sequential_offsets(n, overlap))
    k = max(k for k in offsets if k <= 16) if offsets else 0
    pairs: list[tuple[int, int] | None] = [None]
    if k >= 4:
        pairs.append((1, 1 + k))
        mid = (n - k) // 2 + 1
        if mid > 1:
            pairs.append((mid, mid + k))
    return pairs


FORCED_PAIR_FACTOR, FORCED_PAIR_MIN_SECONDS, FORCED_PAIR_COVERAGE = 3.0, 20.0, 0.95
"""A mapping from a forced initial pair is stopped (its process ended; it counts as finding nothing) once it has run
FORCED_PAIR_FACTOR times as long as COLMAP's own mapping took, and at least FORCED_PAIR_MIN_SECONDS, when
COLMAP's own registered at least FORCED_PAIR_COVERAGE of the frames. Good mappings from forced pairs take
1.5-1.8x as long as COLMAP's own (the synthetic room's 60 frames at 224x384: 8 s COLMAP's own, 12-15 s
the forced pairs') and are not stopped; a pair that COLMAP finds unsuitable and starts from anyway, with
relaxed thresholds, grows its model through failing bundle adjustments and ended with no model after
79 s there. Only a stopped mapping depends on the machine's speed: what it would have found is not
looked at."""


def _best_mapping(job: SfMJob, database: Path, work: Path, refine_focal: bool):
    """The reconstruction, among those mapped from each of :func:`init_pairs`, that registers the most
    frames with the smallest reprojection error (the first of equals); ``job.parallel`` mappings at once,
    each in a process of its own (:mod:`dynadepth.prepare.colmap_mapping`), a forced pair's stopped when it
    runs far longer than COLMAP's own (FORCED_PAIR_FACTOR)."""
    pairs = init_pairs(len(job.names))
    waiting = list(enumerate(pairs))
    running: dict[int, tuple[subprocess.Popen, float]] = {}
    results: dict[int, dict] = {}
    stopped: list[int] = []  # the forced pairs' mappings ended at the bound
    own_seconds, bound = None, None
    colmap_log_path = job.work / "colmap.log"
    bar = Progress("cameras (SfM mapping)", len(job.names), "frames registered", log)
    with open(colmap_log_path, "a") as colmap_output:
        try:
            while waiting or running:
                while waiting and len(running) < max(1, job.parallel):
                    k, pair = waiting.pop(0)
                    running[k] = (_start_mapping(job, database, work / f"mapping_{k}", pair, refine_focal,
                                                 colmap_output), time.monotonic())
                time.sleep(0.05)
                most = max((_registered_so_far(work / f"mapping_{k}") for k in running), default=0)
                bar.update(max(min(most, len(job.names)) - bar.done, 0),
                           f"{len(results)} of {len(pairs)} initial pairs mapped")
                for k, (process, started) in list(running.items()):
                    if process.poll() is None:
                        if bound is not None and time.monotonic() - started > bound:
                            process.kill()
                            process.wait()
                            stopped.append(k)
                            results[k] = {}
                            del running[k]
                        continue
                    del running[k]
                    results[k] = _mapped(work / f"mapping_{k}", pairs[k], process.returncode, colmap_log_path)
                    if k == 0:
                        own_seconds = time.monotonic() - started
                        own = max((recon.num_reg_images() for recon in results[0].values()), default=0)
                        bound = (max(FORCED_PAIR_FACTOR * own_seconds, FORCED_PAIR_MIN_SECONDS)
                                 if own >= FORCED_PAIR_COVERAGE * len(job.names) else float("inf"))
        finally:  # Ctrl-C or an error: no mapping outlives the run
            for process, _ in running.values():
                process.kill()
                process.wait()
            bar.__exit__()
    for k in stopped:
        log.info("sfm: the mapping from initial pair %s stopped after %.0f s (%gx COLMAP's own, %.1f s)", pairs[k],
                 bound, FORCED_PAIR_FACTOR, own_seconds)
    best, best_key = None, None
    for k, pair in enumerate(pairs):
        shutil.rmtree(work / f"mapping_{k}", ignore_errors=True)
        if not results[k]:
            log.debug("sfm: mapping from pair %s found no model", pair)
        for recon in results[k].values():
            key = (recon.num_reg_images(), -recon.compute_mean_reprojection_error())
            log.debug("sfm: init pair %s: %d registered, %.3f px", pair or "auto", key[0], -key[1])
            if best_key is None or key > best_key:
                best, best_key = recon, key
    return best


def _registered_so_far(out: Path) -> int:
    """How many frames a running mapping has registered (its progress file; 0 before the first)."""
    try:
        return int((out / PROGRESS_FILE).read_text())
    except (OSError, ValueError):
        return 0


def _start_mapping(job: SfMJob, database: Path, out: Path, pair: tuple[int, int] | None, refine_focal: bool,
                   colmap_output) -> subprocess.Popen:
    """COLMAP's incremental mapping from ``pair`` (None: COLMAP's own choice) into ``out``, started in a
    process of its own, its log appended to ``colmap_output``."""
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    options = _mapper_options(job, refine_focal)
    if pair is not None:  # one model from this pair: COLMAP's own mapping looks for further models
        options.init_image_id1, options.init_image_id2 = pair
        # (a pair COLMAP could not start a good model from went on to start model after model from
        # others until the time bound: 156 s instead of 57 on a 60-frame clip)
        options.multiple_models = False
    own_database = out / "database.db"  # SQLite locks a database that two processes open
    _copy_database(database, own_database)
    task = out / "task.pkl"
    task.write_bytes(pickle.dumps({"database": str(own_database), "images": str(job.frames_dir), "output": str(out),
                                   "options": options, "parent": os.getpid()}))
    # the child imports dynadepth and pycolmap from where this process did
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(path for path in sys.path if path and os.path.isdir(path)))
    return subprocess.Popen([sys.executable, "-m", "dynadepth.prepare.colmap_mapping", str(task)],
                            stdin=subprocess.DEVNULL, stdout=colmap_output, stderr=colmap_output, env=env)


def _mapped(out: Path, pair: tuple[int, int] | None, returncode: int, colmap_log_path: Path) -> dict:
    """The models a finished mapping process wrote to ``out`` (0, 1, ...), by their index."""
    import pycolmap

    error = out / "error.txt"
    if returncode != 0:  # expected of a forced pair COLMAP cannot start from, not of COLMAP's own mapping
        log.log(logging.DEBUG if pair else logging.WARNING, "sfm: the mapping from initial pair %s failed (exit "
                "status %d): %s", pair or "auto", returncode, error.read_text().strip() if error.is_file()
                else f"see {colmap_log_path}")
        return {}
    folders = sorted((d for d in out.iterdir() if d.is_dir() and d.name.isdigit()), key=lambda d: int(d.name))
    return {int(d.name): pycolmap.Reconstruction(str(d)) for d in folders}


def cameras_from_reconstruction(recon, names: list[str]) -> Cameras:
    cams = from_reconstruction(recon, names, source="sfm")
    missing = [names[i] for i in np.flatnonzero(~cams.registered)]
    if missing:
        log.warning("sfm: %d frames not registered: %s", len(missing), ", ".join(missing[:10]))
    return cams


def write_sparse_depth(recon, names: list[str], folder: Path, keep: set[int] | None = None) -> None:
    """Each registered frame's depth at its observed 3D points (only the point ids in ``keep`` when given)."""
    by_name = {im.name: im for im in recon.images.values()}
    for name in names:
        image = by_name.get(f"{name}.png")
        if image is None or not image.has_pose:
            continue
        T = np.array(image.cam_from_world().matrix())
        uv, depth = [], []
        for p in image.points2D:
            if p.has_point3D() and (keep is None or p.point3D_id in keep):
                X = recon.points3D[p.point3D_id].xyz
                z = T[2, :3] @ X + T[2, 3]
                if z > 0:
                    uv.append(from_colmap(p.xy))
                    depth.append(z)
        save_npz(folder / f"{name}.npz", uv=np.array(uv, np.float32).reshape(-1, 2),
                 depth=np.array(depth, np.float32))


def read_sparse_depth(folder: Path, name: str) -> tuple[np.ndarray, np.ndarray] | None:
    path = folder / f"{name}.npz"
    if not path.is_file():
        return None
    with np.load(path) as data:
        return data["uv"], data["depth"]
