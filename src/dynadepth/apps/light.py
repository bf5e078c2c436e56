"""Light insertion: a point light shading the scene from our depth.

Normals come from the depth (cross product of the world points' image-space differences); a point
light of colour c and intensity I at L lights a surface point X with normal n by
I c max(0, n . (L - X) / |L - X|) / |L - X|^2 (inverse-square falloff), added to the frame's own
colour as a modulation: out = image (ambient + light). With ``shadows`` the segment from X to the light
is marched through the depth map: a sample that projects inside the frame behind the depth seen
there (by more than 5%, relative; the march starts 6% of the way out) is occluded and the point gets no light.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dynadepth.apps.keyframes import interpolate, write_frames
from dynadepth.export import world_points
from dynadepth.geometry import np_transform


@dataclass
class PointLight:
    keyframes: list[dict]  # "position" per keyframe (and optionally "intensity", "color")
    color: tuple[float, float, float] = (1.0, 0.85, 0.6)
    intensity: float = 1.0

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        position = interpolate(self.keyframes, "position", t, what="light")
        intensity = float(interpolate(self.keyframes, "intensity", t, (self.intensity,), "light")[0])
        colour = interpolate(self.keyframes, "color", t, self.color, "light")
        return position, intensity * colour


def normals_from_points(points: np.ndarray, towards: np.ndarray) -> np.ndarray:
    """(H, W, 3) unit normals of a grid of world points, oriented towards ``towards`` (the camera centre)."""
    du = np.gradient(points, axis=1)
    dv = np.gradient(points, axis=0)
    n = np.cross(du, dv)
    n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
    flip = np.einsum("hwc,hwc->hw", n, towards - points) < 0
    n[flip] *= -1
    return n


def shade(points: np.ndarray, normals: np.ndarray, light_position: np.ndarray, light_rgb: np.ndarray) -> np.ndarray:
    """(H, W, 3) light arriving at each point: rgb max(0, n . l) / d^2."""
    to_light = light_position - points
    distance2 = np.maximum(np.einsum("hwc,hwc->hw", to_light, to_light), 1e-12)
    cosine = np.clip(np.einsum("hwc,hwc->hw", normals, to_light) / np.sqrt(distance2), 0, None)
    return (cosine / distance2)[..., None] * light_rgb


def shadowed(points: np.ndarray, depth: np.ndarray, K: np.ndarray, world_from_cam: np.ndarray,
             light_position: np.ndarray, samples: int = 64, margin: float = 0.05) -> np.ndarray:
    """(H, W) bool: the segment point -> light passes behind the depth map somewhere (ray marching)."""
    height, width = depth.shape
    cam_from_world = np.linalg.inv(world_from_cam)
    occluded = np.zeros(depth.shape, bool)
    for s in np.linspace(0.06, 0.97, samples):  # not right at the surface, where its own noise would shadow it
        sample = points + s * (light_position - points)
        cam = np_transform(cam_from_world, sample)
        z = cam[..., 2]
        uv = cam @ K.T
        safe_z = np.where(z > 0, z, 1.0)
        u, v = np.rint(uv[..., 0] / safe_z), np.rint(uv[..., 1] / safe_z)
        inside = (z > 0) & (u >= 0) & (u < width) & (v >= 0) & (v < height)
        ui, vi = np.clip(u, 0, width - 1).astype(int), np.clip(v, 0, height - 1).astype(int)
        seen = depth[vi, ui]
        occluded |= inside & (seen < z * (1 - margin))
    return occluded


def relight(image: np.ndarray, depth: np.ndarray, K: np.ndarray, world_from_cam: np.ndarray, light: PointLight,
            t: float, ambient: float = 0.6, shadows: bool = False, smooth: float = 1.5) -> np.ndarray:
    """One frame lit by the light: uint8 (H, W, 3). Normals come from the depth smoothed by a Gaussian of
    ``smooth`` pixels (per-pixel depth noise would otherwise speckle the shading)."""
    from scipy.ndimage import gaussian_filter

    X = world_points(depth, K, world_from_cam)
    smoothed = gaussian_filter(depth.astype(np.float64), smooth, mode="nearest") if smooth > 0 else depth
    n = normals_from_points(world_points(smoothed, K, world_from_cam), world_from_cam[:3, 3])
    position, rgb = light.at(t)
    lit = shade(X, n, position, rgb)
    if shadows:
        lit[shadowed(X, depth, K, world_from_cam, position)] = 0
    out = image.astype(np.float64) / 255.0 * (ambient + lit)
    return np.rint(np.clip(out, 0, 1) * 255).astype(np.uint8)


def write_light(results, light: PointLight, out: Path, ambient: float, shadows: bool) -> None:
    """Every frame of ``results`` relit by ``light``: OUT/<name>.png and light.mp4."""
    frames = np.stack([relight(results.images[i], results.depth[i], results.K[i], results.world_from_cam[i], light, i,
                               ambient, shadows) for i in range(len(results.names))])
    write_frames(out, results.names, frames)
