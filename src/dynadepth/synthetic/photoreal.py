"""Scenes for the physically based renderer (:mod:`dynadepth.synthetic.render`): rooms and streets with
textured floors and walls, furniture, lights, a sky, and the moving things of casual video.

========== ======== ===================================================== ===============================
scene      where    what moves                                            camera
========== ======== ===================================================== ===============================
living     indoor   a person walks across; a ball rolls, then bounces     hand-held, walking sideways
kitchen    indoor   a dog trots on a turning path; a person walks away    tripod, slight drift
hallway    indoor   a cup carried with the camera; a ball bounces ahead   hand-held, walking forward
playroom   indoor   a dog runs across; a ball rolls then bounces          pans to follow the dog
office     indoor   a person walks and turns; a phone held in view        hand-held, walking sideways
street     outdoor  a car turns at the corner; a person on the pavement   hand-held, walking forward
park       outdoor  a dog runs on the grass; a ball bounces               pans to follow the dog
parking    outdoor  a car turns into the lot; another speeds up           tripod, slight drift
========== ======== ===================================================== ===============================

Every size, position, speed, colour and pattern is drawn from the seed within ranges that keep a
scene's character; motions are defined over the whole clip (a longer clip has the same motion in
smaller steps). The person and the dog are rigid limbs on a walk cycle (each limb its own primitive,
all of one figure in one ``group``); the car's wheels turn as it drives.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import cast

import numpy as np

from dynadepth.synthetic.materials import Material
from dynadepth.synthetic.motion import Chain, LookAt, RollBounce, Turn
from dynadepth.synthetic.scene import Primitive, PrimitiveKind, Scene, Trajectory
from dynadepth.synthetic.scenes import intrinsics
from dynadepth.synthetic.texture import SolidTexture

_HALF_PI = math.pi / 2
_FOV = 60.0  # degrees across: a phone's main camera, close to the NYU Kinect's 58-63


def _vec3(values) -> tuple[float, float, float]:
    x, y, z = (float(v) for v in values)
    return x, y, z


def _still(position=(0.0, 0.0, 0.0), rotation=(0.0, 0.0, 0.0)) -> Trajectory:
    return Trajectory(position=_vec3(position), rotation=_vec3(rotation))


class _Set:
    """Builds one scene: a seeded rng, the clip's span, and constructors for surfaces and figures."""

    def __init__(self, seed: int, frames: int) -> None:
        self.rng = np.random.default_rng(seed)
        self.span = max(frames - 1, 1)
        self.objects: list[Primitive] = []

    def u(self, low: float, high: float) -> float:
        return float(self.rng.uniform(low, high))

    def material(self, kind: str, tile: float = 1.0, tint=None, emission: float = 0.0) -> Material:
        return Material(kind, int(self.rng.integers(1 << 30)), tile, tint, emission)

    def choice(self, *options: str) -> str:
        return options[int(self.rng.integers(len(options)))]

    def colour(self, *choices) -> tuple[float, float, float]:
        return _vec3(choices[int(self.rng.integers(len(choices)))])

    def add(self, name: str, kind: str, size, motion, material: Material, group: str | None = None) -> Primitive:
        obj = Primitive(name, cast(PrimitiveKind, kind), tuple(float(s) for s in size), motion,
                        SolidTexture(seed=material.seed, frequency=2.0), material, group)
        self.objects.append(obj)
        return obj

    # -- surfaces --------------------------------------------------------------------------------
    def floor(self, name: str, y: float, half_x: float, half_z: float, centre_z: float, material: Material,
              centre_x: float = 0.0) -> None:
        """A horizontal rectangle y = const facing up (-y)."""
        self.add(name, "plane", (half_x, half_z), _still((centre_x, y, centre_z), (_HALF_PI, 0.0, 0.0)), material)

    def ceiling(self, name: str, y: float, half_x: float, half_z: float, centre_z: float, material: Material) -> None:
        self.add(name, "plane", (half_x, half_z), _still((0.0, y, centre_z), (-_HALF_PI, 0.0, 0.0)), material)

    def wall_z(self, name: str, z: float, half_x: float, half_y: float, centre_y: float, material: Material,
               facing: float = -1.0, centre_x: float = 0.0) -> None:
        """A wall z = const, its face toward ``facing`` z (-1: toward the camera at the origin)."""
        rotation = (0.0, math.pi, 0.0) if facing < 0 else (0.0, 0.0, 0.0)
        self.add(name, "plane", (half_x, half_y), _still((centre_x, centre_y, z), rotation), material)

    def wall_x(self, name: str, x: float, half_z: float, half_y: float, centre_y: float, centre_z: float,
               material: Material) -> None:
        """A wall x = const facing the room's middle (x = 0)."""
        rotation = (0.0, -_HALF_PI, 0.0) if x > 0 else (0.0, _HALF_PI, 0.0)
        self.add(name, "plane", (half_z, half_y), _still((x, centre_y, centre_z), rotation), material)

    def box(self, name: str, centre, half, material: Material, yaw: float = 0.0) -> None:
        self.add(name, "box", half, _still(centre, (0.0, yaw, 0.0)), material)

    # -- furniture -------------------------------------------------------------------------------
    def table(self, name: str, x: float, z: float, ground: float, yaw: float = 0.0) -> None:
        wood = self.material("wood", 0.8)
        top_h, half_x, half_z = self.u(0.72, 0.78), self.u(0.45, 0.7), self.u(0.35, 0.5)
        c, s = math.cos(yaw), math.sin(yaw)
        self.box(f"{name}_top", (x, ground - top_h, z), (half_x, 0.025, half_z), wood, yaw)
        for k, (dx, dz) in enumerate([(-1, -1), (-1, 1), (1, -1), (1, 1)]):
            lx, lz = dx * (half_x - 0.05), dz * (half_z - 0.05)
            self.box(f"{name}_leg{k}", (x + c * lx + s * lz, ground - top_h / 2, z - s * lx + c * lz),
                     (0.025, top_h / 2 - 0.025, 0.025), wood, yaw)

    def chair(self, name: str, x: float, z: float, ground: float, yaw: float = 0.0) -> None:
        paint = self.material("paint", 0.5, tint=self.colour((0.5, 0.35, 0.2), (0.15, 0.2, 0.3), (0.6, 0.6, 0.55)))
        c, s = math.cos(yaw), math.sin(yaw)
        self.box(f"{name}_seat", (x, ground - 0.45, z), (0.21, 0.02, 0.21), paint, yaw)
        self.box(f"{name}_back", (x - s * 0.2, ground - 0.7, z - c * 0.2), (0.21, 0.23, 0.02), paint, yaw)
        for k, (dx, dz) in enumerate([(-1, -1), (-1, 1), (1, -1), (1, 1)]):
            lx, lz = dx * 0.18, dz * 0.18
            self.box(f"{name}_leg{k}", (x + c * lx + s * lz, ground - 0.22, z - s * lx + c * lz), (0.018, 0.22, 0.018),
                     paint, yaw)

    def shelf(self, name: str, x: float, z: float, ground: float, yaw: float = 0.0) -> None:
        wood = self.material("wood", 0.6)
        height, half_w, half_d = self.u(1.6, 2.0), self.u(0.4, 0.6), 0.17
        c, s = math.cos(yaw), math.sin(yaw)

        def at(lx, lz):
            return x + c * lx + s * lz, z - s * lx + c * lz

        for side in (-1, 1):
            px, pz = at(side * half_w, 0.0)
            self.box(f"{name}_side{side:+d}", (px, ground - height / 2, pz), (0.02, height / 2, half_d), wood, yaw)
        shelves = 4
        for k in range(shelves + 1):
            y = ground - 0.05 - k * (height - 0.1) / shelves
            self.box(f"{name}_board{k}", (x, y, z), (half_w, 0.015, half_d), wood, yaw)
            if k < shelves:  # a row of books or boxes on every board
                lx = -half_w + 0.05
                while lx < half_w - 0.12:
                    w, h = self.u(0.02, 0.06), self.u(0.1, 0.16)
                    bx, bz = at(lx + w, 0.0)
                    self.box(f"{name}_book{k}_{len(self.objects)}", (bx, y - 0.015 - h, bz), (w, h, half_d * 0.8),
                             self.material("paint", 0.3, tint=tuple(self.rng.uniform(0.1, 0.8, 3))), yaw)
                    lx += 2 * w + self.u(0.005, 0.05)

    def sofa(self, name: str, x: float, z: float, ground: float, yaw: float = 0.0) -> None:
        fabric = self.material("fabric", 0.5, tint=self.colour((0.3, 0.35, 0.5), (0.5, 0.3, 0.25), (0.35, 0.4, 0.3)))
        c, s = math.cos(yaw), math.sin(yaw)
        half_w = self.u(0.8, 1.1)
        self.box(f"{name}_seat", (x, ground - 0.22, z), (half_w, 0.22, 0.45), fabric, yaw)
        self.box(f"{name}_back", (x - s * 0.38, ground - 0.6, z - c * 0.38), (half_w, 0.25, 0.1), fabric, yaw)
        for side in (-1, 1):
            self.box(f"{name}_arm{side:+d}", (x + c * side * half_w, ground - 0.32, z - s * side * half_w),
                     (0.1, 0.32, 0.45), fabric, yaw)

    def boxes(self, name: str, x: float, z: float, ground: float, count: int) -> None:
        for k in range(count):
            half = (self.u(0.12, 0.3), self.u(0.1, 0.25), self.u(0.12, 0.3))
            self.box(f"{name}{k}", (x + self.u(-0.6, 0.6), ground - half[1], z + self.u(-0.5, 0.5)), half,
                     self.material("paint", 0.4, tint=self.colour((0.55, 0.4, 0.25), (0.6, 0.55, 0.45),
                                                                    (0.3, 0.3, 0.35))), self.u(-0.6, 0.6))

    def tree(self, name: str, x: float, z: float, ground: float) -> None:
        bark = self.material("fur", 0.5, tint=(0.25, 0.17, 0.1))
        trunk = self.u(1.8, 2.6)
        self.add(f"{name}_trunk", "cylinder", (self.u(0.12, 0.2), trunk / 2), _still((x, ground - trunk / 2, z)), bark)
        leaves = self.material("leaves", 1.0)
        for k in range(3):
            radius = self.u(0.8, 1.3)
            self.add(f"{name}_crown{k}", "sphere", (radius,),
                     _still((x + self.u(-0.5, 0.5), ground - trunk - radius * self.u(0.3, 0.8), z + self.u(-0.5, 0.5)),
                            tuple(self.rng.uniform(0, 3, 3))), leaves)

    def building(self, name: str, x: float, z: float, ground: float, half, yaw: float = 0.0) -> None:
        facade = self.material(self.choice("brick", "plaster", "concrete"), 2.0)
        self.box(name, (x, ground - half[1], z), half, facade, yaw)

    # -- lights and sky --------------------------------------------------------------------------
    def ceiling_light(self, name: str, x: float, y: float, z: float, half: float, emission: float) -> None:
        self.add(name, "plane", (half, half), _still((x, y + 0.005, z), (-_HALF_PI, 0.0, 0.0)),
                 self.material("light", 1.0, tint=(1.0, 0.92, 0.8), emission=emission))

    def window(self, name: str, wall_z: float, x: float, y: float, half_x: float, half_y: float,
               emission: float) -> None:
        self.add(name, "plane", (half_x, half_y), _still((x, y, wall_z - 0.005), (0.0, math.pi, 0.0)),
                 self.material("light", 1.0, tint=(0.8, 0.9, 1.0), emission=emission))

    def sky(self, ground: float) -> None:
        self.add("sky", "dome", (1500.0,), _still((0.0, ground, 0.0)), self.material("sky", 1.0, emission=1.0))
        elevation, azimuth = self.u(0.6, 1.0), self.u(2.4, 3.9)  # high, behind the camera
        distance, radius = 600.0, 12.0
        direction = np.array([math.sin(azimuth) * math.cos(elevation), -math.sin(elevation),
                              math.cos(azimuth) * math.cos(elevation)])
        self.add("sun", "sphere", (radius,), _still(distance * direction),
                 self.material("light", 1.0, tint=(1.0, 0.95, 0.85), emission=self.u(2500.0, 3500.0)))

    # -- moving things ---------------------------------------------------------------------------
    def person(self, name: str, path, ground: float, speed: float) -> None:
        """Rigid limbs on a walk cycle hung from a pelvis moving on ``path`` (its +z forward)."""
        scale = self.u(0.92, 1.08)
        skin = self.material("skin", 0.3)
        shirt = self.material("fabric", 0.3, tint=tuple(self.rng.uniform(0.1, 0.8, 3)))
        trousers = self.material("fabric", 0.3, tint=self.colour((0.12, 0.15, 0.3), (0.3, 0.28, 0.25), (0.1, 0.1, 0.1)))
        stride = 0.75 * scale
        period = 2 * stride / max(speed, 1e-6)  # frames per full cycle (two steps)
        phase = self.u(0, 2 * math.pi)
        hip_h = 0.92 * scale
        body = Chain((path, Trajectory(position=(0.0, ground - hip_h, 0.0), wobble=(0.0, 0.02 * scale, 0.0),
                                       wobble_period=period / 2, wobble_phase=2 * phase)))
        part = lambda *chain: Chain((body, *chain))  # noqa: E731
        self.add(f"{name}_pelvis", "box", (0.16 * scale, 0.08 * scale, 0.1 * scale), body, trousers, name)
        self.add(f"{name}_torso", "box", (0.18 * scale, 0.25 * scale, 0.1 * scale),
                 part(_still((0.0, -0.33 * scale, 0.0))), shirt, name)
        self.add(f"{name}_head", "sphere", (0.11 * scale,), part(_still((0.0, -0.72 * scale, 0.0))), skin, name)
        self.add(f"{name}_neck", "cylinder", (0.045 * scale, 0.05 * scale), part(_still((0.0, -0.6 * scale, 0.0))),
                 skin, name)
        swing = 0.45
        for side, sign in (("left", -1.0), ("right", 1.0)):
            leg_phase = phase + (0.0 if sign > 0 else math.pi)
            hip = Trajectory(position=(sign * 0.09 * scale, 0.02 * scale, 0.0), rot_wobble=(swing, 0.0, 0.0),
                             rot_wobble_period=period, rot_wobble_phase=leg_phase)
            self.add(f"{name}_{side}_thigh", "cylinder", (0.07 * scale, 0.21 * scale),
                     part(hip, _still((0.0, 0.21 * scale, 0.0))), trousers, name)
            knee = Trajectory(position=(0.0, 0.43 * scale, 0.0), rotation=(-0.35, 0.0, 0.0),
                              rot_wobble=(0.3, 0.0, 0.0), rot_wobble_period=period, rot_wobble_phase=leg_phase - 1.2)
            self.add(f"{name}_{side}_shin", "cylinder", (0.055 * scale, 0.21 * scale),
                     part(hip, knee, _still((0.0, 0.21 * scale, 0.0))), trousers, name)
            self.add(f"{name}_{side}_foot", "box", (0.05 * scale, 0.035 * scale, 0.12 * scale),
                     part(hip, knee, _still((0.0, 0.45 * scale, 0.05 * scale))), self.material("rubber", 0.2), name)
            arm_phase = leg_phase + math.pi
            shoulder = Trajectory(position=(sign * 0.23 * scale, -0.53 * scale, 0.0), rot_wobble=(0.35, 0.0, 0.0),
                                  rot_wobble_period=period, rot_wobble_phase=arm_phase,
                                  rotation=(0.0, 0.0, -sign * 0.08))
            self.add(f"{name}_{side}_upper_arm", "cylinder", (0.045 * scale, 0.14 * scale),
                     part(shoulder, _still((0.0, 0.14 * scale, 0.0))), shirt, name)
            elbow = Trajectory(position=(0.0, 0.29 * scale, 0.0), rotation=(0.35, 0.0, 0.0),
                               rot_wobble=(0.15, 0.0, 0.0), rot_wobble_period=period, rot_wobble_phase=arm_phase)
            self.add(f"{name}_{side}_forearm", "cylinder", (0.038 * scale, 0.13 * scale),
                     part(shoulder, elbow, _still((0.0, 0.13 * scale, 0.0))), skin, name)

    def dog(self, name: str, path, ground: float, speed: float) -> None:
        """A quadruped trotting on ``path``: diagonal legs in step, a wagging tail."""
        scale = self.u(0.85, 1.2)
        fur = self.material("fur", 0.3, tint=self.colour((0.45, 0.3, 0.15), (0.15, 0.12, 0.1), (0.7, 0.6, 0.45)))
        period = 0.9 * scale / max(speed, 1e-6)
        phase = self.u(0, 2 * math.pi)
        leg = 0.22 * scale
        body = Chain((path, Trajectory(position=(0.0, ground - 2 * leg - 0.1 * scale, 0.0),
                                       wobble=(0.0, 0.012 * scale, 0.0), wobble_period=period / 2)))
        part = lambda *chain: Chain((body, *chain))  # noqa: E731
        self.add(f"{name}_body", "box", (0.12 * scale, 0.11 * scale, 0.3 * scale), body, fur, name)
        neck = _still((0.0, -0.12 * scale, 0.3 * scale), (-0.6, 0.0, 0.0))
        self.add(f"{name}_neck", "cylinder", (0.06 * scale, 0.08 * scale), part(neck), fur, name)
        head = Trajectory(position=(0.0, -0.22 * scale, 0.38 * scale), rot_wobble=(0.0, 0.12, 0.0),
                          rot_wobble_period=period * 1.7)
        self.add(f"{name}_head", "box", (0.08 * scale, 0.08 * scale, 0.1 * scale), part(head), fur, name)
        self.add(f"{name}_snout", "box", (0.045 * scale, 0.04 * scale, 0.07 * scale),
                 part(head, _still((0.0, 0.03 * scale, 0.14 * scale))), fur, name)
        for k, sign in enumerate((-1.0, 1.0)):
            self.add(f"{name}_ear{k}", "box", (0.025 * scale, 0.05 * scale, 0.015 * scale),
                     part(head, _still((sign * 0.055 * scale, -0.1 * scale, -0.02 * scale))), fur, name)
        for k, (sx, sz) in enumerate([(-1, 1), (1, 1), (-1, -1), (1, -1)]):
            leg_phase = phase + (0.0 if k in (0, 3) else math.pi)  # diagonal pairs together: a trot
            hip = Trajectory(position=(sx * 0.08 * scale, 0.06 * scale, sz * 0.22 * scale), rot_wobble=(0.45, 0.0, 0.0),
                             rot_wobble_period=period, rot_wobble_phase=leg_phase)
            self.add(f"{name}_leg{k}_upper", "cylinder", (0.035 * scale, leg / 2),
                     part(hip, _still((0.0, leg / 2, 0.0))), fur, name)
            knee = Trajectory(position=(0.0, leg, 0.0), rotation=(0.25 * sz, 0.0, 0.0), rot_wobble=(0.25, 0.0, 0.0),
                              rot_wobble_period=period, rot_wobble_phase=leg_phase - 1.0)
            self.add(f"{name}_leg{k}_lower", "cylinder", (0.028 * scale, leg / 2),
                     part(hip, knee, _still((0.0, leg / 2, 0.0))), fur, name)
        tail = Trajectory(position=(0.0, -0.08 * scale, -0.3 * scale), rotation=(-0.9, 0.0, 0.0),
                          rot_wobble=(0.0, 0.6, 0.0), rot_wobble_period=period / 1.5)
        self.add(f"{name}_tail", "cylinder", (0.02 * scale, 0.12 * scale),
                 part(tail, _still((0.0, -0.12 * scale, 0.0))), fur, name)

    def ball(self, name: str, start, heading: float, speed: float, ground: float, bounce_at: float) -> None:
        radius = self.u(0.1, 0.16)
        motion = RollBounce(start=_vec3(start), heading=heading, speed=speed, radius=radius,
                            ground=ground, bounce_time=bounce_at * self.span, hop_height=self.u(0.3, 0.5),
                            hop_frames=self.span * self.u(0.15, 0.22), damping=self.u(0.6, 0.75))
        paint = self.material("paint", 0.15, tint=self.colour((0.8, 0.1, 0.1), (0.1, 0.3, 0.8), (0.9, 0.7, 0.1)))
        self.add(name, "sphere", (radius,), motion, paint, name)

    def car(self, name: str, path, ground: float, speed: float) -> None:
        """A car body, cabin and four wheels on ``path`` (its +z forward), the wheels turning at ``speed``."""
        paint = self.material("paint", 1.0, tint=self.colour((0.7, 0.05, 0.05), (0.1, 0.2, 0.5), (0.8, 0.8, 0.8),
                                                              (0.1, 0.1, 0.1)))
        glass = self.material("paint", 1.0, tint=(0.05, 0.07, 0.1))
        wheel_r, half_w, half_l = 0.33, self.u(0.85, 0.95), self.u(2.0, 2.3)
        body = Chain((path, _still((0.0, ground - wheel_r - 0.3, 0.0))))
        self.add(f"{name}_body", "box", (half_w, 0.32, half_l), body, paint, name)
        self.add(f"{name}_cabin", "box", (half_w * 0.9, 0.27, half_l * 0.5),
                 Chain((body, _still((0.0, -0.58, -0.15 * half_l)))), glass, name)
        spin = speed / wheel_r
        rubber = self.material("rubber", 0.3)
        for k, (sx, sz) in enumerate([(-1, 1), (1, 1), (-1, -1), (1, -1)]):
            wheel = Trajectory(position=(sx * (half_w - 0.05), 0.3, sz * half_l * 0.65), rotation=(0.0, 0.0, _HALF_PI),
                               angular_velocity=(0.0, -spin, 0.0))
            self.add(f"{name}_wheel{k}", "cylinder", (wheel_r, 0.11), Chain((body, wheel)), rubber, name)

    def carried(self, name: str, camera, offset, kind: str) -> None:
        """An object held in front of the moving camera (its motion is the camera's, plus a hand's tremor)."""
        hand = Trajectory(position=_vec3(offset), wobble=(0.006, 0.008, 0.004),
                          wobble_period=self.span / self.u(2.5, 4.0), rotation=(0.2, self.u(-0.4, 0.4), 0.0),
                          rot_wobble=(0.02, 0.03, 0.0), rot_wobble_period=self.span / 3.0)
        if kind == "cup":
            self.add(name, "cylinder", (0.04, 0.05), Chain((camera, hand)),
                     self.material("paint", 0.1, tint=self.colour((0.9, 0.9, 0.85), (0.2, 0.4, 0.7))), name)
        else:
            self.add(name, "box", (0.035, 0.07, 0.005), Chain((camera, hand)), self.material("rubber", 0.1), name)

    def scene(self, name: str, camera, frames: int, height: int, width: int, seed: int) -> Scene:
        return Scene(name, height, width, frames, intrinsics(height, width, _FOV), camera, self.objects, seed=seed,
                     supersample=1)


def handheld(s: _Set, start, travel, wobble: float = 0.02, yaw: float = 0.0) -> Trajectory:
    """A camera carried while walking: steady travel, a bob and sway of ``wobble`` metres, small turns."""
    return Trajectory(position=_vec3(start), velocity=_vec3(float(t) / s.span for t in travel),
                      wobble=(wobble, wobble * 1.3, wobble * 0.3), wobble_period=s.span / s.u(2.0, 3.0),
                      wobble_phase=s.u(0, 2 * math.pi), rotation=(-s.u(0.08, 0.16), yaw, 0.0),
                      rot_wobble=(0.012, 0.016, 0.006), rot_wobble_period=s.span / s.u(1.5, 2.2),
                      rot_wobble_phase=s.u(0, 2 * math.pi))


def tripod(s: _Set, start, yaw: float, pitch: float) -> Trajectory:
    """A camera on a tripod, tilted down by ``pitch`` radians, that drifts a little (a centimetre or two, a
    fraction of a degree)."""
    return Trajectory(position=_vec3(start),
                      velocity=(s.u(-0.02, 0.02) / s.span, s.u(-0.005, 0.005) / s.span, s.u(-0.02, 0.02) / s.span),
                      rotation=(-pitch, yaw, 0.0), angular_velocity=(0.0, s.u(-0.006, 0.006) / s.span, 0.0))


def following(s: _Set, subject, aim: float) -> LookAt:
    """A camera held still (a hand's slight sway) that turns to keep ``subject`` in view, aimed at height
    ``aim`` (world y) above the subject's path."""
    eye = Trajectory(position=(s.u(-0.2, 0.2), 0.0, 0.0), wobble=(0.01, 0.015, 0.0), wobble_period=s.span / 2.5)
    return LookAt(eye, subject, offset=(0.0, aim, 0.0))


def _room(s: _Set, half_x: float, depth: float, height: float, back: float, floor: str, walls: str) -> float:
    """Floor, ceiling and four walls around a camera near z = 0 (the room runs from z = back to depth);
    returns the floor's y (the camera is at y = 0, about 1.5 m up)."""
    ground = s.u(1.45, 1.6)
    middle = (depth + back) / 2
    half_z = (depth - back) / 2
    tile = {"wood": 1.2, "tiles": 1.0}.get(floor, 1.0)
    s.floor("floor", ground, half_x, half_z, middle, s.material(floor, tile))
    s.ceiling("ceiling", ground - height, half_x, half_z, middle, s.material("plaster", 2.0))
    wall = s.material(walls, 1.5)
    centre_y = ground - height / 2
    s.wall_z("back_wall", depth, half_x, height / 2, centre_y, wall)
    s.wall_z("front_wall", back, half_x, height / 2, centre_y, wall, facing=1.0)
    s.wall_x("left_wall", -half_x, half_z, height / 2, centre_y, middle, wall)
    s.wall_x("right_wall", half_x, half_z, height / 2, centre_y, middle, wall)
    return ground


def _lights(s: _Set, ground: float, height: float, positions, window_z: float | None = None) -> None:
    for k, (x, z) in enumerate(positions):
        s.ceiling_light(f"light{k}", x, ground - height, z, s.u(0.25, 0.4), s.u(25.0, 40.0))
    if window_z is not None:
        s.window("window", window_z, s.u(-1.0, 1.0), ground - s.u(1.3, 1.6), s.u(0.6, 0.9), s.u(0.5, 0.7),
                 s.u(6.0, 10.0))


def build_living(frames: int = 48, height: int = 256, width: int = 448, seed: int = 0) -> Scene:
    s = _Set(seed, frames)
    room_h = s.u(2.5, 2.8)
    ground = _room(s, 3.2, 6.5, room_h, -1.5, "wood", "plaster")
    _lights(s, ground, room_h, [(-1.0, 2.5), (1.2, 4.5)], window_z=6.5)
    s.sofa("sofa", s.u(-1.2, -0.6), s.u(5.4, 5.7), ground)
    s.table("table", s.u(0.6, 1.4), s.u(3.6, 4.2), ground, s.u(-0.3, 0.3))
    s.chair("chair", s.u(1.8, 2.2), s.u(4.3, 4.8), ground, s.u(-1.2, -0.8))
    s.shelf("shelf", 2.95, s.u(2.0, 3.0), ground, -_HALF_PI)
    s.boxes("box", -2.3, 3.0, ground, 2)
    speed = s.u(2.4, 3.0) / s.span
    s.person("person", Turn((s.u(-2.2, -1.8), 0.0, s.u(3.2, 3.8)), _HALF_PI + s.u(-0.15, 0.15), speed), ground,
             speed)
    s.ball("ball", (s.u(0.8, 1.4), 0.0, s.u(3.6, 4.2)), -_HALF_PI + s.u(-0.4, 0.4), s.u(1.2, 1.6) / s.span, ground,
           s.u(0.3, 0.5))
    camera = handheld(s, (s.u(-0.4, 0.0), 0.0, 0.0), (s.u(0.6, 0.9), 0.0, s.u(0.1, 0.3)), yaw=s.u(-0.1, 0.1))
    return s.scene("living", camera, frames, height, width, seed)


def build_kitchen(frames: int = 48, height: int = 256, width: int = 448, seed: int = 0) -> Scene:
    s = _Set(seed, frames)
    room_h = s.u(2.4, 2.7)
    ground = _room(s, 2.8, 7.0, room_h, -1.0, "tiles", "plaster")
    _lights(s, ground, room_h, [(0.0, 2.0), (0.0, 5.0)], window_z=7.0)
    for k in range(4):  # a counter along the right wall, cupboards above it
        s.box(f"counter{k}", (2.5, ground - 0.45, 2.0 + 1.0 * k), (0.3, 0.45, 0.49),
              s.material("paint", 0.6, tint=(0.8, 0.8, 0.75)))
        s.box(f"cupboard{k}", (2.6, ground - 1.9, 2.0 + 1.0 * k), (0.2, 0.35, 0.48), s.material("wood", 0.6))
    s.table("table", s.u(-1.0, -0.4), s.u(4.2, 4.8), ground)
    s.chair("chair0", s.u(-1.9, -1.6), s.u(4.3, 4.7), ground, _HALF_PI)
    s.chair("chair1", s.u(0.1, 0.4), s.u(4.3, 4.7), ground, -_HALF_PI)
    s.boxes("bin", -2.3, 2.2, ground, 1)
    dog_speed = s.u(1.8, 2.4) / s.span
    s.dog("dog", Turn((s.u(-1.6, -1.2), 0.0, s.u(2.2, 2.6)), s.u(0.3, 0.6), dog_speed, turn_time=0.3 * s.span,
                      turn_rate=s.u(1.0, 1.5) / s.span), ground, dog_speed)
    speed = s.u(1.4, 1.8) / s.span
    s.person("person", Turn((s.u(0.6, 1.0), 0.0, s.u(3.0, 3.4)), s.u(-0.2, 0.2), speed), ground, speed)
    camera = tripod(s, (s.u(-0.3, 0.3), s.u(-0.1, 0.1), 0.0), s.u(-0.1, 0.1), s.u(0.15, 0.25))
    return s.scene("kitchen", camera, frames, height, width, seed)


def build_hallway(frames: int = 48, height: int = 256, width: int = 448, seed: int = 0) -> Scene:
    s = _Set(seed, frames)
    room_h = s.u(2.4, 2.6)
    ground = _room(s, 1.2, 10.0, room_h, -1.0, "wood", s.choice("plaster", "brick"))
    _lights(s, ground, room_h, [(0.0, 1.5), (0.0, 4.5), (0.0, 7.5)])
    for k in range(3):  # doors and a cabinet along the walls
        side = 1 if k % 2 else -1
        s.box(f"door{k}", (side * 1.19, ground - 1.0, 2.5 + 2.5 * k), (0.02, 1.0, 0.45), s.material("wood", 1.0))
    s.box("cabinet", (-0.95, ground - 0.45, 5.5), (0.22, 0.45, 0.5), s.material("paint", 0.5, tint=(0.3, 0.35, 0.3)))
    s.boxes("parcel", 0.6, 7.5, ground, 2)
    camera = handheld(s, (0.0, 0.0, 0.0), (s.u(-0.1, 0.1), 0.0, s.u(1.6, 2.2)), wobble=0.025)
    s.carried("cup", camera, (s.u(0.12, 0.18), s.u(0.07, 0.1), s.u(0.45, 0.55)), "cup")
    s.ball("ball", (s.u(-0.4, 0.4), 0.0, s.u(5.5, 6.5)), s.u(-0.2, 0.2), s.u(0.5, 1.0) / s.span, ground, s.u(0.1, 0.3))
    return s.scene("hallway", camera, frames, height, width, seed)


def build_playroom(frames: int = 48, height: int = 256, width: int = 448, seed: int = 0) -> Scene:
    s = _Set(seed, frames)
    room_h = s.u(2.5, 2.8)
    ground = _room(s, 4.0, 7.0, room_h, -2.0, s.choice("wood", "tiles"), "plaster")
    _lights(s, ground, room_h, [(-1.5, 3.0), (1.5, 3.0)], window_z=7.0)
    s.shelf("shelf", s.u(-1.5, -0.5), 6.7, ground, math.pi)
    s.sofa("sofa", -3.3, s.u(3.5, 4.5), ground, _HALF_PI)
    s.boxes("toy", s.u(1.0, 2.0), s.u(5.0, 6.0), ground, 3)
    s.table("table", s.u(2.2, 2.8), s.u(3.0, 3.6), ground)
    dog_speed = s.u(3.0, 3.8) / s.span
    dog_path = Turn((s.u(-2.6, -2.2), 0.0, s.u(3.6, 4.2)), _HALF_PI + s.u(-0.2, 0.1), dog_speed)
    s.dog("dog", dog_path, ground, dog_speed)
    s.ball("ball", (s.u(-1.5, -0.5), 0.0, s.u(4.8, 5.4)), _HALF_PI + s.u(-0.3, 0.3), s.u(1.0, 1.5) / s.span, ground,
           s.u(0.4, 0.6))
    camera = following(s, dog_path, ground - 0.5)
    return s.scene("playroom", camera, frames, height, width, seed)


def build_office(frames: int = 48, height: int = 256, width: int = 448, seed: int = 0) -> Scene:
    s = _Set(seed, frames)
    room_h = s.u(2.6, 3.0)
    ground = _room(s, 3.5, 8.0, room_h, -1.5, s.choice("tiles", "wood"), "plaster")
    _lights(s, ground, room_h, [(-1.5, 2.5), (1.5, 2.5), (-1.5, 6.0), (1.5, 6.0)], window_z=8.0)
    for k, (x, z) in enumerate([(-2.0, 3.5), (2.0, 3.5), (-2.0, 6.2), (2.0, 6.2)]):
        s.table(f"desk{k}", x + s.u(-0.2, 0.2), z + s.u(-0.2, 0.2), ground)
        s.chair(f"chair{k}", x + s.u(-0.3, 0.3), z - 0.8, ground, s.u(-0.5, 0.5))
    s.shelf("shelf", s.u(-0.5, 0.5), 7.8, ground, math.pi)
    speed = s.u(1.6, 2.0) / s.span
    s.person("person", Turn((s.u(-0.6, 0.0), 0.0, s.u(5.8, 6.4)), math.pi + s.u(-0.3, 0.3), speed,
                            turn_time=s.u(0.3, 0.5) * s.span, turn_rate=s.u(-1.8, -1.2) / s.span), ground, speed)
    camera = handheld(s, (s.u(-0.8, -0.4), 0.0, 0.0), (s.u(0.8, 1.2), 0.0, s.u(0.2, 0.4)))
    s.carried("phone", camera, (s.u(-0.2, -0.14), s.u(0.06, 0.1), s.u(0.4, 0.5)), "phone")
    return s.scene("office", camera, frames, height, width, seed)


def _outdoor(s: _Set, pavement: str = "concrete") -> float:
    ground = s.u(1.5, 1.7)
    s.sky(ground)
    s.floor("ground", ground + 0.01, 120.0, 120.0, 60.0, s.material("grass", 2.0))
    return ground


def build_street(frames: int = 48, height: int = 256, width: int = 448, seed: int = 0) -> Scene:
    s = _Set(seed, frames)
    ground = _outdoor(s)
    road_x = s.u(2.0, 3.0)
    crossing = s.u(11.0, 12.5)  # a T-junction in a dense town: the street ends at a facade some 20 m away
    s.floor("road", ground, 3.5, 25.0, 25.0, s.material("road", 7.0), centre_x=road_x)
    s.floor("cross_road", ground - 0.001, 20.0, 3.5, crossing, s.material("asphalt", 3.0), centre_x=road_x + 20.0)
    s.floor("pavement", ground - 0.002, 1.2, 25.0, 25.0, s.material("concrete", 1.5), centre_x=road_x - 4.7)
    for k in range(3):  # a street of facades on the pavement's side, and across the road on both sides of a crossing
        s.building(f"building{k}", road_x - 9.0, 4.0 + 8.0 * k, ground, (3.0, s.u(4.0, 9.0), 4.0))
    for k, z in enumerate((crossing - 15.5, crossing - 7.5, crossing + 7.5)):
        s.building(f"building_across{k}", road_x + 8.0, z, ground, (3.0, s.u(4.0, 9.0), 4.0))
    s.building("building_end", road_x, s.u(20.5, 22.5), ground, (14.0, s.u(5.0, 9.0), 3.0))
    for k in range(2):
        s.tree(f"tree{k}", road_x - 5.5, 5.0 + 7.0 * k + s.u(-1.0, 1.0), ground)
    car_speed = s.u(3.5, 4.5) / s.span
    s.car("car", Turn((road_x + 1.7, 0.0, s.u(13.0, 15.0)), math.pi, car_speed, turn_time=s.u(0.15, 0.3) * s.span,
                      turn_rate=-s.u(0.6, 0.9) / s.span), ground, car_speed)
    speed = s.u(2.0, 2.6) / s.span
    s.person("person", Turn((road_x - 4.6, 0.0, s.u(4.0, 5.0)), s.u(-0.1, 0.1), speed), ground, speed)
    camera = handheld(s, (road_x - 4.2, 0.0, 0.0), (0.0, 0.0, s.u(1.6, 2.2)), yaw=s.u(0.05, 0.2))
    return s.scene("street", camera, frames, height, width, seed)


def build_park(frames: int = 48, height: int = 256, width: int = 448, seed: int = 0) -> Scene:
    s = _Set(seed, frames)
    ground = _outdoor(s)
    s.floor("path", ground, 1.2, 15.0, 15.0, s.material("concrete", 1.5), centre_x=s.u(-3.0, -2.0))
    for k in range(6):
        side = 1.0 if k % 2 else -1.0
        s.tree(f"tree{k}", side * s.u(3.5, 9.0), s.u(8.0, 15.0), ground)
    for k in range(2):
        s.box(f"bench{k}", (s.u(-4.0, 4.0), ground - 0.45, s.u(6.0, 9.0)), (0.8, 0.05, 0.25), s.material("wood", 0.8),
              s.u(-0.5, 0.5))
    hedge = s.u(16.0, 18.0)  # a hedge and a pavilion close the park off
    s.box("hedge", (0.0, ground - 0.9, hedge), (14.0, 0.9, 0.6), s.material("leaves", 1.0))
    s.building("pavilion", s.u(-4.0, 4.0), hedge + 5.0, ground, (6.0, 3.0, 3.0))
    dog_speed = s.u(4.0, 5.0) / s.span
    dog_path = Turn((s.u(-2.8, -2.2), 0.0, s.u(4.5, 5.5)), _HALF_PI + s.u(-0.15, 0.15), dog_speed,
                    turn_time=s.u(0.5, 0.7) * s.span, turn_rate=s.u(-0.6, 0.6) / s.span)
    s.dog("dog", dog_path, ground, dog_speed)
    s.ball("ball", (s.u(-1.5, -0.5), 0.0, s.u(6.0, 7.0)), _HALF_PI + s.u(-0.3, 0.3), s.u(1.5, 2.0) / s.span, ground,
           s.u(0.0, 0.2))
    camera = following(s, dog_path, ground - 0.8)
    return s.scene("park", camera, frames, height, width, seed)


def build_parking(frames: int = 48, height: int = 256, width: int = 448, seed: int = 0) -> Scene:
    s = _Set(seed, frames)
    ground = _outdoor(s)
    s.floor("lot", ground, 15.0, 10.0, 8.0, s.material("asphalt", 3.0))
    for k in range(5):  # parked cars and a building behind them
        s.box(f"parked{k}", (-8.0 + 3.2 * k + s.u(-0.2, 0.2), ground - 0.7, s.u(12.5, 13.0)), (0.9, 0.7, 2.1),
              s.material("paint", 1.0, tint=tuple(s.rng.uniform(0.05, 0.8, 3))), s.u(-0.05, 0.05))
    s.building("building", s.u(-3.0, 3.0), 18.0, ground, (14.0, s.u(5.0, 8.0), 2.5))
    s.tree("tree0", -9.0, 11.0, ground)
    s.tree("tree1", 9.0, 12.0, ground)
    speed = s.u(6.0, 8.0) / s.span
    s.car("car", Turn((s.u(-5.0, -4.0), 0.0, s.u(6.5, 7.5)), _HALF_PI, speed, turn_time=s.u(0.3, 0.5) * s.span,
                      turn_rate=-s.u(0.8, 1.1) / s.span), ground, speed)
    distance = s.u(5.0, 7.0)  # from rest, speeding up along -x
    accelerating = Trajectory(position=(s.u(3.0, 5.0), 0.0, s.u(4.5, 5.0)), rotation=(0.0, -_HALF_PI, 0.0),
                              acceleration=(-2 * distance / s.span**2, 0.0, 0.0))
    s.car("car2", accelerating, ground, distance / s.span)
    camera = tripod(s, (s.u(-1.0, 1.0), s.u(-0.3, 0.0), 0.0), s.u(-0.1, 0.1), s.u(0.08, 0.14))
    return s.scene("parking", camera, frames, height, width, seed)


PHOTOREAL: dict[str, Callable[..., Scene]] = {
    "living": build_living, "kitchen": build_kitchen, "hallway": build_hallway, "playroom": build_playroom,
    "office": build_office, "street": build_street, "park": build_park, "parking": build_parking}
"""The physically rendered scenes, by name (indoor first)."""

INDOOR = ("living", "kitchen", "hallway", "playroom", "office")
OUTDOOR = ("street", "park", "parking")
