"""The named synthetic scenes: ``cube`` (the paper's Sec. 5.1 experiment), ``room``, and the evaluation
suite's ``walker`` (a large foreground), ``traffic`` (small fast objects, weak camera motion), ``orbit``
(strong camera motion, slow objects) and ``follow`` (objects moving along the camera's direction);
and two casual-footage cases with a broadcaster's logo burnt into a corner: ``pan`` (a telephoto camera
that only turns, following an animal across a field) and ``nearpan`` (the same with a translation of
about 1% of the scene's depth over the clip).

Each builder takes the clip length, image size and a seed. The seed jitters textures, positions,
speeds and camera wobble within ranges that keep the scene's character (what moves, and how); the
motions are defined over the whole clip, so a longer clip has the same motion in smaller steps.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from dynadepth.io.errors import UsageError
from dynadepth.synthetic.scene import Primitive, Scene, Trajectory
from dynadepth.synthetic.texture import SolidTexture

INF = math.inf
_HALF_PI = math.pi / 2


def intrinsics(height: int, width: int, horizontal_fov_deg: float = 62.0) -> np.ndarray:
    """Pinhole K with square pixels and the principal point at the image centre (pixel-centre coords)."""
    focal = 0.5 * width / math.tan(math.radians(horizontal_fov_deg) / 2)
    return np.array([[focal, 0.0, (width - 1) / 2], [0.0, focal, (height - 1) / 2], [0.0, 0.0, 1.0]])


class _Builder:
    """Shared helpers: a seeded rng for jitter and texture seeds, and static-plane constructors."""

    def __init__(self, seed: int, frames: int) -> None:
        self.rng = np.random.default_rng(seed)
        self.span = max(frames - 1, 1)  # frames over which the clip's motion is defined
        self.objects: list[Primitive] = []

    def jitter(self, low: float, high: float) -> float:
        return float(self.rng.uniform(low, high))

    def texture(self, frequency: float) -> SolidTexture:
        return SolidTexture(seed=int(self.rng.integers(1 << 30)), frequency=frequency)

    def add(self, name: str, kind: str, size: tuple[float, ...], trajectory: Trajectory,
            frequency: float) -> None:
        self.objects.append(Primitive(name, kind, size, trajectory, self.texture(frequency)))  # type: ignore[arg-type]

    def wall(self, name: str, axis: str, offset: float, frequency: float = 0.9) -> None:
        """An unbounded static plane x = offset, y = offset or z = offset."""
        rotation = {"x": (0.0, _HALF_PI, 0.0), "y": (_HALF_PI, 0.0, 0.0), "z": (0.0, 0.0, 0.0)}[axis]
        position = {"x": (offset, 0.0, 0.0), "y": (0.0, offset, 0.0), "z": (0.0, 0.0, offset)}[axis]
        self.add(name, "plane", (INF, INF), Trajectory(position=position, rotation=rotation), frequency)

    def per_frame(self, displacement: tuple[float, float, float]) -> tuple[float, float, float]:
        """A displacement over the whole clip as a per-frame velocity."""
        return tuple(d / self.span for d in displacement)  # type: ignore[return-value]


def build_cube(frames: int = 48, height: int = 128, width: int = 224, seed: int = 0) -> Scene:
    """A textured cube moving on a straight line toward the camera at constant velocity, while the
    camera moves side to side on a sine curve (hand-held wobble), in front of a textured background."""
    b = _Builder(seed, frames)
    b.wall("background", "z", 9.0 + b.jitter(-0.5, 0.5), frequency=0.8)
    b.wall("floor", "y", 1.6, frequency=0.9)
    start = (b.jitter(-0.4, 0.4), b.jitter(0.0, 0.3), 6.5 + b.jitter(-0.3, 0.3))
    travel = 3.5 + b.jitter(-0.3, 0.3)
    b.add("cube", "box", (0.5, 0.5, 0.5),
          Trajectory(position=start, velocity=b.per_frame((0.0, 0.0, -travel)),
                     rotation=(0.0, b.jitter(0.3, 0.6), 0.0)), frequency=2.5)
    camera = Trajectory(wobble=(0.3 + b.jitter(-0.05, 0.05), 0.02, 0.0),
                        wobble_period=b.span / (1.5 + b.jitter(-0.2, 0.2)), wobble_phase=b.jitter(0, 2 * math.pi),
                        rot_wobble=(0.006, 0.012, 0.0), rot_wobble_period=b.span / 2.3)
    return Scene("cube", height, width, frames, intrinsics(height, width), camera, b.objects, seed=seed)


def build_room(frames: int = 48, height: int = 128, width: int = 224, seed: int = 0) -> Scene:
    """A textured room; the camera dollies forward with hand-held wobble; four objects move:

    - ``approaching_box`` moves toward the camera (and spins slowly);
    - ``crossing_sphere`` crosses the view left to right on an accelerating, bouncing path;
    - ``aligned_box`` moves with the camera (same dolly and wobble) for the first ~55% of the clip,
      where its optical flow is near zero and analytic scene flow is ill-posed, then veers away;
    - ``receding_box`` moves away from the camera, faster, tumbling.
    """
    b = _Builder(seed, frames)
    b.wall("floor", "y", 1.4, frequency=1.1)
    b.wall("ceiling", "y", -1.7, frequency=0.8)
    b.wall("left_wall", "x", -2.6, frequency=0.9)
    b.wall("right_wall", "x", 2.6, frequency=0.9)
    b.wall("back_wall", "z", 10.0, frequency=0.7)
    b.wall("front_wall", "z", -3.0, frequency=0.7)

    dolly = b.per_frame((0.0, 0.0, 1.6 + b.jitter(-0.2, 0.2)))
    wobble = (0.07 + b.jitter(-0.01, 0.01), 0.035, 0.0)
    wobble_period = b.span / (2.0 + b.jitter(-0.3, 0.3))
    wobble_phase = b.jitter(0.0, 2 * math.pi)
    camera = Trajectory(velocity=dolly, wobble=wobble, wobble_period=wobble_period, wobble_phase=wobble_phase,
                        rot_wobble=(0.012, 0.018, 0.004), rot_wobble_period=b.span / 1.7,
                        rot_wobble_phase=b.jitter(0.0, 2 * math.pi))

    b.add("approaching_box", "box", (0.35, 0.35, 0.35),
          Trajectory(position=(-0.9 + b.jitter(-0.2, 0.2), 0.55, 7.6 + b.jitter(-0.3, 0.3)),
                     velocity=b.per_frame((0.25, 0.0, -(3.0 + b.jitter(-0.3, 0.3)))),
                     angular_velocity=b.per_frame((0.0, 0.8, 0.0)), rotation=(0.0, 0.4, 0.0)), frequency=2.8)
    sweep = 3.6 + b.jitter(-0.3, 0.3)
    b.add("crossing_sphere", "sphere", (0.42,),
          Trajectory(position=(-sweep / 2 + 0.3, 0.05, 5.2 + b.jitter(-0.3, 0.3)),
                     velocity=b.per_frame((0.4 * sweep, 0.0, 0.0)),
                     acceleration=tuple(1.2 * sweep / b.span**2 * np.array([1.0, 0.0, 0.0])),
                     wobble=(0.0, 0.25, 0.0), wobble_period=b.span / 1.5,
                     angular_velocity=b.per_frame((0.0, 0.0, -3.0))), frequency=3.0)
    kink = 0.55 * b.span
    b.add("aligned_box", "box", (0.3, 0.22, 0.3),
          Trajectory(position=(0.75 + b.jitter(-0.1, 0.1), 0.62, 2.9 + b.jitter(-0.2, 0.2)),
                     velocity=dolly, wobble=wobble, wobble_period=wobble_period, wobble_phase=wobble_phase,
                     kink_time=kink, kink_velocity=b.per_frame((1.6, -0.3, 2.0)), rotation=(0.0, -0.3, 0.0)),
          frequency=3.2)
    b.add("receding_box", "box", (0.25, 0.3, 0.2),
          Trajectory(position=(1.3 + b.jitter(-0.15, 0.15), -0.5, 4.2 + b.jitter(-0.2, 0.2)),
                     velocity=b.per_frame((-0.3, 0.0, 4.5 + b.jitter(-0.4, 0.4))),
                     angular_velocity=b.per_frame((1.5, 0.0, 1.0))), frequency=3.0)
    return Scene("room", height, width, frames, intrinsics(height, width), camera, b.objects, seed=seed)


def build_walker(frames: int = 48, height: int = 128, width: int = 224, seed: int = 0) -> Scene:
    """A large foreground: a person-sized box walks across close to the camera (a fifth of the frame and
    more) while the camera strafes the other way; a small ball rolls slowly on the floor behind."""
    b = _Builder(seed, frames)
    b.wall("floor", "y", 1.5, frequency=1.0)
    b.wall("ceiling", "y", -2.4, frequency=0.7)
    b.wall("back_wall", "z", 8.0 + b.jitter(-0.5, 0.5), frequency=0.8)
    b.wall("left_wall", "x", -4.0, frequency=0.9)
    b.wall("right_wall", "x", 4.0, frequency=0.9)
    camera = Trajectory(position=(-0.4, 0.0, 0.0), velocity=b.per_frame((0.9 + b.jitter(-0.1, 0.1), 0.0, 0.3)),
                        wobble=(0.02, 0.03, 0.0), wobble_period=b.span / 2.5, wobble_phase=b.jitter(0, 2 * math.pi),
                        rot_wobble=(0.01, 0.015, 0.003), rot_wobble_period=b.span / 1.8)
    depth = 2.8 + b.jitter(-0.2, 0.2)
    b.add("walker", "box", (0.32, 0.85, 0.18),
          Trajectory(position=(1.2 + b.jitter(-0.1, 0.1), 0.65, depth),
                     velocity=b.per_frame((-(2.2 + b.jitter(-0.2, 0.2)), 0.0, 0.2)),
                     wobble=(0.0, 0.03, 0.0), wobble_period=b.span / 5.0, rotation=(0.0, 0.2, 0.0),
                     angular_velocity=b.per_frame((0.0, -0.4, 0.0))), frequency=2.6)
    b.add("ball", "sphere", (0.3,),
          Trajectory(position=(-1.2 + b.jitter(-0.2, 0.2), 1.2, 5.8), velocity=b.per_frame((0.7, 0.0, 0.0)),
                     angular_velocity=b.per_frame((0.0, 0.0, -2.3))), frequency=3.0)
    return Scene("walker", height, width, frames, intrinsics(height, width), camera, b.objects, seed=seed)


def build_traffic(frames: int = 48, height: int = 128, width: int = 224, seed: int = 0) -> Scene:
    """Small, fast objects and weak camera motion: boxes and a ball cross a street quickly in both
    directions at several depths while the camera creeps forward with a slight hand-held shake."""
    b = _Builder(seed, frames)
    b.wall("road", "y", 1.4, frequency=1.2)
    b.wall("far_buildings", "z", 14.0 + b.jitter(-1.0, 1.0), frequency=0.6)
    b.wall("left_buildings", "x", -5.5, frequency=0.8)
    b.wall("right_buildings", "x", 5.5, frequency=0.8)
    b.wall("sky", "y", -4.0, frequency=0.5)
    camera = Trajectory(velocity=b.per_frame((0.1, 0.0, 0.4 + b.jitter(-0.1, 0.1))), wobble=(0.04, 0.025, 0.0),
                        wobble_period=b.span / 3.0, wobble_phase=b.jitter(0, 2 * math.pi),
                        rot_wobble=(0.008, 0.01, 0.004), rot_wobble_period=b.span / 2.6)
    lanes = [(6.0, 1.0), (8.0, -1.0), (10.0, 1.0)]
    for k, (z, direction) in enumerate(lanes):
        travel = (5.5 + b.jitter(-0.5, 0.5)) * direction
        b.add(f"car_{k + 1}", "box", (0.4, 0.25, 0.25),
              Trajectory(position=(-travel / 2 + b.jitter(-0.3, 0.3), 1.15, z + b.jitter(-0.3, 0.3)),
                         velocity=b.per_frame((travel, 0.0, 0.0)), rotation=(0.0, 0.0, 0.0)), frequency=3.2)
    hop = 4.5 + b.jitter(-0.4, 0.4)
    b.add("ball", "sphere", (0.25,),
          Trajectory(position=(hop / 2, 0.6, 4.8 + b.jitter(-0.2, 0.2)), velocity=b.per_frame((-hop, 0.0, 0.0)),
                     wobble=(0.0, 0.45, 0.0), wobble_period=b.span / 2.0,
                     angular_velocity=b.per_frame((0.0, 0.0, 4.0))), frequency=3.4)
    return Scene("traffic", height, width, frames, intrinsics(height, width), camera, b.objects, seed=seed)


def build_orbit(frames: int = 48, height: int = 128, width: int = 224, seed: int = 0) -> Scene:
    """Strong camera motion, slow objects: the camera sweeps 2.5 m sideways on an arc, turning to keep
    the middle of the scene in view, while a box drifts and a sphere rolls slowly."""
    b = _Builder(seed, frames)
    b.wall("floor", "y", 1.3, frequency=1.0)
    b.wall("back_wall", "z", 9.0 + b.jitter(-0.5, 0.5), frequency=0.8)
    b.wall("left_wall", "x", -5.0, frequency=0.9)
    b.wall("right_wall", "x", 5.0, frequency=0.9)
    b.wall("ceiling", "y", -2.6, frequency=0.7)
    b.add("pillar", "box", (0.3, 1.3, 0.3), Trajectory(position=(0.9, 0.0, 5.5)), frequency=2.0)
    sweep = 2.5 + b.jitter(-0.2, 0.2)
    turn = 2 * math.atan(sweep / 2 / 6.0)
    camera = Trajectory(position=(-sweep / 2, -0.1, 0.3), velocity=b.per_frame((sweep, 0.0, 0.6)),
                        rotation=(0.0, turn / 2, 0.0), angular_velocity=b.per_frame((0.0, -turn, 0.0)),
                        wobble=(0.0, 0.03, 0.0), wobble_period=b.span / 2.2, wobble_phase=b.jitter(0, 2 * math.pi),
                        rot_wobble=(0.01, 0.0, 0.004), rot_wobble_period=b.span / 1.7)
    b.add("drifting_box", "box", (0.4, 0.4, 0.4),
          Trajectory(position=(-0.8 + b.jitter(-0.2, 0.2), 0.9, 4.5), velocity=b.per_frame((0.5, 0.0, -0.4)),
                     rotation=(0.0, 0.5, 0.0), angular_velocity=b.per_frame((0.0, 0.6, 0.0))), frequency=2.8)
    b.add("rolling_sphere", "sphere", (0.35,),
          Trajectory(position=(0.2 + b.jitter(-0.2, 0.2), 0.95, 7.0), velocity=b.per_frame((-0.6, 0.0, 0.0)),
                     angular_velocity=b.per_frame((0.0, 0.0, 1.7))), frequency=3.0)
    return Scene("orbit", height, width, frames, intrinsics(height, width), camera, b.objects, seed=seed)


def build_follow(frames: int = 48, height: int = 128, width: int = 224, seed: int = 0) -> Scene:
    """Objects moving along the camera's direction: the camera drives forward down a corridor behind a
    box moving the same way a little slower (almost no optical flow), a box comes head-on, and another
    pulls away ahead."""
    b = _Builder(seed, frames)
    b.wall("floor", "y", 1.3, frequency=1.1)
    b.wall("ceiling", "y", -1.9, frequency=0.8)
    b.wall("left_wall", "x", -2.4, frequency=0.9)
    b.wall("right_wall", "x", 2.4, frequency=0.9)
    b.wall("end_wall", "z", 16.0, frequency=0.6)
    drive = 2.4 + b.jitter(-0.2, 0.2)
    camera = Trajectory(velocity=b.per_frame((0.0, 0.0, drive)), wobble=(0.06, 0.03, 0.0),
                        wobble_period=b.span / 2.4, wobble_phase=b.jitter(0, 2 * math.pi),
                        rot_wobble=(0.01, 0.016, 0.004), rot_wobble_period=b.span / 1.9)
    b.add("lead_box", "box", (0.35, 0.3, 0.35),
          Trajectory(position=(0.5 + b.jitter(-0.1, 0.1), 0.9, 3.6 + b.jitter(-0.2, 0.2)),
                     velocity=b.per_frame((0.0, 0.0, 0.85 * drive))), frequency=3.0)
    b.add("oncoming_box", "box", (0.3, 0.3, 0.3),
          Trajectory(position=(-1.2, 0.8, 11.0 + b.jitter(-0.5, 0.5)),
                     velocity=b.per_frame((0.0, 0.0, -(4.0 + b.jitter(-0.3, 0.3)))),
                     angular_velocity=b.per_frame((0.0, 0.7, 0.0))), frequency=3.0)
    b.add("pulling_away", "sphere", (0.3,),
          Trajectory(position=(1.2, 0.2, 4.5 + b.jitter(-0.3, 0.3)),
                     velocity=b.per_frame((-0.2, 0.0, 2.0 * drive)), angular_velocity=b.per_frame((2.0, 0.0, 0.0))),
          frequency=3.2)
    return Scene("follow", height, width, frames, intrinsics(height, width), camera, b.objects, seed=seed)


PAN_FOV_DEG = 30.0
"""Horizontal field of view of the pan scenes: a long focal length, as a zoomed-in follow shot has."""


def _field(b: _Builder, frames: int, height: int, width: int, seed: int, name: str,
           translation: tuple[float, float, float]) -> Scene:
    """A field with posts and bushes at 9-40 m; an animal trots across at ~14 m and the camera turns to
    follow it (a 24-30 degree pan with a little tilt); a bird flies the other way; ``translation``
    (metres over the clip) moves the camera centre too."""
    b.wall("ground", "y", 1.6, frequency=0.35)
    b.wall("hills", "z", 42.0 + b.jitter(-2.0, 2.0), frequency=0.12)
    pan = math.radians(24.0 + b.jitter(0.0, 6.0))
    for k, x_frac in enumerate(np.linspace(-1.1, 1.1, 7)):
        z = float(b.rng.uniform(9.0, 32.0))
        x = float(x_frac * z * math.tan(pan / 2 + math.radians(PAN_FOV_DEG / 2)) + b.jitter(-0.6, 0.6))
        tall = k % 2 == 0
        size = (0.18, 1.2, 0.18) if tall else (0.9, 0.45, 0.6)
        b.add(f"{'post' if tall else 'bush'}_{k + 1}", "box", size,
              Trajectory(position=(x, 1.6 - size[1], z), rotation=(0.0, b.jitter(-0.5, 0.5), 0.0)),
              frequency=1.2 if tall else 0.9)
    depth = 14.0 + b.jitter(-1.0, 1.0)
    travel = 2 * depth * math.tan(pan / 2) * (1.0 + b.jitter(-0.1, 0.1))
    b.add("animal", "box", (0.75, 0.42, 0.3),
          Trajectory(position=(-travel / 2, 1.6 - 0.42, depth), velocity=b.per_frame((travel, 0.0, 0.0)),
                     wobble=(0.0, 0.06, 0.0), wobble_period=b.span / 6.0), frequency=2.2)
    b.add("bird", "sphere", (0.3,),
          Trajectory(position=(travel / 2 + 1.0, -1.2 + b.jitter(-0.3, 0.3), 20.0 + b.jitter(-2.0, 2.0)),
                     velocity=b.per_frame((-1.3 * travel, 0.0, 0.0)), wobble=(0.0, 0.3, 0.0),
                     wobble_period=b.span / 3.0), frequency=2.0)
    camera = Trajectory(position=(0.0, 0.0, 0.0), velocity=b.per_frame(translation),
                        rotation=(0.02, -pan / 2, 0.0), angular_velocity=b.per_frame((0.0, pan, 0.0)),
                        rot_wobble=(0.006, 0.004, 0.002), rot_wobble_period=b.span / 1.6,
                        rot_wobble_phase=b.jitter(0.0, 2 * math.pi))
    return Scene(name, height, width, frames, intrinsics(height, width, PAN_FOV_DEG), camera, b.objects, seed=seed,
                 logo=True)


def build_pan(frames: int = 48, height: int = 128, width: int = 224, seed: int = 0) -> Scene:
    """A telephoto pan: the camera turns about its optical centre (no translation at all) to follow an
    animal across a field; a broadcaster's logo is burnt into the top-right corner."""
    return _field(_Builder(seed, frames), frames, height, width, seed, "pan", (0.0, 0.0, 0.0))


def build_nearpan(frames: int = 48, height: int = 128, width: int = 224, seed: int = 0) -> Scene:
    """The pan with a hand-held drift: the camera centre moves 0.2 m sideways and 0.05 m forward over
    the clip (about 1% of the scene's median depth), with the logo."""
    return _field(_Builder(seed, frames), frames, height, width, seed, "nearpan", (0.4, 0.0, 0.1))


SCENES: dict[str, Callable[..., Scene]] = {"cube": build_cube, "room": build_room, "walker": build_walker,
                                           "traffic": build_traffic, "orbit": build_orbit, "follow": build_follow,
                                           "pan": build_pan, "nearpan": build_nearpan}



def make_scene(name: str, frames: int = 48, height: int = 128, width: int = 224, seed: int = 0) -> Scene:
    """Build a named scene. Raises ValueError naming the known scenes for an unknown name."""
    if name not in SCENES:
        raise UsageError(f"unknown scene {name!r}; known scenes: {', '.join(sorted(SCENES))}")
    if frames < 2:
        raise UsageError(f"a scene needs at least 2 frames, got {frames}")
    if height < 8 or width < 8:
        raise UsageError(f"image size {height}x{width} is too small (at least 8x8)")
    return SCENES[name](frames=frames, height=height, width=width, seed=seed)
