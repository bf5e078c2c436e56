"""3D proxy segmentation: boxes and planes in world space colour every pixel whose 3D point they hold.

A proxy file (JSON or YAML):

    {"proxies": [
      {"name": "runner", "kind": "box", "color": [255, 80, 40],
       "keyframes": [{"frame": 0, "position": [0.2, 0.5, 4.0], "size": [0.6, 1.8, 0.6], "rotation": [0, 0.3, 0]},
                     {"frame": 30, "position": [1.4, 0.5, 3.2]}]},
      {"name": "floor", "kind": "plane", "color": [40, 160, 255], "thickness": 0.05,
       "keyframes": [{"frame": 0, "position": [0, 1.4, 0], "normal": [0, -1, 0]}]}]}

Boxes: ``position`` is the centre, ``size`` the full edge lengths along the box's own axes, ``rotation``
a rotation vector (world axes); planes: a ``position`` on the plane and its ``normal``, holding points
within ``thickness`` of it. Values are keyframed (frames 0-based) and interpolated between. A pixel
takes the proxy that holds its point most deeply (the smallest of |local coordinate| / half-size for
boxes, |distance| / thickness for planes), so overlapping proxies split their overlap sensibly; -1
is none.

Box proxies can also be fitted from rough masks of each object on a few keyframes
(:func:`fit_box_proxies`, ``dynadepth apps segment WS --keyframe-masks DIR``): at each keyframe the
object's pixels are lifted to 3D with the workspace's depth and a box is put around them, which the
depth's temporal consistency then carries to every frame in between (the paper's workflow, Sec. 5.4,
with the manual placement in a 3D package replaced by the masks).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from dynadepth.apps.keyframes import interpolate, pose, read_spec, write_frames
from dynadepth.export import world_points
from dynadepth.extras import require
from dynadepth.io.atomic import atomic_write_bytes, save_npz
from dynadepth.io.errors import FormatError, MissingInput, UsageError
from dynadepth.io.images import MASK_SUFFIXES, read_user_mask

PALETTE = [(255, 80, 40), (40, 200, 90), (60, 120, 255), (240, 200, 40), (200, 60, 220), (40, 210, 220)]
"""Overlay colours of fitted proxies, in turn; the first is also the default of a proxy without one."""


@dataclass
class Proxy:
    name: str
    kind: str
    keyframes: list[dict]
    color: tuple[int, int, int] = PALETTE[0]
    thickness: float = 0.05
    extra: dict = field(default_factory=dict)

    def depth_inside(self, points: np.ndarray, t: float) -> np.ndarray:
        """(...) how far inside each world point (..., 3) is at frame t: <= 1 inside, 0 at the centre."""
        what = f"proxy {self.name!r}"
        if self.kind == "box":
            world_from_box = pose(self.keyframes, t, what)
            half = np.maximum(interpolate(self.keyframes, "size", t, what=what) / 2, 1e-12)
            local = (points - world_from_box[:3, 3]) @ world_from_box[:3, :3]
            return np.max(np.abs(local) / half, axis=-1)
        if self.kind == "plane":
            origin = interpolate(self.keyframes, "position", t, what=what)
            normal = interpolate(self.keyframes, "normal", t, what=what)
            normal = normal / max(np.linalg.norm(normal), 1e-12)
            return np.abs((points - origin) @ normal) / max(self.thickness, 1e-12)
        raise UsageError(f"proxy {self.name!r}: kind {self.kind!r}, use box or plane")

    def contains(self, points: np.ndarray, t: float) -> np.ndarray:
        """(...) bool: which world points (..., 3) the proxy holds at frame t."""
        return self.depth_inside(points, t) <= 1.0


def load_proxies(path: str | Path) -> list[Proxy]:
    path = Path(path)
    data = read_spec(path, "proxy")
    if not isinstance(data, dict) or not isinstance(data.get("proxies"), list):
        raise UsageError(f"{path}: expected {{\"proxies\": [...]}} at the top")
    proxies = []
    for k, entry in enumerate(data["proxies"]):
        if "kind" not in entry or "keyframes" not in entry:
            raise UsageError(f"{path}: proxy {k} needs 'kind' (box or plane) and 'keyframes'")
        proxies.append(Proxy(entry.get("name", f"proxy_{k}"), entry["kind"], entry["keyframes"],
                             tuple(entry.get("color", Proxy.color)), float(entry.get("thickness", Proxy.thickness))))
    return proxies


def segment(results, proxies: list[Proxy], depth: np.ndarray | None = None) -> np.ndarray:
    """(N, H, W) int labels: index of the proxy holding each pixel's 3D point most deeply, -1 for none."""
    depth = results.depth if depth is None else depth
    labels = np.full(depth.shape, -1, np.int32)
    for i in range(len(depth)):
        X = world_points(depth[i], results.K[i], results.world_from_cam[i])
        best = np.full(depth.shape[1:], np.inf)
        for k, proxy in enumerate(proxies):
            score = proxy.depth_inside(X, i)
            take = (score <= 1.0) & (score < best)
            labels[i][take] = k
            best[take] = score[take]
    return labels


def overlay(image: np.ndarray, labels: np.ndarray, proxies: list[Proxy], alpha: float = 0.6) -> np.ndarray:
    out = image.astype(np.float64)
    for k, proxy in enumerate(proxies):
        mask = labels == k
        out[mask] = (1 - alpha) * out[mask] + alpha * np.asarray(proxy.color, np.float64)
    return np.rint(out).astype(np.uint8)


def fit_box(points: np.ndarray, camera_centre: np.ndarray, camera_x: np.ndarray, margin: float = 0.1,
            depth_margin: float = 0.1, pad: float = 0.0) -> dict:
    """A box keyframe ``{position, rotation, size}`` around one view's points (n, 3) of an object.

    The box's z axis runs along the camera ray to the points' median, x along the camera's x axis made
    orthogonal to it. Across the ray it spans the points plus ``pad`` (half a pixel's footprint, for
    pixel centres), grown by ``margin`` of that extent on each side for the motion until the next
    keyframe. Along the ray one view sees only the front surface: the box starts at the nearest point
    and is at least as deep as the box is narrow (its smaller size across), and it reaches
    ``depth_margin`` of the object's distance beyond both ends, for the depth's own error.
    """
    centre = np.median(points, axis=0)
    z = centre - camera_centre
    distance = float(np.linalg.norm(z))
    z = z / max(distance, 1e-12)
    x = camera_x - (camera_x @ z) * z
    x = x / max(np.linalg.norm(x), 1e-12)
    axes = np.stack([x, np.cross(z, x), z], axis=1)  # world_from_box's rotation: columns are the box's axes
    local = (points - centre) @ axes
    lo, hi = local.min(axis=0), local.max(axis=0)
    grow = pad + margin * (hi[:2] - lo[:2] + 2 * pad)
    lo[:2] -= grow
    hi[:2] += grow
    hi[2] = max(hi[2], lo[2] + min(hi[0] - lo[0], hi[1] - lo[1]))
    lo[2] -= depth_margin * distance
    hi[2] += depth_margin * distance
    return {"position": (centre + axes @ ((lo + hi) / 2)).tolist(),
            "rotation": Rotation.from_matrix(axes).as_rotvec().tolist(), "size": (hi - lo).tolist()}


def fit_box_proxies(results, masks: dict[str, dict[int, np.ndarray]], depth: np.ndarray | None = None,
                    margin: float = 0.05, depth_margin: float = 0.1, min_pixels: int = 20) -> list[Proxy]:
    """One box proxy per object from its masks on a few keyframes: ``{name: {frame: (H, W) bool}}``.

    At each keyframe the object's depth range is read inside its mask eroded by a pixel (2nd-98th
    percentile: an outline's depth is a blend of the object's and the background's); every mask pixel
    is lifted to a world point with its ``depth`` (default the workspace's) clipped to that range, and
    :func:`fit_box` puts the keyframe's box around them. A keyframe where the object shows fewer than
    ``min_pixels`` pixels of valid depth is skipped.
    """
    depth = results.depth if depth is None else depth
    proxies = []
    for n, (name, by_frame) in enumerate(masks.items()):
        keys = []
        for t, mask in sorted(by_frame.items()):
            valid = np.isfinite(depth[t]) & (depth[t] > 0)
            mask = mask & valid
            inner = cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
            if inner.sum() < min_pixels:
                inner = mask
            if inner.sum() < min_pixels:
                continue
            near, far = np.percentile(depth[t][inner], [2, 98])
            pose_t, K = results.world_from_cam[t], results.K[t]
            points = world_points(np.clip(depth[t], near, far), K, pose_t)[mask]
            pad = 0.5 * float(np.median(depth[t][inner])) / float(K[0, 0])
            keys.append({"frame": int(t), **fit_box(points, pose_t[:3, 3], pose_t[:3, 0], margin, depth_margin, pad)})
        if not keys:
            raise UsageError(f"object {name!r}: no keyframe mask with at least {min_pixels} pixels of valid depth")
        proxies.append(Proxy(name, "box", keys, PALETTE[n % len(PALETTE)]))
    return proxies


def read_keyframe_masks(folder: str | Path, names: list[str],
                        size: tuple[int, int]) -> dict[str, dict[int, np.ndarray]]:
    """``DIR/<object>/<frame>.png`` (white = the object; frame = the workspace frame's name or its 0-based
    index) as ``{object: {frame index: (H, W) bool}}``, resized to the workspace's size."""
    folder = Path(folder)
    if not folder.is_dir():
        raise MissingInput(f"`keyframe_masks={folder}`: no such folder (one sub-folder per object, "
                                "holding a mask image per keyframe named like the frame)")
    index = {name: k for k, name in enumerate(names)}
    out: dict[str, dict[int, np.ndarray]] = {}
    for sub in sorted(p for p in folder.iterdir() if p.is_dir()):
        frames: dict[int, np.ndarray] = {}
        for path in sorted(sub.iterdir()):
            if path.suffix.lower() not in MASK_SUFFIXES:
                continue
            t = index.get(path.stem, int(path.stem) if path.stem.isdigit() else None)
            if t is None or not 0 <= t < len(names):
                raise FormatError(path, f"names no frame of the workspace (its frames: {names[0]} ... {names[-1]}, "
                                  f"or 0-{len(names) - 1})", "name each mask like its frame, e.g. "
                                  f"{names[0]}.png, or by the frame's 0-based index")
            frames[t] = read_user_mask(path, size, "white = the object")
        if frames:
            out[sub.name] = frames
    if not out:
        raise FormatError(folder, "holds no object folder with mask images",
                          "make one sub-folder per object (its name names the proxy) with a mask per keyframe")
    return out


def proxies_to_spec(proxies: list[Proxy]) -> dict:
    """The proxy file's content (see the module's docstring) for ``proxies``."""
    spec = []
    for p in proxies:
        entry: dict[str, object] = {"name": p.name, "kind": p.kind, "color": [int(c) for c in p.color],
                 "keyframes": [dict(key) for key in p.keyframes]}
        if p.kind == "plane":
            entry["thickness"] = p.thickness
        spec.append(entry)
    return {"proxies": spec}


def fit_and_save_proxies(results, keyframe_masks: Path, out: Path, margin: float, depth_margin: float) -> list[Proxy]:
    """Box proxies fitted to keyframe masks (:func:`fit_box_proxies`), written to OUT/proxies.yaml for
    editing and reuse with --proxies."""
    yaml = require("yaml", "writing proxies.yaml")
    masks = read_keyframe_masks(keyframe_masks, results.names, results.depth.shape[1:])
    proxies = fit_box_proxies(results, masks, margin=margin, depth_margin=depth_margin)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out / "proxies.yaml", yaml.safe_dump(proxies_to_spec(proxies), sort_keys=False).encode())
    return proxies


def write_segment(results, proxies: list[Proxy], out: Path) -> np.ndarray:
    """Every pixel labelled by the proxy it lies in: OUT/<name>.png overlays, segment.mp4 and labels.npz
    (``labels`` per frame, -1 none, and the proxies' ``names``). Returns the labels."""
    labels = segment(results, proxies)
    frames = np.stack([overlay(results.images[i], labels[i], proxies) for i in range(len(labels))])
    write_frames(out, results.names, frames)
    save_npz(out / "labels.npz", labels=labels, names=np.array([p.name for p in proxies]))
    return labels
