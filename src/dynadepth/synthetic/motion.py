"""Analytic motions beyond :class:`~dynadepth.synthetic.scene.Trajectory`: chains of rigid transforms
(limbs on a walk cycle, an object carried with the camera), a path that runs straight then turns, a ball
that rolls then bounces, and a camera that keeps a subject in view.

Every motion is a closed-form function of continuous frame time t giving ``world_from_object(t)`` (4, 4)
float64, so the ground truth built on it (depth, flow, scene flow, visibility) stays exact. Each has the
duck-typed interface the scene reads: ``pose(t)``, ``is_static`` and ``to_dict()``. World axes follow the
cameras' convention: y points down, so the ground is a plane y = const and "up" is -y.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Protocol

import numpy as np
from scipy.spatial.transform import Rotation

Vec3 = tuple[float, float, float]
_DOWN = np.array([0.0, 1.0, 0.0])


class Motion(Protocol):
    """What a scene needs of an object's or camera's motion."""

    @property
    def is_static(self) -> bool: ...

    def pose(self, t: float) -> np.ndarray: ...

    def to_dict(self) -> dict: ...


def yaw_matrix(heading: float) -> np.ndarray:
    """(3, 3) rotation about the world's y axis taking the object's +z to (sin h, 0, cos h)."""
    c, s = math.cos(heading), math.sin(heading)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rigid(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = rotation
    pose[:3, 3] = translation
    return pose


@dataclass
class Chain:
    """world_from_object(t) = parts[0].pose(t) @ parts[1].pose(t) @ ...: a limb hung from a joint of a body,
    an object held in front of a moving camera (the camera's motion, then an offset)."""

    parts: tuple

    @property
    def is_static(self) -> bool:
        return all(part.is_static for part in self.parts)

    def pose(self, t: float) -> np.ndarray:
        pose = np.eye(4)
        for part in self.parts:
            pose = pose @ part.pose(t)
        return pose

    def to_dict(self) -> dict:
        return {"chain": [part.to_dict() for part in self.parts]}


@dataclass
class Turn:
    """Along the ground at constant speed: straight on heading ``heading`` until ``turn_time``, then on a
    circular arc turning ``turn_rate`` radians a frame; the object's +z faces where it goes.

    Before the turn p(t) = start + speed t (sin h0, 0, cos h0); after it, with tau = t - turn_time and
    h = h0 + turn_rate tau, p = p(turn_time) + speed / turn_rate (cos h0 - cos h, 0, sin h - sin h0).
    """

    start: Vec3
    heading: float
    speed: float  # per frame
    turn_time: float = math.inf
    turn_rate: float = 0.0  # radians per frame

    @property
    def is_static(self) -> bool:
        return self.speed == 0.0 and self.turn_rate == 0.0

    def heading_at(self, t: float) -> float:
        return self.heading + self.turn_rate * max(0.0, t - self.turn_time)

    def pose(self, t: float) -> np.ndarray:
        h0 = self.heading
        straight = min(t, self.turn_time)
        position = np.asarray(self.start) + self.speed * straight * np.array([math.sin(h0), 0.0, math.cos(h0)])
        tau = t - self.turn_time
        if tau > 0 and self.turn_rate != 0.0:
            h = self.heading_at(t)
            radius = self.speed / self.turn_rate
            position = position + radius * np.array([math.cos(h0) - math.cos(h), 0.0, math.sin(h) - math.sin(h0)])
        elif tau > 0:
            position = position + self.speed * tau * np.array([math.sin(h0), 0.0, math.cos(h0)])
        return _rigid(yaw_matrix(self.heading_at(t)), position)

    def to_dict(self) -> dict:
        return {"turn": asdict(self)}


@dataclass
class RollBounce:
    """A ball of ``radius`` on the ground y = ``ground``: it rolls without slipping along ``heading`` at
    ``speed`` and, from ``bounce_time`` on, also hops: parabolic arcs of ``hop_frames`` frames (constant
    acceleration within each, as under gravity), the k-th hop ``hop_height`` x ``damping``^k high."""

    start: Vec3  # the centre at t = 0 (its y is replaced by ground - radius)
    heading: float
    speed: float
    radius: float
    ground: float
    bounce_time: float
    hop_height: float
    hop_frames: float
    damping: float = 0.7

    @property
    def is_static(self) -> bool:
        return self.speed == 0.0 and self.hop_height == 0.0

    def height(self, t: float) -> float:
        tau = t - self.bounce_time
        if tau <= 0:
            return 0.0
        hop = math.floor(tau / self.hop_frames)
        s = tau / self.hop_frames - hop
        return self.hop_height * self.damping**hop * 4.0 * s * (1.0 - s)

    def pose(self, t: float) -> np.ndarray:
        direction = np.array([math.sin(self.heading), 0.0, math.cos(self.heading)])
        position = np.asarray(self.start, np.float64) + self.speed * t * direction
        position[1] = self.ground - self.radius - self.height(t)
        # rolling: the contact point is at rest, so the spin axis is direction x up at distance / radius
        axis = np.cross(direction, -_DOWN)
        rotation = Rotation.from_rotvec(axis * (-self.speed * t / self.radius)).as_matrix()
        return _rigid(rotation, position)

    def to_dict(self) -> dict:
        return {"roll_bounce": asdict(self)}


@dataclass
class LookAt:
    """A camera at ``eye``'s position looking at ``target``'s position (+ ``offset`` in the target's frame),
    x right, y down (no roll): a pan that follows a subject."""

    eye: Motion
    target: Motion
    offset: Vec3 = (0.0, 0.0, 0.0)

    @property
    def is_static(self) -> bool:
        return self.eye.is_static and self.target.is_static

    def pose(self, t: float) -> np.ndarray:
        eye = self.eye.pose(t)[:3, 3]
        target_pose = self.target.pose(t)
        aim = target_pose[:3, :3] @ np.asarray(self.offset) + target_pose[:3, 3]
        forward = (aim - eye) / np.linalg.norm(aim - eye)
        right = np.cross(_DOWN, forward)
        right /= np.linalg.norm(right)
        down = np.cross(forward, right)
        return _rigid(np.stack([right, down, forward], axis=1), eye)

    def to_dict(self) -> dict:
        return {"look_at": {"eye": self.eye.to_dict(), "target": self.target.to_dict(), "offset": list(self.offset)}}
