"""Cameras: intrinsics and poses of every frame, WS/cameras.json.

``{"width", "height", "frames": [{"index", "name", "K": 3x3, "world_from_cam": 4x4, "registered"}],
"source", "scale"}`` with dynadepth's conventions (pixel centres at integer coordinates, camera looks
down +z, y down). Sources: ``sfm`` (pycolmap, :mod:`dynadepth.prepare.sfm`), ``gt`` (a Sintel-layout
input's .cam files), or a FILE: this JSON format, a COLMAP model folder (text or binary), or a TUM
trajectory (``timestamp tx ty tz qx qy qz qw``, camera-to-world) together with ``--intrinsics``.
Intrinsics given for the input's own resolution are rescaled to the working resolution.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from dynadepth.geometry import resize_intrinsics
from dynadepth.io.atomic import atomic_write_bytes, atomic_write_json
from dynadepth.io.errors import FormatError, MissingInput, UsageError
from dynadepth.io.sintel import frame_name, read_cam

log = logging.getLogger(__name__)



COLMAP_PIXEL_OFFSET = 0.5
"""COLMAP puts the centre of the top-left pixel at (0.5, 0.5), dynadepth at (0, 0): COLMAP = ours + this."""


def to_colmap(uv):
    """Pixel coordinates (or a principal point) in COLMAP's convention."""
    return np.asarray(uv, float) + COLMAP_PIXEL_OFFSET


def from_colmap(xy) -> np.ndarray:
    """COLMAP pixel coordinates (or a principal point) in dynadepth's convention."""
    return np.asarray(xy, float) - COLMAP_PIXEL_OFFSET


def K_from_colmap(camera) -> np.ndarray:
    """The 3x3 intrinsics of a pycolmap camera in dynadepth's pixel convention."""
    K = np.array(camera.calibration_matrix(), float)
    K[:2, 2] = from_colmap(K[:2, 2])
    return K

@dataclass
class Cameras:
    """Per-frame intrinsics and camera-to-world poses of one clip."""

    K: np.ndarray  # (N, 3, 3)
    world_from_cam: np.ndarray  # (N, 4, 4)
    names: list[str]
    width: int
    height: int
    registered: np.ndarray = None  # type: ignore[assignment]  # (N,) bool, False = interpolated; None: all True
    source: str = ""
    scale: float = 1.0
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.registered is None:
            self.registered = np.ones(len(self.names), bool)

    def __len__(self) -> int:
        return len(self.names)

    def to_json(self) -> dict:
        frames = [{"index": i, "name": n, "K": self.K[i].tolist(), "world_from_cam": self.world_from_cam[i].tolist(),
                   "registered": bool(self.registered[i])} for i, n in enumerate(self.names)]
        return {"width": self.width, "height": self.height, "frames": frames, "source": self.source,
                "scale": self.scale} | self.extra

    def save(self, path: Path) -> None:
        atomic_write_json(path, self.to_json())

    def scaled(self, s: float) -> Cameras:
        """The same cameras with every translation times ``s`` (the scene's scale times s)."""
        poses = self.world_from_cam.copy()
        poses[:, :3, 3] *= s
        return Cameras(self.K.copy(), poses, list(self.names), self.width, self.height, self.registered.copy(),
                       self.source, self.scale * s, dict(self.extra))

    def resized(self, height: int, width: int) -> Cameras:
        """Intrinsics for another resolution of the same images (pixel-centre convention)."""
        K = resize_intrinsics(self.K, width / self.width, height / self.height)
        return Cameras(K, self.world_from_cam.copy(), list(self.names), width, height, self.registered.copy(),
                       self.source, self.scale, dict(self.extra))


def intrinsics_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def parse_intrinsics(text: str | None) -> np.ndarray | None:
    """``fx,fy,cx,cy[,k1,k2,p1,p2[,k3]]`` (pixels of the input's own resolution) -> 3x3, or None."""
    values = _intrinsics_values(text)
    return None if values is None else intrinsics_matrix(*values[:4])


def parse_distortion(text: str | None) -> np.ndarray | None:
    """The OpenCV distortion coefficients (k1, k2, p1, p2[, k3]) after fx,fy,cx,cy, or None."""
    values = _intrinsics_values(text)
    return None if values is None or len(values) == 4 else np.array(values[4:], float)


def _intrinsics_values(text: str | None) -> list[float] | None:
    if not text:
        return None
    try:
        values = [float(x) for x in text.split(",")]
    except ValueError:
        values = []
    if not all(np.isfinite(values)):
        raise UsageError(f"`intrinsics={text!r}`: every value must be a finite number")
    if len(values) not in (4, 8, 9):
        raise UsageError(f"`intrinsics={text!r}`: expected fx,fy,cx,cy (e.g. 520.9,521.0,325.1,249.7), optionally "
                         "followed by the distortion k1,k2,p1,p2[,k3]")
    if values[0] <= 0 or values[1] <= 0:
        raise UsageError(f"`intrinsics={text!r}`: focal lengths must be positive")
    return values


def load_json(path: Path) -> Cameras:
    hint = "expected {width, height, frames: [{K, world_from_cam}]}"
    try:
        data = json.loads(path.read_text())
        frames = data["frames"]
        K = np.array([f["K"] for f in frames], float)
        poses = np.array([f["world_from_cam"] for f in frames], float)
        extra = {k: v for k, v in data.items() if k not in ("width", "height", "frames", "source", "scale")}
        cams = Cameras(K, poses, [str(f.get("name", frame_name(i))) for i, f in enumerate(frames)],
                       int(data["width"]), int(data["height"]),
                       np.array([f.get("registered", True) for f in frames], bool),
                       str(data.get("source", str(path))), float(data.get("scale", 1.0)), extra)
    except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError, ValueError, AttributeError,
            OverflowError) as exc:
        raise FormatError(path, f"not a dynadepth cameras.json ({exc!r})", hint) from exc
    if not frames or K.shape != (len(frames), 3, 3) or poses.shape != (len(frames), 4, 4):
        raise FormatError(path, f"{len(frames)} frames with K of shape {K.shape} and poses {poses.shape}", hint)
    if not (np.isfinite(K).all() and np.isfinite(poses).all() and np.isfinite(cams.scale)):
        raise FormatError(path, "a camera holds a value that is not a finite number (nan or inf)", hint)
    if cams.width <= 0 or cams.height <= 0:
        raise FormatError(path, f"the frame size {cams.width}x{cams.height} is not positive", hint)
    return cams


def load_sintel_cameras(folder: Path, stems: list[str], names: list[str] | None = None) -> Cameras:
    """A Sintel-layout folder's camdata_left/STEM.cam files (K, cam_from_world) at its own resolution."""
    K, poses = [], []
    for stem in stems:
        path = folder / "camdata_left" / f"{stem}.cam"
        if not path.is_file():
            raise MissingInput(f"{path}: no camera file for `cameras=gt` (use `cameras=sfm`)")
        k, cam_from_world = read_cam(path)
        full = np.eye(4)
        full[:3] = cam_from_world
        K.append(k)
        poses.append(np.linalg.inv(full))
    from PIL import Image

    frames = folder / "clean" if (folder / "clean").is_dir() else folder / "final"
    with Image.open(next(frames.glob("*.png"))) as im:
        width, height = im.size
    return Cameras(np.array(K), np.array(poses), list(names or stems), width, height, source="gt")


def load_colmap(path: Path, names: list[str], source_stems: list[str] | None = None) -> Cameras:
    """A COLMAP sparse model folder (cameras/images .txt or .bin); frames matched by image name stem, to
    the workspace's frame names or to the input files' own (``source_stems``: a model made from the same
    image folder, whatever --start/--stride selected and whichever images COLMAP registered)."""
    import pycolmap

    try:
        recon = pycolmap.Reconstruction(str(path))
    except Exception as exc:  # pycolmap raises plain RuntimeError / ValueError on bad models
        raise FormatError(path, f"pycolmap cannot read a COLMAP model here ({exc})",
                          "give the folder holding cameras.txt/images.txt or cameras.bin/images.bin") from exc
    try:
        cams = from_reconstruction(recon, names, f"colmap:{path}", source_stems)
    except (ValueError, KeyError, IndexError) as exc:  # names that are not text, a camera it does not hold
        raise FormatError(path, f"the COLMAP model cannot be read as cameras ({exc})", "check its images.txt") from exc
    if not (np.isfinite(cams.K).all() and np.isfinite(cams.world_from_cam).all()):
        raise FormatError(path, "a camera or pose of the model holds a value that is not a finite number",
                          "check its cameras.txt and images.txt")
    if not cams.registered.any():
        raise FormatError(path, "no image of the model matches the frames' names", "name the images like the frames")
    return cams


COLMAP_TO_OPENCV = {"SIMPLE_PINHOLE": (), "PINHOLE": (), "SIMPLE_RADIAL": (0,), "RADIAL": (0, 1),
                    "OPENCV": (0, 1, 2, 3), "FULL_OPENCV": (0, 1, 2, 3, 4, 5, 6, 7)}
"""Where each COLMAP camera model's extra parameters go among OpenCV's (k1, k2, p1, p2[, k3, k4, k5, k6]):
both put the distortion on the normalised coordinates the same way (k1 r^2 + k2 r^4 ... then tangential)."""


@dataclass
class Lens:
    """A camera's pinhole intrinsics and OpenCV distortion coefficients, for images of ``size``."""

    K: np.ndarray
    distortion: np.ndarray
    size: tuple[int, int]  # (width, height)
    model: str


def colmap_lens(path: Path) -> Lens | None:
    """The lens distortion of a COLMAP model's camera, or None for pinhole cameras (or zero distortion).

    COLMAP's own default model is SIMPLE_RADIAL, so a model made with its defaults carries a radial
    distortion that the frames must be undistorted with before its pinhole K holds. Fisheye and the
    other non-OpenCV models are refused with the fix.
    """
    import pycolmap

    try:
        recon = pycolmap.Reconstruction(str(path))
    except Exception:
        return None  # load_colmap reports the unreadable model when the cameras stage runs
    lenses = []
    for camera in recon.cameras.values():
        model = camera.model_name
        if model not in COLMAP_TO_OPENCV:
            raise FormatError(path, f"camera {camera.camera_id} is a {model} camera, which dynadepth cannot undistort",
                              "undistort the images with `colmap image_undistorter` and give its model and images, "
                              "or reconstruct with the OPENCV or SIMPLE_RADIAL model")
        extra = np.asarray(camera.params, float)[list(camera.extra_params_idxs())]
        coefficients = np.zeros(8 if model == "FULL_OPENCV" else 4)
        for value, slot in zip(extra, COLMAP_TO_OPENCV[model], strict=True):
            coefficients[slot] = value
        K = K_from_colmap(camera)
        lenses.append(Lens(K, coefficients, (camera.width, camera.height), model))
    lenses = [lens for lens in lenses if np.any(lens.distortion != 0)]
    if not lenses:
        return None
    if len(lenses) > 1 and any(not (np.allclose(a.K, lenses[0].K) and np.allclose(a.distortion, lenses[0].distortion))
                               for a in lenses[1:]):
        raise FormatError(path, f"{len(lenses)} cameras with different distortion; dynadepth undistorts every frame "
                          "with one lens", "reconstruct with one shared camera (COLMAP's single-camera option), "
                          "or undistort the images with `colmap image_undistorter` and give its model and images")
    return lenses[0]


def from_reconstruction(recon, names: list[str], source: str, source_stems: list[str] | None = None) -> Cameras:
    """Cameras of ``names`` from a pycolmap Reconstruction, images matched by name stem (to ``names``, or
    else to ``source_stems``; by position when no name matches and the counts agree); unregistered frames
    are interpolated (fill_unregistered)."""
    posed = [im for im in recon.images.values() if im.has_pose]
    by_stem = {Path(im.name).stem: im for im in posed}
    if source_stems is not None and not by_stem.keys() & set(names) and by_stem.keys() & set(source_stems):
        names_for_matching = list(source_stems)
    else:
        names_for_matching = list(names)
    if by_stem.keys() & set(names_for_matching) or len(posed) != len(names):
        by_position = None
    else:  # no name matches: the model's images in name order, one per frame
        by_position = sorted(posed, key=lambda im: im.name)
    K = np.repeat(np.eye(3)[None], len(names), axis=0)
    poses = np.repeat(np.eye(4)[None], len(names), axis=0)
    registered = np.zeros(len(names), bool)
    width = height = 0
    for i, name in enumerate(names_for_matching):
        image = by_position[i] if by_position else by_stem.get(name)
        if image is None:
            continue
        camera = recon.cameras[image.camera_id]
        width, height = camera.width, camera.height
        Kc = K_from_colmap(camera)
        cam_from_world = np.eye(4)
        cam_from_world[:3] = np.array(image.cam_from_world().matrix())
        K[i], poses[i], registered[i] = Kc, np.linalg.inv(cam_from_world), True
    cams = Cameras(K, poses, list(names), width, height, registered, source)
    return fill_unregistered(cams) if registered.any() else cams


TUM_TOLERANCE = 0.02
"""Seconds between a frame's time and the trajectory's nearest pose within which they are matched (the TUM
benchmark's own association tolerance)."""


def load_tum(path: Path, names: list[str], times: list[float], K: np.ndarray | None, size: tuple[int, int]) -> Cameras:
    """A TUM trajectory: one ``timestamp tx ty tz qx qy qz qw`` line per pose (camera-to-world), each frame
    given the pose nearest its time (``times``, s) within TUM_TOLERANCE; frames with none are interpolated
    (registered False: the ends trimmed by the cameras stage) and named in a warning."""
    if K is None:
        raise UsageError(f"`cameras={path}`: a TUM trajectory has no intrinsics; add `intrinsics=fx,fy,cx,cy`")
    rows = []
    hint = "TUM format is 'timestamp tx ty tz qx qy qz qw'"
    try:
        text = path.read_text()
    except UnicodeDecodeError as exc:
        raise FormatError(path, f"not a text file ({exc})", hint) from exc
    for number, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) != 8:
            raise FormatError(path, f"line {number} has {len(parts)} fields, not 8", hint)
        try:
            row = [float(x) for x in parts]
        except ValueError as exc:
            raise FormatError(path, f"line {number}: {exc}", hint) from exc
        if not all(np.isfinite(row)) or np.linalg.norm(row[4:8]) < 1e-9:
            raise FormatError(path, f"line {number}: values that are not finite, or a quaternion of length 0", hint)
        rows.append(row)
    if not rows:
        raise FormatError(path, "no poses", "TUM format is 'timestamp tx ty tz qx qy qz qw'")
    data = np.array(rows)
    stamps = np.asarray(times, float)
    nearest = np.array([int(np.argmin(np.abs(data[:, 0] - t))) for t in stamps])
    matched = np.abs(data[nearest, 0] - stamps) <= TUM_TOLERANCE
    if not matched.any():
        raise FormatError(path, f"no pose within {TUM_TOLERANCE} s of any frame: its timestamps run "
                          f"{data[0, 0]:.3f}-{data[-1, 0]:.3f}, the frames' {stamps.min():.3f}-{stamps.max():.3f}",
                          "the frames' times are their file names' numbers (TUM's rgb/ files) or their times in the "
                          "video in seconds: write the trajectory with the same clock")
    if not matched.all():
        log.warning("cameras: %s has no pose within %g s of %d of %d frames (%s); they are interpolated between "
                    "their neighbours (or trimmed at the ends)", path, TUM_TOLERANCE, int((~matched).sum()),
                    len(names), ", ".join(np.array(names)[~matched][:5]) + (", ..." if (~matched).sum() > 5 else ""))
    chosen = data[nearest]
    poses = np.repeat(np.eye(4)[None], len(chosen), axis=0)
    try:
        poses[:, :3, :3] = Rotation.from_quat(chosen[:, 4:8]).as_matrix()
        poses[:, :3, 3] = chosen[:, 1:4]
        height, width = size
        cams = Cameras(np.repeat(K[None], len(names), axis=0), poses, list(names), width, height, registered=matched,
                       source=f"tum:{path}")
        return fill_unregistered(cams)
    except ValueError as exc:  # a quaternion too small to normalise
        raise FormatError(path, f"a pose is not a rotation ({exc})", hint) from exc


def fill_unregistered(cams: Cameras) -> Cameras:
    """Interpolate poses of unregistered frames between registered neighbours (slerp + linear);
    frames before the first / after the last registered one copy the nearest (the caller trims them)."""
    reg = np.flatnonzero(cams.registered)
    if len(reg) == 0 or len(reg) == len(cams):
        return cams
    idx = np.arange(len(cams))
    poses = cams.world_from_cam.copy()
    K = cams.K.copy()
    rots = Slerp(reg, Rotation.from_matrix(poses[reg, :3, :3])) if len(reg) > 1 else None
    inside = (idx > reg[0]) & (idx < reg[-1]) & ~cams.registered
    if rots is not None and inside.any():
        poses[inside, :3, :3] = rots(idx[inside]).as_matrix()
        for axis in range(3):
            poses[inside, axis, 3] = np.interp(idx[inside], reg, poses[reg, axis, 3])
    for i in idx[~cams.registered]:
        nearest = reg[np.argmin(np.abs(reg - i))]
        K[i] = K[nearest]
        if not inside[i]:
            poses[i] = poses[nearest]
    return Cameras(K, poses, cams.names, cams.width, cams.height, cams.registered.copy(), cams.source, cams.scale,
                   dict(cams.extra))


def registered_range(cams: Cameras) -> tuple[int, int]:
    """[first, last + 1) of registered frames: unregistered frames at the ends are trimmed."""
    reg = np.flatnonzero(cams.registered)
    return int(reg[0]), int(reg[-1]) + 1


# -- writing cameras back out -------------------------------------------------------------------


def write_tum(cams: Cameras, path: Path, times: list[float] | None = None) -> None:
    lines = ["# timestamp tx ty tz qx qy qz qw (camera-to-world), written by dynadepth"]
    for i in range(len(cams)):
        t = cams.world_from_cam[i, :3, 3]
        q = Rotation.from_matrix(cams.world_from_cam[i, :3, :3]).as_quat()
        stamp = times[i] if times is not None else float(i)
        lines.append(f"{stamp:.6f} " + " ".join(f"{x:.9f}" for x in (*t, *q)))
    atomic_write_bytes(path, ("\n".join(lines) + "\n").encode())


def write_colmap_text(cams: Cameras, folder: Path) -> None:
    """cameras.txt (PINHOLE, one per frame), images.txt (no 2D points), empty points3D.txt."""
    cam_lines = ["# Camera list: CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[] (written by dynadepth)"]
    img_lines = ["# Image list: IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME / POINTS2D (none)"]
    for i in range(len(cams)):
        (fx, fy), (cx, cy) = (cams.K[i, 0, 0], cams.K[i, 1, 1]), to_colmap(cams.K[i, :2, 2])
        cam_lines.append(f"{i + 1} PINHOLE {cams.width} {cams.height} {fx:.9f} {fy:.9f} {cx:.9f} {cy:.9f}")
        cam_from_world = np.linalg.inv(cams.world_from_cam[i])
        qx, qy, qz, qw = Rotation.from_matrix(cam_from_world[:3, :3]).as_quat()
        tx, ty, tz = cam_from_world[:3, 3]
        img_lines += [f"{i + 1} {qw:.12f} {qx:.12f} {qy:.12f} {qz:.12f} {tx:.12f} {ty:.12f} {tz:.12f} {i + 1} "
                      f"{cams.names[i]}.png", ""]
    atomic_write_bytes(folder / "cameras.txt", ("\n".join(cam_lines) + "\n").encode())
    atomic_write_bytes(folder / "images.txt", ("\n".join(img_lines) + "\n").encode())
    atomic_write_bytes(folder / "points3D.txt", b"# 3D point list: none (written by dynadepth)\n")


def export(cams: Cameras, fmt: str, out: Path, times: list[float] | None = None) -> Path:
    """Write ``cams`` as colmap (a folder), tum or json; returns what was written."""
    if fmt == "colmap":
        out.mkdir(parents=True, exist_ok=True)
        write_colmap_text(cams, out)
    elif fmt == "tum":
        write_tum(cams, out, times)
    elif fmt == "json":
        cams.save(out)
    else:
        raise UsageError(f"`format={fmt}`: use colmap, tum or json")
    return out


# -- comparing trajectories ---------------------------------------------------------------------


def similarity_align(estimate: np.ndarray, truth: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """s, R, t of the similarity mapping estimated (N, 4, 4) camera-to-world poses onto the truth.

    R is the rotation that best maps the estimated camera orientations onto the true ones (chordal mean,
    well defined even when the camera centres lie on a line, as they often do in video; aligning
    centres alone leaves the rotation about that line free), then s and t are the least-squares fit of
    the centres given R.
    """
    M = sum(g[:3, :3] @ e[:3, :3].T for e, g in zip(estimate, truth, strict=True))
    U, _, Vt = np.linalg.svd(M)
    R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    a, b = estimate[:, :3, 3], truth[:, :3, 3]
    mu_a, mu_b = a.mean(0), b.mean(0)
    ra = (R @ (a - mu_a).T).T
    s = float(np.sum(ra * (b - mu_b)) / max(np.sum(ra ** 2), 1e-18))
    return s, R, mu_b - s * R @ mu_a


def umeyama(a: np.ndarray, b: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """s, R, t minimising sum |s R a_i + t - b_i|^2 over (N, 3) points (Umeyama 1991): the alignment of
    the standard absolute trajectory error (TUM's tools, evo's ``align(correct_scale=True)``)."""
    mu_a, mu_b = a.mean(0), b.mean(0)
    da, db = a - mu_a, b - mu_b
    cov = db.T @ da / len(a)
    U, D, Vt = np.linalg.svd(cov)
    S = np.diag([1.0, 1.0, -1.0 if np.linalg.det(U) * np.linalg.det(Vt) < 0 else 1.0])
    R = U @ S @ Vt
    var_a = np.mean(np.sum(da ** 2, axis=1))
    s = float(np.trace(np.diag(D) @ S) / max(var_a, 1e-18))
    return s, R, mu_b - s * R @ mu_a


def trajectory_errors(estimate: np.ndarray, truth: np.ndarray) -> dict:
    """Errors of (N, 4, 4) camera-to-world poses against the truth.

    ``ate_rmse``: the standard absolute trajectory error, RMSE of the camera centres after the Umeyama
    similarity alignment of the centres (as TUM's tools and evo compute it). Rotation errors: each
    camera's orientation after the rotation that best aligns the orientations (:func:`similarity_align`;
    centres on a line leave Umeyama's rotation about that line free, which would count as orientation
    error), and the relative rotation between neighbouring frames (no alignment).
    """
    s, R_pos, t = umeyama(estimate[:, :3, 3], truth[:, :3, 3])
    centres = (s * (R_pos @ estimate[:, :3, 3].T)).T + t
    err = np.linalg.norm(centres - truth[:, :3, 3], axis=1)
    path = float(np.linalg.norm(np.diff(truth[:, :3, 3], axis=0), axis=1).sum())
    _, R, _ = similarity_align(estimate, truth)
    rot = []
    for e, g in zip(estimate, truth, strict=True):
        d = (R @ e[:3, :3]).T @ g[:3, :3]
        rot.append(np.degrees(np.arccos(np.clip((np.trace(d) - 1) / 2, -1, 1))))
    rel = []
    for i in range(len(estimate) - 1):
        de = estimate[i, :3, :3].T @ estimate[i + 1, :3, :3]
        dg = truth[i, :3, :3].T @ truth[i + 1, :3, :3]
        d = de.T @ dg
        rel.append(np.degrees(np.arccos(np.clip((np.trace(d) - 1) / 2, -1, 1))))
    rmse = float(np.sqrt(np.mean(err ** 2)))
    rpe_t, rpe_r = relative_pose_errors(estimate, truth, s)
    return {"ate_rmse": rmse, "path_length": path, "ate_fraction_of_path": rmse / max(path, 1e-12),
            "rotation_error_deg_mean": float(np.mean(rot)), "rotation_error_deg_max": float(np.max(rot)),
            "relative_rotation_error_deg_mean": float(np.mean(rel)) if rel else 0.0, "scale": s,
            "rpe_translation_rmse": rpe_t, "rpe_rotation_deg_rmse": rpe_r}


def relative_pose_errors(estimate: np.ndarray, truth: np.ndarray, scale: float = 1.0) -> tuple[float, float]:
    """RPE between neighbouring frames: RMSE of the translation (in the truth's units, the estimate's
    translations times ``scale``) and of the rotation angle (degrees) of E = (G_i^-1 G_i+1)^-1 (S_i^-1 S_i+1)
    over (N, 4, 4) camera-to-world poses; a global rigid motion of either trajectory leaves it unchanged."""
    trans, angles = [], []
    for i in range(len(estimate) - 1):
        step_est = np.linalg.inv(estimate[i]) @ estimate[i + 1]
        step_est[:3, 3] *= scale
        error = np.linalg.inv(np.linalg.inv(truth[i]) @ truth[i + 1]) @ step_est
        trans.append(float(np.linalg.norm(error[:3, 3])))
        angles.append(float(np.degrees(np.arccos(np.clip((np.trace(error[:3, :3]) - 1) / 2, -1, 1)))))
    if not trans:
        return 0.0, 0.0
    return float(np.sqrt(np.mean(np.square(trans)))), float(np.sqrt(np.mean(np.square(angles))))
