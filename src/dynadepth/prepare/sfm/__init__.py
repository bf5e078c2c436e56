"""Structure from motion with pycolmap, moving regions masked out of the features.

SIFT features (COLMAP skips pixels where its mask is black: our moving regions), sequential matching
with quadratic overlap (frames i+1, i+2, i+4, i+8, ...: the wide-baseline pairs), incremental mapping
with one shared pinhole camera, fixed when ``--intrinsics`` are given, refined otherwise. Writes the
COLMAP database and model under WS/sfm/, the sparse depth of each registered frame
(WS/sfm/sparse/frame_0001.npz: ``uv`` (M, 2) pixel coordinates, ``depth`` (M,)) and returns the
cameras. Unregistered frames at the ends are flagged for trimming; in the middle their poses are
interpolated; fewer than half registered is an error that says what to try. COLMAP's own log goes to
WS/sfm/colmap.log.

The rooms: :mod:`.colmap` (COLMAP's log, SfMError), :mod:`.database` (features and matches),
:mod:`.mapping` (the incremental mappings), :mod:`.sparse` (sparse depth); this module: the focal policy
and the two passes.
"""

from __future__ import annotations

import logging
import shutil
from pathlib import Path

import numpy as np

from dynadepth.prepare.cameras import Cameras, to_colmap
from dynadepth.prepare.sfm import database as sfm_db
from dynadepth.prepare.sfm import mapping as sfm_mapping
from dynadepth.prepare.sfm.colmap import SFM_HELP, SfMError, colmap_log
from dynadepth.prepare.sfm.mapping import SfMJob
from dynadepth.prepare.sfm.sparse import cameras_from_reconstruction, read_sparse_depth, write_sparse_depth

log = logging.getLogger(__name__)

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


def _run_sfm_once(job: SfMJob, K: np.ndarray | None, focal: float | None, refine_focal: bool = True,
                  out: Path | None = None) -> tuple[Cameras, float]:
    """One reconstruction into ``out`` (default the working folder): model/ and sparse/, and the try's own
    copy of the feature database; returns the cameras and the mean reprojection error (px)."""
    import pycolmap

    out = out or job.work
    out.mkdir(parents=True, exist_ok=True)
    pycolmap.set_random_seed(0)
    centre = ((job.size[1] - 1) / 2, (job.size[0] - 1) / 2)  # a guessed principal point: the image centre
    reader = sfm_db.reader_options(K, focal, centre)
    database = out / "database.db"
    features = sfm_db.feature_database(job.frames_dir, [f"{n}.png" for n in job.names], job.masks, job.work, reader,
                                       job.threads, job.threads * job.parallel)
    sfm_db.copy_database(features, database)
    if K is None and focal is not None:  # this try's focal start, on the features and matches of the first
        db = pycolmap.Database.open(str(database))
        try:
            sfm_db.set_camera(db, [focal, *to_colmap(centre)])
        finally:
            db.close()
    recon = sfm_mapping.best_mapping(job, database, out, refine_focal=K is None and refine_focal)
    if recon is None:
        raise SfMError(f"{job.work}: COLMAP reconstructed nothing from {len(job.names)} frames ({SFM_HELP})")
    if K is None and not refine_focal:  # the focal held during mapping is refined once, at the end
        with colmap_log(job.work / "colmap.log"):
            _final_adjustment(job, recon, refine_focal=True)
    return _written(job, recon, out)


def _final_adjustment(job: SfMJob, recon, refine_focal: bool) -> None:
    """One bundle adjustment of ``recon``'s poses, points and (``refine_focal``) focal length, then, as
    COLMAP's mapper does after each adjustment, the points that ran off (one at 7e153 px on a 16-frame
    room), stand behind a camera or on too narrow an angle leave the model and the others' errors are
    updated."""
    import pycolmap

    adjustment = pycolmap.BundleAdjustmentOptions()
    adjustment.refine_focal_length = refine_focal
    adjustment.refine_principal_point = adjustment.refine_extra_params = False
    adjustment.print_summary = False
    pycolmap.bundle_adjustment(recon, adjustment)
    mapper = sfm_mapping.mapper_options(job, refine_focal=False)
    pycolmap.ObservationManager(recon).filter_all_points3D(mapper.mapper.filter_max_reproj_error,
                                                           mapper.mapper.filter_min_tri_angle)
    recon.update_point_3d_errors()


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
    error = float(recon.compute_mean_reprojection_error())
    log.info("sfm: %d of %d frames registered, %d points, mean reprojection error %.2f px", count, n,
             recon.num_points3D(), error)
    if count < n / 2:
        raise SfMError(f"{job.work}: COLMAP registered only {count} of {n} frames (fewer than half), too few "
                       f"to trust the poses ({SFM_HELP})")
    most = sfm_mapping.mapper_options(job, refine_focal=False).mapper.filter_max_reproj_error
    if not np.isfinite(error) or error > most:  # COLMAP's mapper keeps no point above this: the model diverged
        raise SfMError(f"{job.work}: COLMAP's model diverged (mean reprojection error {error:.3g} px, where its "
                       f"mapper keeps no point above {most:g} px) ({SFM_HELP})")
    return cams, error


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
    database = sfm_db.feature_database(frames_dir, [f"{n}.png" for n in names], masks, work,
                                 sfm_db.reader_options(K, None if K is not None else focal, centre), threads,
                                 threads * parallel)
    out = work / "refit"
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    try:
        with colmap_log(work / "colmap.log"):
            recon = pycolmap.triangulate_points(first, database, frames_dir, out / "triangulated", clear_points=True,
                                                options=sfm_mapping.mapper_options(job, refine_focal=False))
            _final_adjustment(job, recon, refine_focal=K is None)
    except Exception as exc:  # a database COLMAP cannot triangulate from: map the clip again instead
        shutil.rmtree(out, ignore_errors=True)
        return again(f"triangulating from the first poses failed ({exc})")
    log.info("sfm: points triangulated again from the first poses with the sharper masks, then adjusted")
    try:
        cams, _ = _written(job, recon, work)
    except SfMError as exc:  # the adjustment diverged: map the clip again instead
        shutil.rmtree(out, ignore_errors=True)
        return again(str(exc).split(" (")[0])
    shutil.rmtree(out, ignore_errors=True)
    return cams


__all__ = ["SFM_HELP", "SfMError", "SfMJob", "colmap_log", "read_sparse_depth", "refit_sfm", "run_sfm",
           "write_sparse_depth"]
