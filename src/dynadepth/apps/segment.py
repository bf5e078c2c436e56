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
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dynadepth.apps.keyframes import interpolate, pose, read_spec
from dynadepth.export import world_points


@dataclass
class Proxy:
    name: str
    kind: str
    keyframes: list[dict]
    color: tuple[int, int, int] = (255, 80, 40)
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
        raise ValueError(f"proxy {self.name!r}: kind {self.kind!r}, use box or plane")

    def contains(self, points: np.ndarray, t: float) -> np.ndarray:
        """(...) bool: which world points (..., 3) the proxy holds at frame t."""
        return self.depth_inside(points, t) <= 1.0


def load_proxies(path: str | Path) -> list[Proxy]:
    path = Path(path)
    data = read_spec(path, "proxy")
    if not isinstance(data, dict) or not isinstance(data.get("proxies"), list):
        raise ValueError(f"{path}: expected {{\"proxies\": [...]}} at the top")
    proxies = []
    for k, entry in enumerate(data["proxies"]):
        if "kind" not in entry or "keyframes" not in entry:
            raise ValueError(f"{path}: proxy {k} needs 'kind' (box or plane) and 'keyframes'")
        proxies.append(Proxy(entry.get("name", f"proxy_{k}"), entry["kind"], entry["keyframes"],
                             tuple(entry.get("color", (255, 80, 40))), float(entry.get("thickness", 0.05))))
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
