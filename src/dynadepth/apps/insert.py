"""Object insertion: a textured 3D object rendered with the video's cameras and composited by depth.

The object is a box or a sphere (analytic, the synthetic scenes' ray caster) or a triangle mesh file
(via trimesh: obj, ply, stl, glb, ...), placed by keyframes (:mod:`dynadepth.apps.keyframes`). Each
frame casts one ray per pixel through the object; where it is hit, the object's z-depth is compared
with the scene's depth at that pixel and the object is drawn only where it is nearer, so moving people
and objects that pass in front of it hide it. Shading: Lambert from a fixed direction plus ambient.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import cast

import numpy as np

from dynadepth.apps.keyframes import pose, write_frames
from dynadepth.extras import require
from dynadepth.geometry import np_pixel_rays
from dynadepth.io.atomic import save_npz
from dynadepth.io.errors import MissingInput, UsageError
from dynadepth.synthetic.scene import Primitive, PrimitiveKind, Trajectory
from dynadepth.synthetic.texture import SolidTexture

log = logging.getLogger(__name__)

LIGHT = np.array([-0.3, -0.8, -0.5]) / np.linalg.norm([-0.3, -0.8, -0.5])


@dataclass
class InsertedObject:
    kind: str  # box | sphere | mesh
    size: tuple[float, ...]  # box: half-sizes (x, y, z); sphere: (radius,); mesh: (scale,)
    keyframes: list[dict]
    color: tuple[float, float, float] = (0.9, 0.55, 0.15)
    mesh_path: str | None = None
    texture_seed: int = 7

    def __post_init__(self) -> None:
        if self.kind not in ("box", "sphere", "mesh"):
            raise UsageError(f"object kind {self.kind!r}: use box, sphere or a mesh file")
        self._mesh = _load_mesh(self.mesh_path, self.size[0]) if self.kind == "mesh" else None
        self._primitive = (None if self.kind == "mesh" else
                           Primitive("inserted", cast(PrimitiveKind, self.kind), self.size, Trajectory(),
                                     SolidTexture(self.texture_seed)))
        self.texture = SolidTexture(self.texture_seed, frequency=4.0)

    def intersect(self, origin: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """In the object's frame: ray parameter s (inf: miss), normals (N, 3), hit points (N, 3)."""
        if self._mesh is not None:
            return _intersect_mesh(self._mesh, origin, directions)
        assert self._primitive is not None  # a box or a sphere (__post_init__)
        s, normal = self._primitive.intersect(origin, directions)
        points = origin + np.where(np.isfinite(s), s, 0.0)[:, None] * directions
        return s, normal, points


def _load_mesh(path: str | None, scale: float):
    trimesh = require("trimesh", "inserting a mesh file")
    if path is None or not Path(path).is_file():
        raise MissingInput(f"{path}: no such mesh file (obj, ply, stl, glb, ...)")
    mesh = trimesh.load(path, force="mesh")
    if len(mesh.faces) == 0:
        raise UsageError(f"{path}: the mesh has no faces")
    mesh.apply_scale(scale)
    return mesh


def _intersect_mesh(mesh, origin: np.ndarray, directions: np.ndarray):
    s = np.full(len(directions), np.inf)
    normal = np.zeros_like(directions)
    points = np.zeros_like(directions)
    locations, ray_index, tri_index = mesh.ray.intersects_location(
        np.broadcast_to(origin, directions.shape), directions, multiple_hits=False)
    if len(ray_index):
        t = np.einsum("ij,ij->i", locations - origin, directions[ray_index]) / np.einsum(
            "ij,ij->i", directions[ray_index], directions[ray_index])
        s[ray_index] = t
        points[ray_index] = locations
        n = mesh.face_normals[tri_index]
        facing = np.einsum("ij,ij->i", n, directions[ray_index]) > 0
        n[facing] *= -1
        normal[ray_index] = n
    return s, normal, points


def render(obj: InsertedObject, t: float, K: np.ndarray, world_from_cam: np.ndarray,
           size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """The object in one frame: z-depth (H, W) (inf where it is not seen) and colour (H, W, 3) in [0, 1]."""
    height, width = size
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float64)
    rays_cam = np_pixel_rays(np.stack([xs, ys], -1).reshape(-1, 2), K)  # unit camera-z
    world_from_object = pose(obj.keyframes, t, "insert trajectory")
    object_from_cam = np.linalg.inv(world_from_object) @ world_from_cam
    origin = object_from_cam[:3, 3]
    directions = rays_cam @ object_from_cam[:3, :3].T
    s, normal, local = obj.intersect(origin, directions)
    hit = np.isfinite(s)
    normal_world = normal @ world_from_object[:3, :3].T
    lambert = np.clip(normal_world @ -LIGHT, 0, 1)
    texture = np.zeros(len(local))
    if hit.any():
        texture[hit] = obj.texture(local[hit]).mean(axis=1)
    base = np.asarray(obj.color)[None] * (0.6 + 0.4 * texture[:, None])
    colour = np.clip(base * (0.35 + 0.65 * lambert[:, None]), 0, 1)
    colour[~hit] = 0
    return s.reshape(height, width), colour.reshape(height, width, 3)


def composite(image: np.ndarray, scene_depth: np.ndarray, object_depth: np.ndarray,
              object_colour: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(composited uint8 image, visible (H, W) bool): the object drawn where it is nearer than the scene."""
    visible = np.isfinite(object_depth) & (object_depth < scene_depth)
    out = image.astype(np.float64) / 255.0
    out[visible] = object_colour[visible]
    return np.rint(out * 255).astype(np.uint8), visible


def insert(results, obj: InsertedObject, depth: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Composite the object into every frame; ``depth`` overrides the results' depth (e.g. ground truth)."""
    depth = results.depth if depth is None else depth
    frames, coverage, visible = [], [], []
    size = results.depth.shape[1:]
    for i in range(len(results.depth)):
        z, colour = render(obj, i, results.K[i], results.world_from_cam[i], size)
        image, vis = composite(results.images[i], depth[i], z, colour)
        frames.append(image)
        coverage.append(np.isfinite(z))
        visible.append(vis)
    return {"frames": np.stack(frames), "coverage": np.stack(coverage), "visible": np.stack(visible)}


def visibility_agreement(visible: np.ndarray, reference: np.ndarray, coverage: np.ndarray) -> float:
    """Share of the object's pixels (all frames) whose visibility matches the reference composite's."""
    return float((visible == reference)[coverage].mean()) if coverage.any() else float("nan")


def flicker(visible: np.ndarray, reference: np.ndarray, coverage: np.ndarray) -> float:
    """Share of object pixels (covered in frames i and i + 1) whose visibility flips between the two
    frames where the reference's does not."""
    both = coverage[:-1] & coverage[1:]
    if not both.any():
        return float("nan")
    flips = visible[:-1] != visible[1:]
    reference_flips = reference[:-1] != reference[1:]
    return float((flips & ~reference_flips)[both].mean())


def write_insert(results, obj: InsertedObject, out: Path) -> float:
    """Insert ``obj`` into every frame of ``results``: OUT/<name>.png, insert.mp4 and visibility.npz
    (``coverage``: pixels the object covers, ``visible``: those in front of the scene). Returns the share of
    covered pixels where it is visible."""
    rendered = insert(results, obj)
    write_frames(out, results.names, rendered["frames"])
    save_npz(out / "visibility.npz", coverage=rendered["coverage"], visible=rendered["visible"])
    return float(rendered["visible"].sum() / max(rendered["coverage"].sum(), 1))
