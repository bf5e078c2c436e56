"""The feature database SfM maps from (WS/sfm/features.db): SIFT features with the moving regions masked,
sequential (quadratic-overlap) and loop matching, computed once per frames, masks and camera model and
copied for every try; SQLite written and replaced so that a killed writer leaves nothing that is read
back (its -journal, -wal and -shm files)."""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import time
from pathlib import Path

import numpy as np

from dynadepth.io.atomic import atomic_write_json
from dynadepth.io.images import read_image
from dynadepth.prepare.cameras import to_colmap
from dynadepth.prepare.sfm.colmap import colmap_log

log = logging.getLogger(__name__)


def reader_options(K: np.ndarray | None, focal: float | None, centre: tuple[float, float]):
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


FEATURES_VERSION = 4


"""Part of the feature database's key: bumped when extraction or matching options change (2: loop pairs,
3: masked from one unmasked extraction, 4: the lower peak threshold on plain frames)."""


SIFT_PEAK_THRESHOLDS: tuple[float | None, ...] = (None, 0.002)


"""SIFT's peak (contrast) thresholds, tried in turn while the frames have too few keypoints: COLMAP's
default (None: 0.02 / 3, about 0.0067), then one that also keeps the faint extrema of plain walls and floors."""


FEW_KEYPOINTS_PER_MEGAPIXEL = 4000


"""Fewer SIFT keypoints than this on the median frame (per million pixels; about 460 at 448x256) means
plain surfaces, and the features are extracted again at the next, lower peak threshold. Real footage at
that size gives 1000-1400 at the default threshold; rendered rooms with plain painted walls 140-360, on which
COLMAP registered 9 of 48 frames at the default and all 48 at 0.002."""


SEQUENTIAL_OVERLAP = 10


"""Sequential matching: every frame against the next 10, and (quadratic overlap) those 16, 32, 64, ... on."""


LOOP_MIN_FRAMES, LOOP_STRIDE, LOOP_CANDIDATES, LOOP_MIN_SIMILARITY = 100, 5, 3, 0.6


"""Loop matching, on clips longer than LOOP_MIN_FRAMES (shorter ones are covered by the sequential
offsets): every LOOP_STRIDE-th frame against the LOOP_CANDIDATES most similar others of those (beyond
the sequential overlap, not already matched), when their thumbnails correlate this well."""


def feature_database(frames_dir: Path, image_names: list[str], masks: np.ndarray | None, work: Path, reader,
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
    if cached_database(cached, record, key):
        log.info("sfm: features and matches reused from %s", cached)
        return cached
    start = time.perf_counter()
    unmasked = _unmasked_features(frames_dir, frame_files, work, reader, extraction_threads)
    partial = work / "features.partial.db"
    copy_database(unmasked, partial)
    db = pycolmap.Database.open(str(partial))
    try:
        if reader.camera_params:  # this camera, as COLMAP enters given parameters: a prior focal length
            set_camera(db, [float(v) for v in reader.camera_params.split(",")])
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


def remove_database(path: Path) -> None:
    """A database file and its SQLite side files gone."""
    for suffix in ("", *SQLITE_SIDECARS):
        Path(f"{path}{suffix}").unlink(missing_ok=True)


def copy_database(source: Path, target: Path) -> None:
    """``target`` a fresh copy of the database ``source``, without any side file an earlier ``target`` left."""
    remove_database(target)
    shutil.copyfile(source, target)


def cached_database(cached: Path, record: Path, key: str) -> bool:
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
    remove_database(cached)
    os.replace(partial, cached)
    atomic_write_json(record, {"key": key})


def _frame_files(frames_dir: Path, image_names: list[str]) -> list:
    """Each frame file's name, size and modification time: part of the feature databases' keys, so that
    frames written again (another video in the same folder) are extracted again."""
    stats = [(frames_dir / name).stat() for name in image_names]
    return [(name, stat.st_size, stat.st_mtime_ns) for name, stat in zip(image_names, stats, strict=True)]


def set_camera(db, params: list[float]) -> None:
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
    224x384: extraction 10.0 -> 5.3 s on 2 threads). Frames of plain surfaces, whose median keypoint count
    is below FEW_KEYPOINTS_PER_MEGAPIXEL, are extracted again at the next of SIFT_PEAK_THRESHOLDS."""
    key = hashlib.blake2b(json.dumps([FEATURES_VERSION, frame_files, reader.camera_model,
                                      bool(reader.camera_params)]).encode(), digest_size=12).hexdigest()
    image_names = [name for name, *_ in frame_files]
    cached, record = work / "features_unmasked.db", work / "features_unmasked.json"
    if cached_database(cached, record, key):
        return cached
    work.mkdir(parents=True, exist_ok=True)
    partial = work / "features_unmasked.partial.db"
    for n, threshold in enumerate(SIFT_PEAK_THRESHOLDS):
        remove_database(partial)
        median, pixels = _extract(partial, frames_dir, image_names, reader, extraction_threads, threshold)
        enough = FEW_KEYPOINTS_PER_MEGAPIXEL * pixels / 1e6
        if median >= enough or n == len(SIFT_PEAK_THRESHOLDS) - 1:
            break
        log.info("sfm: %d SIFT keypoints on the median frame (fewer than %d: plain surfaces); extracting again "
                 "at peak threshold %g", median, round(enough), SIFT_PEAK_THRESHOLDS[n + 1])
    log.info("sfm: %d SIFT keypoints on the median frame (peak threshold %s)", median,
             "COLMAP's default" if threshold is None else f"{threshold:g}")
    _store_database(partial, cached, record, key)
    return cached


def _extract(database: Path, frames_dir: Path, image_names: list[str], reader, extraction_threads: int,
             peak_threshold: float | None) -> tuple[int, int]:
    """Frames and their SIFT features into a new ``database`` (``peak_threshold`` None: COLMAP's default);
    returns the median frame's keypoint count and the frames' pixel count (from the shared camera)."""
    import pycolmap

    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = extraction_threads
    extraction.sift.max_num_features = 4096
    if peak_threshold is not None:
        extraction.sift.peak_threshold = peak_threshold
    pycolmap.Database.open(str(database)).close()  # an empty database, for the frames to be entered in order
    with colmap_log(database.parent / "colmap.log"):
        pycolmap.import_images(database, frames_dir, camera_mode=pycolmap.CameraMode.SINGLE, image_names=image_names,
                               options=reader)
        pycolmap.extract_features(database, frames_dir, image_names=image_names,
                                  camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                                  extraction_options=extraction, device=pycolmap.Device.cpu)
    db = pycolmap.Database.open(str(database))
    try:
        counts = [db.num_keypoints_for_image(image.image_id) for image in db.read_all_images()]
        camera = db.read_all_cameras()[0]
    finally:
        db.close()
    return (int(np.median(counts)) if counts else 0), int(camera.width * camera.height)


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
