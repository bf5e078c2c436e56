"""COLMAP's incremental mappings: the mapper's options, the initial pairs tried, each mapping in a process
of its own (:mod:`dynadepth.prepare.colmap_mapping`) so that a stop takes effect at once, several side by
side, and the best model kept."""

from __future__ import annotations

import logging
import math
import os
import pickle
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dynadepth.prepare.colmap_mapping import PROGRESS_FILE
from dynadepth.prepare.sfm.database import SEQUENTIAL_OVERLAP, copy_database, sequential_offsets
from dynadepth.progress import Progress

log = logging.getLogger(__name__)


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


MAPPING_SECONDS, MAPPING_SECONDS_PER_FRAME = 30, 2


"""The most one incremental mapping may run: this plus this per frame (a 20-frame clip maps in a few
seconds, a 300-frame one in about 3 minutes)."""


def mapper_options(job: SfMJob, refine_focal: bool):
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


def best_mapping(job: SfMJob, database: Path, work: Path, refine_focal: bool):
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
                    running[k] = (start_mapping(job, database, work / f"mapping_{k}", pair, refine_focal,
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
            if not math.isfinite(key[1]):  # a model that ran off; NaN would also break the ranking
                continue
            if best_key is None or key > best_key:
                best, best_key = recon, key
    return best


def _registered_so_far(out: Path) -> int:
    """How many frames a running mapping has registered (its progress file; 0 before the first)."""
    try:
        return int((out / PROGRESS_FILE).read_text())
    except (OSError, ValueError):
        return 0


def start_mapping(job: SfMJob, database: Path, out: Path, pair: tuple[int, int] | None, refine_focal: bool,
                   colmap_output) -> subprocess.Popen:
    """COLMAP's incremental mapping from ``pair`` (None: COLMAP's own choice) into ``out``, started in a
    process of its own, its log appended to ``colmap_output``."""
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    options = mapper_options(job, refine_focal)
    if pair is not None:  # one model from this pair: COLMAP's own mapping looks for further models
        options.init_image_id1, options.init_image_id2 = pair
        # (a pair COLMAP could not start a good model from went on to start model after model from
        # others until the time bound: 156 s instead of 57 on a 60-frame clip)
        options.multiple_models = False
    own_database = out / "database.db"  # SQLite locks a database that two processes open
    copy_database(database, own_database)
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
