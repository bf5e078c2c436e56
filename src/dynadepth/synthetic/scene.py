"""A ray-cast scene of rigid analytic primitives with exact ground truth between any two frames.

Everything here is float64 numpy and analytic: a surface point is identified by its object and its
coordinates in that object's own frame, so its position at any other time is exact, and so are
depth, optical flow, scene flow and visibility derived from it.

Conventions are the project's (docs/architecture.md): poses are ``world_from_*`` 4x4, cameras look
along +z with x right and y down, pixel (u, v) integer coordinates are pixel centres, depth is z-depth.
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass, field
from typing import Literal

import numpy as np
from scipy.spatial.transform import Rotation

from dynadepth.synthetic.texture import SolidTexture

log = logging.getLogger(__name__)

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
    """

    name: str
    kind: Literal["plane", "box", "sphere"]
    size: tuple[float, ...]
    trajectory: Trajectory
    texture: SolidTexture

    @property
    def moving(self) -> bool:
        return not self.trajectory.is_static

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
            return self._intersect_sphere(origin, direction)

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

    def _intersect_sphere(self, origin, direction):
        radius = self.size[0]
        a = np.einsum("ij,ij->i", direction, direction)
        b = 2.0 * direction @ origin
        c = origin @ origin - radius * radius
        disc = b * b - 4.0 * a * c
        s = (-b - np.sqrt(np.maximum(disc, 0.0))) / (2.0 * a)
        s = np.where((disc >= 0) & (s > 1e-9), s, np.inf)
        normal = origin + s[:, None] * direction
        normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
        return s, normal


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
        for index, obj in enumerate(self.objects):
            obj_pose = obj.trajectory.pose(i)
            rot_t = obj_pose[:3, :3].T
            s, normal = obj.intersect(rot_t @ (origin_world - obj_pose[:3, 3]), rays_world @ rot_t.T)
            closer = s < best
            best = np.where(closer, s, best)
            best_index = np.where(closer, index, best_index)
            best_normal = np.where(closer[:, None], normal @ rot_t, best_normal)  # back to world
        local = np.zeros((len(uv), 3))
        for index, obj in enumerate(self.objects):
            sel = best_index == index
            if np.any(sel):
                obj_pose = obj.trajectory.pose(i)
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
        out = np.full((self.height, self.width, 3), np.nan)
        for index, obj in enumerate(self.objects):
            sel = truth.object_index == index
            if np.any(sel):
                pose = obj.trajectory.pose(j)
                out[sel] = truth.local_point[sel] @ pose[:3, :3].T + pose[:3, 3]
        return out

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
