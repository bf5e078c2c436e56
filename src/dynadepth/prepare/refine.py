"""Camera refinement with dense flow tracks: a bundle adjustment of the SfM poses on the static pixels' flow.

COLMAP reconstructs a clip from a few hundred SIFT tracks (about 550 points for the synthetic room's 48
frames at 128x224), and the poses it finds are accurate overall but jittery from frame to frame: there the
camera's step between neighbouring frames was 12.7% off in length (median; 6.7 degrees in direction) and
4.6% at 4 frames apart. The depth optimisation reads every frame pair's relative pose, so that jitter
becomes per-pair depth disagreement. The flow stage already gives dense correspondences: this module
turns them into tracks (grid points of each frame, followed by its forward-backward-consistent flow to
the frames 1-8 away, on pixels the motion masks call static), triangulates them with the SfM poses, adds
them to COLMAP's own SIFT tracks and runs COLMAP's bundle adjustment (Ceres, Cauchy loss, gauge fixed by
two cameras) over the registered frames. On the room the step errors fall to 7.1% and 2.2%
(docs/experiments.md). The flow-track points triangulated at least ``PRIOR_MIN_ANGLE`` wide also
join COLMAP's in the ``sfm`` prior's sparse depth.

A refinement that makes COLMAP's own SIFT points reproject clearly worse (more than
``SIFT_ERROR_GROWTH`` times their error before, plus 0.1 px) is discarded, keeping the SfM cameras.
A SIFT point the adjustment lost (ran off to a reprojection error above ``SIFT_RUNAWAY`` px: Ceres
now and then does this with a two-view point; seen once, before the adjustment ran on one thread, on
one run in three of the same problem) leaves the model and the comparison; more than ``SIFT_RUNAWAY_SHARE`` of them
(and more than one) discards the refinement too.
"""

from __future__ import annotations

import contextlib
import logging
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from dynadepth.io.flow_files import load_flow
from dynadepth.prepare.cameras import Cameras, K_from_colmap, from_reconstruction, to_colmap
from dynadepth.prepare.sfm.colmap import colmap_log
from dynadepth.prepare.sfm.sparse import write_sparse_depth

if TYPE_CHECKING:
    import pycolmap

log = logging.getLogger(__name__)

POINTS_PER_FRAME = 500  # grid points started in each frame (the grid's spacing follows the frame size)
MAX_REPROJECTION = 2.0  # px: tracks whose triangulation with the SfM poses reprojects worse are dropped
LOSS_SCALE = 1.0  # px: the Cauchy loss's scale
MAX_ITERATIONS = 300
FUNCTION_TOLERANCE = 1e-8
"""The adjustment stops once an iteration lowers the cost by less than this fraction. COLMAP's own setting, 0,
runs on until the cost stops changing at all: on the synthetic room's 60 frames at 224x384, 62 iterations
in 25 s, against 20 in 9 s at 1e-8, with camera centres 1e-7 of the trajectory's extent apart, the
focal length 1e-5 px apart and the same errors against the true cameras (1e-6, Ceres' default, stopped
at 11 iterations with the centres 4e-4 apart: too early)."""
SIFT_ERROR_GROWTH = 1.5
SIFT_RUNAWAY = 4.0  # px: COLMAP's own mapper drops points reprojecting worse than this
SIFT_RUNAWAY_SHARE = 0.01
PRIOR_MIN_ANGLE = 2.0  # degrees: flow-track points triangulated at least this wide join the `sfm` prior's points


def grid_spacing(size: tuple[int, int], points: int = POINTS_PER_FRAME) -> int:
    h, w = size
    return max(2, round(float(np.sqrt(h * w / points))))


def flow_tracks(flow_dir: Path, n: int, size: tuple[int, int], gaps: tuple[int, ...], masks: np.ndarray | None,
                usable: np.ndarray, spacing: int) -> tuple[np.ndarray, np.ndarray]:
    """Tracks of grid points: ``frames`` (T, M) int, -1 where a track has no observation, and ``xy``
    (T, M, 2) pixel coordinates (pixel centres at integers). Column 0 is the grid point in its own
    frame; the others its flow targets in the frames ``gaps`` away (both directions) where the flow
    passed its forward-backward check and both ends are static. Frames not ``usable`` take no part.
    """
    h, w = size
    ys, xs = np.mgrid[spacing // 2:h:spacing, spacing // 2:w:spacing]
    ys, xs = ys.ravel(), xs.ravel()
    grid = np.stack([xs, ys], axis=1).astype(np.float32)
    others = [s * k for k in gaps for s in (1, -1)]
    all_frames, all_xy = [], []
    for r in range(n):
        if not usable[r]:
            continue
        start_ok = np.ones(len(xs), bool) if masks is None else ~masks[r][ys, xs]
        frames = np.full((len(xs), 1 + len(others)), -1, np.int64)
        xy = np.zeros((len(xs), 1 + len(others), 2), np.float32)
        frames[:, 0], xy[:, 0] = r, grid
        for col, offset in enumerate(others, 1):
            j = r + offset
            pair = load_flow(flow_dir, r, j) if 0 <= j < n and usable[j] else None
            if pair is None:
                continue
            flow, valid = pair
            target = grid + flow[ys, xs]
            ok = valid[ys, xs] & start_ok
            if masks is not None:
                tx = np.clip(np.round(target[:, 0]).astype(int), 0, w - 1)
                ty = np.clip(np.round(target[:, 1]).astype(int), 0, h - 1)
                ok &= ~masks[j][ty, tx]
            frames[ok, col], xy[ok, col] = j, target[ok]
        keep = (frames[:, 1:] >= 0).sum(axis=1) >= 2  # three views at least
        all_frames.append(frames[keep])
        all_xy.append(xy[keep])
    if not all_frames:
        return np.zeros((0, 1 + len(others)), np.int64), np.zeros((0, 1 + len(others), 2), np.float32)
    return np.concatenate(all_frames), np.concatenate(all_xy)


def triangulate(frames: np.ndarray, xy: np.ndarray, projections: np.ndarray) -> np.ndarray:
    """(T, 3) points from the linear (DLT) triangulation of every track; missing views give zero rows."""
    P = projections[np.maximum(frames, 0)]  # (T, M, 3, 4)
    present = (frames >= 0)[..., None]
    rows_x = xy[..., 0:1] * P[:, :, 2] - P[:, :, 0]
    rows_y = xy[..., 1:2] * P[:, :, 2] - P[:, :, 1]
    A = np.concatenate([rows_x * present, rows_y * present], axis=1)  # (T, 2M, 4)
    _, _, vt = np.linalg.svd(A)
    X = vt[:, -1]
    with np.errstate(divide="ignore", invalid="ignore"):
        return X[:, :3] / X[:, 3:4]


def reprojection_errors(X: np.ndarray, frames: np.ndarray, xy: np.ndarray, K: np.ndarray,
                        cam_from_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per observation: pixel error (T, M) and depth (T, M) of each point in each view (NaN where missing)."""
    T = cam_from_world[np.maximum(frames, 0)]
    c = np.einsum("tmij,tj->tmi", T[..., :3, :3], X) + T[..., :3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K[0, 0] * c[..., 0] / c[..., 2] + K[0, 2]
        v = K[1, 1] * c[..., 1] / c[..., 2] + K[1, 2]
    error = np.hypot(u - xy[..., 0], v - xy[..., 1])
    missing = frames < 0
    return np.where(missing, np.nan, error), np.where(missing, np.nan, c[..., 2])


def refine_with_flow(model_dir: Path, names: list[str], flow_dir: Path, masks: np.ndarray | None,
                     gaps: tuple[int, ...], refine_focal: bool,
                     log_path: Path | None = None) -> tuple[pycolmap.Reconstruction, set[int]] | None:
    """Bundle-adjust the COLMAP model in ``model_dir`` with flow tracks added to its SIFT tracks
    (COLMAP's own log lines go to ``log_path`` when given).

    Returns (the refined pycolmap Reconstruction, the ids of its points that are COLMAP's SIFT
    points), or None when there was nothing to refine or the refinement was discarded.
    """
    import pycolmap

    start = time.perf_counter()
    recon = pycolmap.Reconstruction(str(model_dir))
    if recon.num_cameras() != 1:
        log.info("cameras: flow refinement skipped (the model has %d cameras)", recon.num_cameras())
        return None
    poses = _ModelPoses.read(recon, names)
    if poses.usable.sum() < 3:
        return None
    frames, xy, X = _good_flow_tracks(poses, flow_dir, names, gaps, masks)
    if frames is None:
        log.info("cameras: flow refinement skipped (no static flow tracks)")
        return None
    recon.update_point_3d_errors()  # a model file's stored errors may predate its last adjustment
    sift_error_before = recon.compute_mean_reprojection_error()
    refined, image_ids, sift_ids = _joint_model(recon, poses, names, frames, xy, X)
    summary = _bundle_adjust(refined, poses.camera, image_ids, refine_focal, log_path)
    refined.update_point_3d_errors()
    ordered = sorted(sift_ids)
    lost, accepted, sift_error_after = judge_sift_points(
        sift_error_before, np.array([refined.points3D[p].error for p in ordered]))
    for pid in np.array(ordered)[lost]:
        refined.delete_point3D(int(pid))
        sift_ids.discard(int(pid))
    flow_errors = np.array([p.error for pid, p in refined.points3D.items() if pid not in sift_ids])
    # Flow tracks the adjustment could not fit (a few run off towards infinity) leave the written model.
    for pid in [pid for pid, p in refined.points3D.items()
                if pid not in sift_ids and not (np.isfinite(p.error) and p.error <= MAX_REPROJECTION)]:
        refined.delete_point3D(pid)
    focal = float(next(iter(refined.cameras.values())).params[0])
    log.info("cameras: flow refinement with %d tracks (%.1f views each) and %d SIFT points in %.1f s (%s): "
             "SIFT points %.3f -> %.3f px, flow tracks median %.3f px, focal %.1f -> %.1f", len(frames),
             float((frames >= 0).sum(axis=1).mean()), len(sift_ids), time.perf_counter() - start,
             summary.termination_type.name.lower(), sift_error_before, sift_error_after,
             float(np.median(flow_errors)) if len(flow_errors) else float("nan"), float(poses.camera.params[0]),
             focal)
    if lost.any():
        log.info("cameras: %d of %d SIFT points ran off in the adjustment (reprojection error over %.0f px) "
                 "and leave the model", int(lost.sum()), len(lost), SIFT_RUNAWAY)
    if not accepted:
        worse = sift_error_after > SIFT_ERROR_GROWTH * sift_error_before + 0.1
        why = "made COLMAP's points reproject worse" if worse else \
            f"lost more than {100 * SIFT_RUNAWAY_SHARE:.0f}% of COLMAP's points"
        log.warning("cameras: the flow refinement %s (%.3f -> %.3f px, %d of %d lost); keeping the SfM cameras", why,
                    sift_error_before, sift_error_after, int(lost.sum()), len(lost))
        return None
    return refined, sift_ids


@dataclass
class _ModelPoses:
    """A one-camera COLMAP model's camera and the poses of the clip's frames (identity where unregistered)."""

    camera: pycolmap.Camera
    K: np.ndarray
    cam_from_world: np.ndarray  # (N, 4, 4)
    usable: np.ndarray  # (N,) bool: registered
    images: dict  # frame name -> pycolmap image

    @classmethod
    def read(cls, recon, names: list[str]) -> _ModelPoses:
        images = {Path(im.name).stem: im for im in recon.images.values() if im.has_pose}
        usable = np.array([name in images for name in names])
        camera = next(iter(recon.cameras.values()))
        cam_from_world = np.repeat(np.eye(4)[None], len(names), axis=0)
        for i, name in enumerate(names):
            if usable[i]:
                cam_from_world[i, :3] = np.array(images[name].cam_from_world().matrix())
        return cls(camera, K_from_colmap(camera), cam_from_world, usable, images)


def _good_flow_tracks(poses: _ModelPoses, flow_dir: Path, names: list[str], gaps: tuple[int, ...],
                      masks: np.ndarray | None):
    """The static flow tracks over the registered frames, triangulated with the model's poses, those
    that reproject within MAX_REPROJECTION in every view and lie in front of every camera: (frames, xy, X),
    or (None, None, None) when there are none."""
    size = (poses.camera.height, poses.camera.width)
    frames, xy = flow_tracks(flow_dir, len(names), size, gaps, masks, poses.usable, grid_spacing(size))
    if len(frames) == 0:
        return None, None, None
    K, cam_from_world = poses.K, poses.cam_from_world
    X = triangulate(frames, xy, np.einsum("ij,njk->nik", K, cam_from_world[:, :3]))
    error, depth = reprojection_errors(X, frames, xy, K, cam_from_world)
    good = np.all(np.isfinite(X), axis=1) & (np.nanmax(error, axis=1) <= MAX_REPROJECTION) & \
        (np.nanmin(depth, axis=1) > 0)
    return frames[good], xy[good], X[good]


def _joint_model(recon, poses: _ModelPoses, names: list[str], frames: np.ndarray, xy: np.ndarray, X: np.ndarray):
    """A new reconstruction with the model's camera and poses, its SIFT tracks and the flow tracks:
    (reconstruction, frame index -> image id, ids of the SIFT points)."""
    import pycolmap

    camera = poses.camera
    refined = pycolmap.Reconstruction()
    refined.add_camera_with_trivial_rig(camera)
    keypoints: list[list[np.ndarray]] = [[] for _ in names]
    tracks = []  # (xyz, [(frame, keypoint index)], is_sift)
    index = {name: i for i, name in enumerate(names)}
    for point in recon.points3D.values():
        elements = []
        for element in point.track.elements:
            image = recon.image(element.image_id)
            i = index[Path(image.name).stem]
            keypoints[i].append(np.asarray(image.points2D[element.point2D_idx].xy, float))
            elements.append((i, len(keypoints[i]) - 1))
        tracks.append((np.asarray(point.xyz, float), elements, True))
    for t in range(len(frames)):
        elements = []
        for m in np.flatnonzero(frames[t] >= 0):
            i = int(frames[t, m])
            keypoints[i].append(to_colmap(xy[t, m]))
            elements.append((i, len(keypoints[i]) - 1))
        tracks.append((X[t], elements, False))
    image_ids: dict[int, int] = {}
    for i, name in enumerate(names):
        if not poses.usable[i]:
            continue
        image = pycolmap.Image(name=poses.images[name].name,
                               keypoints=np.array(keypoints[i], float).reshape(-1, 2),
                               camera_id=camera.camera_id, image_id=len(image_ids) + 1)
        T = poses.cam_from_world[i]
        refined.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pycolmap.Rotation3d(T[:3, :3]), T[:3, 3]))
        image_ids[i] = image.image_id
    sift_ids = set()
    for xyz, elements, is_sift in tracks:
        track = pycolmap.Track()
        for i, k in elements:
            track.add_element(image_ids[i], k)
        point_id = refined.add_point3D(xyz, track)
        if is_sift:
            sift_ids.add(point_id)
    return refined, image_ids, sift_ids


def _bundle_adjust(refined, camera, image_ids: dict, refine_focal: bool, log_path: Path | None):
    """The joint model bundle-adjusted in place (Cauchy loss, two cameras fixed for the gauge, the focal
    refined or held); Ceres' summary."""
    import pycolmap

    options = pycolmap.BundleAdjustmentOptions()
    options.refine_focal_length = refine_focal
    options.refine_principal_point = False
    options.refine_extra_params = False
    options.print_summary = False
    options.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
    options.ceres.loss_function_scale = LOSS_SCALE
    options.ceres.solver_options.max_num_iterations = MAX_ITERATIONS
    options.ceres.solver_options.function_tolerance = FUNCTION_TOLERANCE
    # One thread, as COLMAP in the sfm stage: with several, Ceres sums in a varying order and the same
    # model gave poses 1e-8 apart from run to run, and once (test seed 362959) one run in three a point
    # sent off to infinity; on one thread runs repeat exactly, and were no slower (room: 11 s vs 13-14 s).
    options.ceres.solver_options.num_threads = 1
    config = pycolmap.BundleAdjustmentConfig()
    for image_id in image_ids.values():
        config.add_image(image_id)
    config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    if not refine_focal:
        config.set_constant_cam_intrinsics(camera.camera_id)
    with colmap_log(log_path) if log_path is not None else contextlib.nullcontext():
        return pycolmap.create_default_bundle_adjuster(options, config, refined).solve()


def judge_sift_points(error_before: float, errors_after: np.ndarray) -> tuple[np.ndarray, bool, float]:
    """COLMAP's SIFT points after the adjustment, against their mean reprojection error before.

    Returns (the points lost: error above ``SIFT_RUNAWAY`` px or not finite, whether the refinement is
    kept, the mean error of the others). Kept when at most ``SIFT_RUNAWAY_SHARE`` of them (or one) were lost and
    the others' mean is at most ``SIFT_ERROR_GROWTH`` times the error before, plus 0.1 px.
    """
    errors_after = np.asarray(errors_after, float)
    lost = ~(np.isfinite(errors_after) & (errors_after <= SIFT_RUNAWAY))
    mean = float(np.mean(errors_after[~lost])) if (~lost).any() else (0.0 if len(lost) == 0 else float("inf"))
    accepted = lost.sum() <= max(1.0, SIFT_RUNAWAY_SHARE * len(lost)) and mean <= SIFT_ERROR_GROWTH * error_before + 0.1
    return lost, bool(accepted), mean


def triangulation_angles(recon) -> dict[int, float]:
    """Each 3D point's widest angle (degrees) between the rays of the cameras that see it."""
    centres = {im.image_id: np.asarray(im.projection_center()) for im in recon.images.values()}
    angles = {}
    for pid, point in recon.points3D.items():
        rays = np.array([np.asarray(point.xyz) - centres[e.image_id] for e in point.track.elements])
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        angles[pid] = float(np.degrees(np.arccos(np.clip((rays @ rays.T).min(), -1.0, 1.0))))
    return angles


def refine_cameras(work: Path, names: list[str], flow_dir: Path, masks: np.ndarray | None, gaps: tuple[int, ...],
                   refine_focal: bool, cams: Cameras) -> Cameras:
    """Refine the SfM model in ``work/model`` (see :func:`refine_with_flow`); writes the refined model to
    ``work/model`` (the SfM one moves to ``work/model_sfm``), the SIFT points' sparse depth to
    ``work/sparse`` (the scale stage's) and, with the flow-track points triangulated at least
    ``PRIOR_MIN_ANGLE`` wide, to ``work/sparse_tracks`` (the ``sfm`` prior's); returns the refined
    cameras, or ``cams`` unchanged when nothing was refined."""
    result = refine_with_flow(work / "model", names, flow_dir, masks, gaps, refine_focal, work / "colmap.log")
    if result is None:
        return cams
    refined, sift_ids = result
    shutil.rmtree(work / "model_sfm", ignore_errors=True)
    shutil.move(work / "model", work / "model_sfm")
    (work / "model").mkdir()
    refined.write_text(str(work / "model"))
    shutil.rmtree(work / "sparse", ignore_errors=True)
    write_sparse_depth(refined, names, work / "sparse", keep=sift_ids)
    wide = {pid for pid, angle in triangulation_angles(refined).items() if angle >= PRIOR_MIN_ANGLE}
    shutil.rmtree(work / "sparse_tracks", ignore_errors=True)
    write_sparse_depth(refined, names, work / "sparse_tracks", keep=sift_ids | wide)
    log.info("cameras: %d of %d flow-track points triangulated at least %.0f degrees wide join the SfM points "
             "for `prior=sfm`", len(wide - sift_ids), refined.num_points3D() - len(sift_ids), PRIOR_MIN_ANGLE)
    out = from_reconstruction(refined, names, source=cams.source)
    out.registered = cams.registered.copy()
    return out
