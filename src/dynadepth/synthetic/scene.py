"""A ray-cast scene of rigid analytic primitives with exact ground truth between any two frames.

Everything here is float64 numpy and analytic: a surface point is identified by its object and its
coordinates in that object's own frame, so its position at any other time is exact, and so are
depth, optical flow, scene flow and visibility derived from it.

Conventions are the project's (docs/architecture.md): poses are ``world_from_*`` 4x4, cameras look
along +z with x right and y down, pixel (u, v) integer coordinates are pixel centres, depth is z-depth.
"""

from __future__ import annotations

import logging
import math
from dataclasses import asdict, dataclass, field
from typing import Literal

import numpy as np
from scipy.spatial.transform import Rotation

from dynadepth.synthetic.materials import Material
from dynadepth.synthetic.texture import SolidTexture

log = logging.getLogger(__name__)

PrimitiveKind = Literal["plane", "box", "sphere", "cylinder", "dome"]

Vec3 = tuple[float, float, float]
_ZERO: Vec3 = (0.0, 0.0, 0.0)


@dataclass
class Trajectory:
    """A rigid motion over (continuous) frame time t, world_from_object(t).

    translation(t) = position + velocity t + acceleration t^2 / 2 + wobble * sin(2 pi t / wobble_period
    + wobble_phase) + kink_velocity * max(0, t - kink_time)
    rotation(t) = R(rotation) R(angular_velocity t + rot_wobble * sin(2 pi t / rot_wobble_period + phase))
    with R(.) the rotation of a rotation vector (radians). Velocities are per frame.
    """

    position: Vec3 = _ZERO
    velocity: Vec3 = _ZERO
    acceleration: Vec3 = _ZERO
    wobble: Vec3 = _ZERO
    wobble_period: float = 24.0
    wobble_phase: float = 0.0
    rotation: Vec3 = _ZERO
    angular_velocity: Vec3 = _ZERO
    rot_wobble: Vec3 = _ZERO
    rot_wobble_period: float = 24.0
    rot_wobble_phase: float = 0.0
    kink_time: float = 0.0
    kink_velocity: Vec3 = _ZERO

    @property
    def is_static(self) -> bool:
        moving = (self.velocity, self.acceleration, self.wobble, self.angular_velocity, self.rot_wobble,
                  self.kink_velocity)
        return not any(np.any(np.asarray(v) != 0.0) for v in moving)

    def translation(self, t: float) -> np.ndarray:
        vec = np.asarray
        phase = 2.0 * np.pi * t / self.wobble_period + self.wobble_phase
        return (vec(self.position) + vec(self.velocity) * t + 0.5 * vec(self.acceleration) * t * t
                + vec(self.wobble) * np.sin(phase) + vec(self.kink_velocity) * max(0.0, t - self.kink_time))

    def rotation_matrix(self, t: float) -> np.ndarray:
        phase = 2.0 * np.pi * t / self.rot_wobble_period + self.rot_wobble_phase
        spin = np.asarray(self.angular_velocity) * t + np.asarray(self.rot_wobble) * np.sin(phase)
        return Rotation.from_rotvec(self.rotation).as_matrix() @ Rotation.from_rotvec(spin).as_matrix()

    def pose(self, t: float) -> np.ndarray:
        """world_from_object at time t, (4, 4) float64."""
        pose = np.eye(4)
        pose[:3, :3] = self.rotation_matrix(t)
        pose[:3, 3] = self.translation(t)
        return pose

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}


@dataclass
class Primitive:
    """A textured analytic surface in its own frame, moving on a trajectory.

    kind "plane": the z = 0 plane, |x| <= size[0], |y| <= size[1] (inf: unbounded), facing either way.
    kind "box": |x| <= size[0], |y| <= size[1], |z| <= size[2] (half-sizes).
    kind "sphere": radius size[0] about the origin.
    kind "cylinder": radius size[0] about the y axis, |y| <= size[1], closed by its two caps.
    kind "dome": the inside of a sphere of radius size[0] about the origin (a sky around the scene).

    ``trajectory`` is a :class:`Trajectory` or any motion of :mod:`dynadepth.synthetic.motion`;
    ``material`` is what a physically based renderer paints the surface with (the ray-cast colour
    uses ``texture``); ``group`` names the figure a limb belongs to.
    """

    name: str
    kind: PrimitiveKind
    size: tuple[float, ...]
    trajectory: Trajectory
    texture: SolidTexture
    material: Material | None = None
    group: str | None = None  # the figure a limb belongs to (a person, a dog, a car): one moving thing

    @property
    def moving(self) -> bool:
        return not self.trajectory.is_static

    def hull_corners(self, pose: np.ndarray) -> np.ndarray | None:
        """World corners (K, 3) of a box in the object's frame that holds all of it at ``pose``; None when
        it is unbounded (an infinite plane, a dome)."""
        if self.kind == "dome" or not all(math.isfinite(x) for x in self.size):
            return None
        size = self.size
        if self.kind == "plane":
            half = (size[0], size[1], 0.0)
        elif self.kind == "box":
            half = (size[0], size[1], size[2])
        elif self.kind == "sphere":
            half = (size[0],) * 3
        else:  # cylinder about y
            half = (size[0], size[1], size[0])
        signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], np.float64)
        return (signs * np.asarray(half, np.float64)) @ pose[:3, :3].T + pose[:3, 3]

    def intersect(self, origin: np.ndarray, direction: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Nearest positive ray parameter s (N,) (inf: no hit) and the object-frame normal (N, 3).

        origin (3,) and direction (N, 3) are in the object's frame; s is invariant to rigid motion,
        so with camera-frame directions of unit z it is the z-depth of the hit.
        """
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            if self.kind == "plane":
                return self._intersect_plane(origin, direction)
            if self.kind == "box":
                return self._intersect_box(origin, direction)
            if self.kind == "cylinder":
                return self._intersect_cylinder(origin, direction)
            return self._intersect_sphere(origin, direction, inside=self.kind == "dome")

    def _intersect_plane(self, origin, direction):
        s = -origin[2] / direction[:, 2]
        hit_point = origin + s[:, None] * direction
        inside = (np.abs(hit_point[:, 0]) <= self.size[0]) & (np.abs(hit_point[:, 1]) <= self.size[1])
        s = np.where((s > 1e-9) & inside & np.isfinite(s), s, np.inf)
        normal = np.zeros_like(direction)
        normal[:, 2] = np.where(direction[:, 2] > 0, -1.0, 1.0)  # face the viewer
        return s, normal

    def _intersect_box(self, origin, direction):
        half = np.asarray(self.size[:3])
        t_low = (-half - origin) / direction
        t_high = (half - origin) / direction
        t_near = np.minimum(t_low, t_high)
        t_far = np.maximum(t_low, t_high)
        entry_axis = np.argmax(np.nan_to_num(t_near, nan=-np.inf), axis=1)
        s_near = np.take_along_axis(t_near, entry_axis[:, None], axis=1)[:, 0]
        s_far = np.nanmin(t_far, axis=1)
        s = np.where((s_near <= s_far) & (s_near > 1e-9), s_near, np.inf)
        normal = np.zeros_like(direction)
        rows = np.arange(len(direction))
        normal[rows, entry_axis] = -np.sign(direction[rows, entry_axis])
        return s, normal

    def _intersect_sphere(self, origin, direction, inside: bool = False):
        radius = self.size[0]
        a = np.einsum("ij,ij->i", direction, direction)
        b = 2.0 * direction @ origin
        c = origin @ origin - radius * radius
        disc = b * b - 4.0 * a * c
        root = np.sqrt(np.maximum(disc, 0.0))
        s = (-b + root if inside else -b - root) / (2.0 * a)  # a dome is seen from inside: the far root
        s = np.where((disc >= 0) & (s > 1e-9), s, np.inf)
        normal = origin + s[:, None] * direction
        normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
        return s, -normal if inside else normal

    def _intersect_cylinder(self, origin, direction):
        radius, half = self.size[0], self.size[1]
        dx, dy, dz = direction[:, 0], direction[:, 1], direction[:, 2]
        a = dx * dx + dz * dz
        b = 2.0 * (origin[0] * dx + origin[2] * dz)
        c = origin[0] ** 2 + origin[2] ** 2 - radius * radius
        disc = b * b - 4.0 * a * c
        side = (-b - np.sqrt(np.maximum(disc, 0.0))) / (2.0 * a)
        side_y = origin[1] + side * dy
        side = np.where((disc >= 0) & (side > 1e-9) & (np.abs(side_y) <= half) & np.isfinite(side), side, np.inf)
        caps = []
        for y in (-half, half):
            s = (y - origin[1]) / dy
            x, z = origin[0] + s * dx, origin[2] + s * dz
            caps.append(np.where((s > 1e-9) & (x * x + z * z <= radius * radius) & np.isfinite(s), s, np.inf))
        s = np.minimum(side, np.minimum(*caps))
        hit = origin + np.where(np.isfinite(s), s, 0.0)[:, None] * direction
        normal = np.zeros_like(direction)
        on_side = (s == side) & np.isfinite(s)
        normal[on_side, 0], normal[on_side, 2] = hit[on_side, 0] / radius, hit[on_side, 2] / radius
        normal[~on_side, 1] = np.sign(hit[~on_side, 1])
        return s, normal


class _RayBins:
    """Rays through pixel positions uv (N, 2) sorted into square cells of the image, so that the rays that may
    hit a small object are found from its projected bounding sphere without testing every ray."""

    CELL = 16.0

    def __init__(self, uv: np.ndarray, K: np.ndarray, height: int, width: int) -> None:
        self.K = K
        self.cols, self.rows = max(1, math.ceil(width / self.CELL)), max(1, math.ceil(height / self.CELL))
        col = np.clip(np.floor(uv[:, 0] / self.CELL), 0, self.cols - 1).astype(np.int64)
        row = np.clip(np.floor(uv[:, 1] / self.CELL), 0, self.rows - 1).astype(np.int64)
        cell = row * self.cols + col
        self.order = np.argsort(cell, kind="stable")
        self.start = np.searchsorted(cell[self.order], np.arange(self.rows * self.cols + 1))

    def near(self, cam_from_world: np.ndarray, corners: np.ndarray | None) -> np.ndarray | slice:
        """Indices of the rays that may hit an object inside the convex hull of ``corners`` (K, 3) (world);
        every ray (a slice) when it has none (unbounded) or straddles the camera's plane z = 0."""
        if corners is None:
            return slice(None)
        cam = corners @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
        if np.all(cam[:, 2] <= 0.0):
            return np.zeros(0, np.int64)  # wholly behind the camera: no ray hits it ahead
        if np.any(cam[:, 2] <= 1e-9):
            return slice(None)
        bounds = []
        for axis, focal, principal, cells in ((0, self.K[0, 0], self.K[0, 2], self.cols),
                                              (1, self.K[1, 1], self.K[1, 2], self.rows)):
            image = focal * cam[:, axis] / cam[:, 2] + principal  # the hull's projection's bounding box
            first = int(np.clip(np.floor(image.min() / self.CELL), 0, cells - 1))
            last = int(np.clip(np.floor(image.max() / self.CELL), 0, cells - 1))
            bounds.append((first, last))
        (c0, c1), (r0, r1) = bounds
        parts = [self.order[self.start[r * self.cols + c0]:self.start[r * self.cols + c1 + 1]]
                 for r in range(r0, r1 + 1)]
        return np.concatenate(parts) if parts else np.zeros(0, np.int64)


@dataclass
class Hits:
    """Nearest surface along each of N rays: object index (-1: none), z-depth, object-frame point."""

    object_index: np.ndarray  # (N,) int
    depth: np.ndarray  # (N,) float64, inf where no hit
    local_point: np.ndarray  # (N, 3) object-frame coordinates of the hit
    normal_world: np.ndarray  # (N, 3)


@dataclass
class FrameTruth:
    """Ground truth at the pixel centres of one frame."""

    depth: np.ndarray  # (H, W) float64 z-depth
    object_index: np.ndarray  # (H, W) int
    local_point: np.ndarray  # (H, W, 3)
    _groups: list | None = field(default=None, repr=False)

    def groups(self) -> list[tuple[int, np.ndarray]]:
        """(object index, flat pixel indices) for every object seen (cached)."""
        if self._groups is None:
            self._groups = _group_by(self.object_index.ravel())
        return self._groups


def _group_by(index: np.ndarray) -> list[tuple[int, np.ndarray]]:
    """(value, positions) of every value >= 0 of a 1-D int array, from one sort."""
    order = np.argsort(index, kind="stable")
    values, starts = np.unique(index[order], return_index=True)
    ends = np.append(starts[1:], len(order))
    return [(int(v), order[a:b]) for v, a, b in zip(values, starts, ends, strict=True) if v >= 0]


LIGHT_DIRECTION = np.array([-0.4, -0.8, -0.45]) / np.linalg.norm([-0.4, -0.8, -0.45])


@dataclass
class Scene:
    """Rigid primitives seen by a moving pinhole camera over ``frames`` frames.

    Attributes:
        name: scene name ("cube", "room", ...).
        height, width: image size in pixels.
        frames: number of frames.
        K: (3, 3) intrinsics, shared by all frames.
        camera: the camera's trajectory, world_from_cam(t).
        objects: the primitives; static ones have constant trajectories.
        seed: the seed the scene was built with (recorded in meta.json).
        supersample: n x n rays per pixel for anti-aliased colour (ground truth uses pixel centres).
        fps: frame rate written into video.mp4.
        logo: burn a broadcaster's logo into the top-right corner of every frame (:func:`logo_overlay`).
    """

    name: str
    height: int
    width: int
    frames: int
    K: np.ndarray
    camera: Trajectory
    objects: list[Primitive]
    seed: int = 0
    supersample: int = 3
    fps: float = 24.0
    logo: bool = False
    _truth_cache: dict[int, FrameTruth] = field(default_factory=dict, repr=False)

    # -- cameras ---------------------------------------------------------------------------------
    def world_from_cam(self, i: float) -> np.ndarray:
        """(4, 4) pose of frame i."""
        return self.camera.pose(i)

    @property
    def moving_objects(self) -> np.ndarray:
        """(num_objects,) bool: which objects move in the world."""
        return np.array([obj.moving for obj in self.objects])

    @property
    def group_of(self) -> np.ndarray:
        """(num_objects,) int: for each object the index of the first object of its group (itself when it has
        none): the limbs of one figure map to one moving thing."""
        first: dict[str, int] = {}
        return np.array([first.setdefault(obj.group, k) if obj.group else k for k, obj in enumerate(self.objects)])

    @property
    def photoreal(self) -> bool:
        """Whether every object has a material, so that a physically based renderer can paint the scene."""
        return all(obj.material is not None for obj in self.objects)

    # -- ray casting -----------------------------------------------------------------------------
    def cast(self, i: float, uv: np.ndarray, chunk: int = 1 << 18) -> Hits:
        """Cast rays through pixel positions uv (N, 2) of frame i and return the nearest hits."""
        uv = np.asarray(uv, np.float64).reshape(-1, 2)
        parts = [self._cast_chunk(i, uv[k:k + chunk]) for k in range(0, len(uv), chunk)]
        if len(parts) == 1:
            return parts[0]
        return Hits(*(np.concatenate([getattr(p, f) for p in parts]) for f in
                      ("object_index", "depth", "local_point", "normal_world")))

    def _cast_chunk(self, i: float, uv: np.ndarray) -> Hits:
        pose = self.world_from_cam(i)
        rays_cam = np.concatenate([uv, np.ones((len(uv), 1))], axis=1) @ np.linalg.inv(self.K).T  # z = 1
        rays_world = rays_cam @ pose[:3, :3].T
        origin_world = pose[:3, 3]
        best = np.full(len(uv), np.inf)
        best_index = np.full(len(uv), -1, dtype=np.int64)
        best_normal = np.zeros((len(uv), 3))
        bins = _RayBins(uv, self.K, self.height, self.width)
        cam_from_world = np.linalg.inv(pose)
        poses = [obj.trajectory.pose(i) for obj in self.objects]
        for index, obj in enumerate(self.objects):
            obj_pose = poses[index]
            rot_t = obj_pose[:3, :3].T
            rays = bins.near(cam_from_world, obj.hull_corners(obj_pose))
            s, normal = obj.intersect(rot_t @ (origin_world - obj_pose[:3, 3]), rays_world[rays] @ rot_t.T)
            closer = s < best[rays]
            rows = rays[closer] if isinstance(rays, np.ndarray) else np.flatnonzero(closer)
            best[rows] = s[closer]
            best_index[rows] = index
            best_normal[rows] = normal[closer] @ rot_t  # back to world
        local = np.zeros((len(uv), 3))
        for index, sel in _group_by(best_index):
            obj_pose = poses[index]
            world = origin_world + best[sel, None] * rays_world[sel]
            local[sel] = (world - obj_pose[:3, 3]) @ obj_pose[:3, :3]
        return Hits(best_index, best, local, best_normal)

    def pixel_centres(self) -> np.ndarray:
        """(H*W, 2) pixel centres (u, v), row-major."""
        v, u = np.mgrid[0:self.height, 0:self.width].astype(np.float64)
        return np.stack([u.ravel(), v.ravel()], axis=1)

    # -- ground truth ----------------------------------------------------------------------------
    def truth(self, i: int) -> FrameTruth:
        """Depth, object index and object-frame points at the pixel centres of frame i (cached)."""
        if i not in self._truth_cache:
            hits = self.cast(i, self.pixel_centres())
            shape = (self.height, self.width)
            self._truth_cache[i] = FrameTruth(hits.depth.reshape(shape), hits.object_index.reshape(shape),
                                              hits.local_point.reshape(*shape, 3))
        return self._truth_cache[i]

    def depth(self, i: int) -> np.ndarray:
        """(H, W) float64 z-depth of frame i."""
        return self.truth(i).depth

    def dynamic_mask(self, i: int) -> np.ndarray:
        """(H, W) bool: True where the visible surface moves in the world."""
        index = self.truth(i).object_index
        return np.where(index >= 0, self.moving_objects[np.maximum(index, 0)], False)

    def world_points_at(self, i: int, j: float) -> np.ndarray:
        """(H, W, 3) world positions at time j of the surface points seen at frame i's pixel centres."""
        truth = self.truth(i)
        out = np.full((self.height * self.width, 3), np.nan)
        local = truth.local_point.reshape(-1, 3)
        for index, sel in truth.groups():
            pose = self.objects[index].trajectory.pose(j)
            out[sel] = local[sel] @ pose[:3, :3].T + pose[:3, 3]
        return out.reshape(self.height, self.width, 3)

    def scene_flow(self, i: int, j: int) -> np.ndarray:
        """(H, W, 3) exact world-space scene flow S_{i->j} of frame i's pixels (zero where static)."""
        return self.world_points_at(i, j) - self.world_points_at(i, i)

    def flow(self, i: int, j: int, tolerance: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
        """Exact optical flow i -> j and target visibility.

        Returns:
            flow (H, W, 2) float64 (du, dv): where frame i's surface points land in frame j, whether
            or not they are visible there; visible (H, W) bool: the point is in front of camera j,
            inside its image ([-0.5, W - 0.5] x [-0.5, H - 0.5]) and not occluded (a ray cast through
            the landing position in frame j hits the same object at the same depth).
        """
        points = self.world_points_at(i, j).reshape(-1, 3)
        cam = (points - self.world_from_cam(j)[:3, 3]) @ self.world_from_cam(j)[:3, :3]
        z = cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            projected = (cam / z[:, None]) @ self.K.T
        target = projected[:, :2]
        flow = target - self.pixel_centres()
        inside = ((z > 1e-9) & (target[:, 0] >= -0.5) & (target[:, 0] <= self.width - 0.5)
                  & (target[:, 1] >= -0.5) & (target[:, 1] <= self.height - 0.5))
        visible = np.zeros(len(points), dtype=bool)
        if np.any(inside):
            hits = self.cast(j, target[inside])
            source_index = self.truth(i).object_index.reshape(-1)[inside]
            same = (hits.object_index == source_index) & (
                np.abs(hits.depth - z[inside]) <= tolerance * np.maximum(z[inside], 1.0))
            visible[np.flatnonzero(inside)[same]] = True
        shape = (self.height, self.width)
        return flow.reshape(*shape, 2), visible.reshape(shape)

    # -- colour ----------------------------------------------------------------------------------
    def render_rgb(self, i: int) -> np.ndarray:
        """(H, W, 3) float32 anti-aliased colour of frame i (n x n supersampling, box filter)."""
        n = self.supersample
        offsets = (np.arange(n) + 0.5) / n - 0.5
        du, dv = np.meshgrid(offsets, offsets, indexing="xy")
        centres = self.pixel_centres()
        samples = (centres[:, None, :] + np.stack([du.ravel(), dv.ravel()], axis=1)[None]).reshape(-1, 2)
        hits = self.cast(i, samples)
        colour = np.zeros((len(samples), 3))
        for index, obj in enumerate(self.objects):
            sel = hits.object_index == index
            if np.any(sel):
                colour[sel] = obj.texture(hits.local_point[sel])
        shading = 0.7 + 0.3 * np.clip(hits.normal_world @ -LIGHT_DIRECTION, 0.0, 1.0)
        colour *= shading[:, None]
        return colour.reshape(self.height, self.width, n * n, 3).mean(axis=2).astype(np.float32)

    # -- description -----------------------------------------------------------------------------
    def describe(self) -> dict:
        """JSON-ready description of the scene (for meta.json)."""
        return {
            "scene": self.name, "seed": self.seed, "height": self.height, "width": self.width,
            "frames": self.frames, "fps": self.fps, "supersample": self.supersample, "logo": self.logo,
            "K": self.K.tolist(), "camera": self.camera.to_dict(),
            "objects": [{"name": o.name, "kind": o.kind, "size": list(o.size), "moving": o.moving,
                         "texture_seed": o.texture.seed, "trajectory": o.trajectory.to_dict()}
                        | ({"material": o.material.to_dict()} if o.material else {})
                        | ({"group": o.group} if o.group else {})
                        for o in self.objects],
        }


_LOGO_GLYPHS = ("#...#.###.#...#.####",
                "#...#..#..#...#.#...",
                "#...#..#...#.#..###.",
                "#...#..#...#.#..#...",
                "####..###...#...####")
"""A 5-row pixel font spelling LIVE: the logo's lettering."""


def logo_overlay(height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """A broadcaster's logo for the top-right corner: (H, W) bool mask of its pixels and (H, W, 3) float32
    colour there (dark lettering on a light panel: edges that optical flow locks on to, fixed in the image
    while the scene moves behind it)."""
    glyphs = np.array([[c == "#" for c in row] for row in _LOGO_GLYPHS])
    cell = max(1, round(width * 0.01))
    pad = cell
    h, w = glyphs.shape[0] * cell + 2 * pad, glyphs.shape[1] * cell + 2 * pad
    top, right = max(1, round(0.04 * height)), max(1, round(0.03 * width))
    left = width - right - w
    mask = np.zeros((height, width), bool)
    colour = np.zeros((height, width, 3), np.float32)
    mask[top:top + h, left:left + w] = True
    colour[top:top + h, left:left + w] = (0.92, 0.9, 0.82)
    letters = np.kron(glyphs, np.ones((cell, cell), bool))
    box = colour[top + pad:top + pad + letters.shape[0], left + pad:left + pad + letters.shape[1]]
    box[letters] = (0.75, 0.08, 0.1)
    return mask, colour
