"""Procedural materials for the physically rendered scenes: tileable albedo, roughness and height maps.

A :class:`Material` names a kind (wood, tiles, plaster, brick, grass, asphalt, road, concrete, fabric,
paint, skin, fur, rubber, leaves, light, sky) and a seed; :func:`material_maps` draws its maps from the
seed alone. The maps are periodic in both directions (band-limited noise built in the Fourier domain, and
patterns of whole planks, tiles and bricks per tile), so a surface can repeat them at ``tile`` metres
without seams. Albedo is linear RGB in [0, 1]; height is in [0, 1] for a bump map.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from dynadepth.io.errors import UsageError

KINDS = ("wood", "tiles", "plaster", "brick", "grass", "asphalt", "road", "concrete", "fabric", "paint", "skin",
         "fur", "rubber", "leaves", "light", "sky")


@dataclass(frozen=True)
class Material:
    """What a surface is made of.

    Attributes:
        kind: one of :data:`KINDS`; ``light`` and ``sky`` emit light (``emission`` times their colour).
        seed: draws the pattern and its colour variation.
        tile: metres one repeat of the maps spans on the surface.
        tint: linear RGB the kind's palette is pulled toward (None: the kind's own colours).
        emission: radiance of an emitting kind.
    """

    kind: str
    seed: int = 0
    tile: float = 1.0
    tint: tuple[float, float, float] | None = None
    emission: float = 0.0

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise UsageError(f"unknown material kind {self.kind!r}; known: {', '.join(KINDS)}")

    @property
    def emits(self) -> bool:
        return self.kind in ("light", "sky")

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class MaterialMaps:
    albedo: np.ndarray  # (R, R, 3) float32 linear RGB
    roughness: np.ndarray  # (R, R) float32 in [0, 1]
    height: np.ndarray  # (R, R) float32 in [0, 1]
    bump: float  # bump-map scale the renderer applies to height


def periodic_noise(rng: np.random.Generator, size: int, cycles: float, octaves: int = 1,
                   gain: float = 0.5) -> np.ndarray:
    """(size, size) tileable noise of zero mean and unit spread: white noise low-passed in the Fourier
    domain at ``cycles`` per tile, octaves doubling it with ``gain`` times the amplitude."""
    freq = np.fft.fftfreq(size) * size
    radius = np.hypot(freq[:, None], freq[None, :])
    total = np.zeros((size, size))
    amplitude = 1.0
    for octave in range(octaves):
        spectrum = np.fft.fft2(rng.standard_normal((size, size)))
        band = np.exp(-0.5 * (radius / (cycles * 2.0**octave)) ** 2)
        layer = np.real(np.fft.ifft2(spectrum * band))
        total += amplitude * layer / max(float(layer.std()), 1e-12)
        amplitude *= gain
    return (total - total.mean()) / max(float(total.std()), 1e-12)


def _mix(a, b, t):
    return np.asarray(a) * (1.0 - t[..., None]) + np.asarray(b) * t[..., None]


def _tinted(colour: np.ndarray, tint, amount: float = 0.7) -> np.ndarray:
    if tint is None:
        return colour
    luminance = colour.mean(axis=-1, keepdims=True) / max(float(colour.mean()), 1e-6)
    return colour * (1.0 - amount) + amount * np.asarray(tint) * luminance


def _jitter_colour(rng, base, spread):
    return np.clip(np.asarray(base) * (1.0 + rng.uniform(-spread, spread, 3)), 0.0, 1.0)


def material_maps(material: Material, size: int = 256) -> MaterialMaps:
    """The maps of ``material`` at ``size`` x ``size`` texels (drawn from its seed alone)."""
    rng = np.random.default_rng(material.seed * 7907 + KINDS.index(material.kind))
    u, v = np.meshgrid((np.arange(size) + 0.5) / size, (np.arange(size) + 0.5) / size, indexing="xy")
    fine = periodic_noise(rng, size, size / 24, octaves=3)
    broad = periodic_noise(rng, size, 3.0, octaves=2)
    kind = material.kind
    rough = np.full((size, size), 0.7)
    height = 0.5 + 0.1 * fine
    bump = 0.3
    if kind == "wood":
        planks = int(rng.integers(4, 7))
        row = np.floor(v * planks).astype(int)
        offsets = rng.uniform(0, 1, planks)
        along = (u + offsets[row]) % 1.0
        plank_colour = np.stack([_jitter_colour(rng, (0.42, 0.24, 0.11), 0.25) for _ in range(planks)])
        warp = periodic_noise(rng, size, 4.0)
        grain = 0.5 + 0.5 * np.sin(2 * np.pi * (v * planks * 6.0 + 0.6 * warp + 3.0 * offsets[row]))
        albedo = plank_colour[row] * (0.75 + 0.35 * grain[..., None]) * (1.0 + 0.08 * fine[..., None])
        seam = (np.minimum(v * planks % 1.0, 1.0 - v * planks % 1.0) < 0.025) | (np.minimum(along, 1 - along) < 0.006)
        albedo = np.where(seam[..., None], albedo * 0.35, albedo)
        rough = 0.45 + 0.15 * grain
        height = np.where(seam, 0.1, 0.55 + 0.05 * grain)
        bump = 0.6
    elif kind == "tiles":
        count = int(rng.integers(3, 6))
        cell_u, cell_v = np.floor(u * count).astype(int), np.floor(v * count).astype(int)
        base = _jitter_colour(rng, rng.choice([(0.75, 0.72, 0.66), (0.55, 0.6, 0.62), (0.6, 0.45, 0.35)]), 0.15)
        per_tile = 1.0 + rng.uniform(-0.12, 0.12, (count, count))
        albedo = base * per_tile[cell_v, cell_u][..., None] * (1.0 + 0.05 * fine[..., None])
        fu, fv = (u * count) % 1.0, (v * count) % 1.0
        grout = (np.minimum(fu, 1 - fu) < 0.035) | (np.minimum(fv, 1 - fv) < 0.035)
        albedo = np.where(grout[..., None], np.array([0.3, 0.29, 0.27]), albedo)
        rough = np.where(grout, 0.9, 0.2)
        height = np.where(grout, 0.0, 0.6)
        bump = 0.8
    elif kind == "brick":
        rows = int(rng.integers(6, 10))
        r = np.floor(v * rows).astype(int)
        cols = max(2, rows // 3)
        shifted = (u * cols + 0.5 * (r % 2)) % cols
        c = np.floor(shifted).astype(int)
        brick = np.stack([_jitter_colour(rng, (0.5, 0.2, 0.12), 0.3) for _ in range(rows * cols)])
        brick = brick.reshape(rows, cols, 3)
        albedo = brick[r, c] * (1.0 + 0.12 * fine[..., None] + 0.06 * broad[..., None])
        fu, fv = shifted % 1.0, (v * rows) % 1.0
        mortar = (np.minimum(fu, 1 - fu) < 0.03 * rows / cols) | (np.minimum(fv, 1 - fv) < 0.06)
        albedo = np.where(mortar[..., None], np.array([0.55, 0.53, 0.5]), albedo)
        rough = np.where(mortar, 0.95, 0.8)
        height = np.where(mortar, 0.0, 0.6 + 0.05 * fine)
        bump = 1.0
    elif kind == "grass":
        blades = periodic_noise(rng, size, size / 6, octaves=2)
        albedo = _mix((0.08, 0.2, 0.04), (0.25, 0.4, 0.08), np.clip(0.5 + 0.25 * broad + 0.2 * blades, 0, 1))
        albedo = albedo * (1.0 + 0.15 * fine[..., None])
        rough = np.full((size, size), 0.9)
        height = 0.5 + 0.2 * blades
        bump = 1.0
    elif kind in ("asphalt", "road", "concrete"):
        base = (0.09, 0.09, 0.095) if kind != "concrete" else (0.42, 0.41, 0.39)
        speckle = (periodic_noise(rng, size, size / 3) > 1.8).astype(float)
        albedo = np.asarray(base) * (1.0 + 0.15 * broad[..., None] + 0.1 * fine[..., None]) + 0.12 * speckle[..., None]
        rough = np.full((size, size), 0.85)
        height = 0.5 + 0.15 * fine
        if kind == "road":  # u across the road: edge lines and a dashed centre line
            paint = (np.abs(u - 0.5) < 0.012) & ((v * 4.0) % 1.0 < 0.5)
            paint |= (np.abs(u - 0.04) < 0.01) | (np.abs(u - 0.96) < 0.01)
            albedo = np.where(paint[..., None], np.array([0.75, 0.72, 0.6]), albedo)
            rough = np.where(paint, 0.5, rough)
        bump = 0.5
    elif kind == "plaster":
        base = _jitter_colour(rng, rng.choice([(0.8, 0.77, 0.7), (0.7, 0.74, 0.72), (0.78, 0.7, 0.62)]), 0.08)
        albedo = base * (1.0 + 0.05 * broad[..., None] + 0.03 * fine[..., None])
        rough = np.full((size, size), 0.85)
        height = 0.5 + 0.15 * fine
        bump = 0.25
    elif kind == "leaves":
        clumps = periodic_noise(rng, size, 10.0, octaves=3)
        albedo = _mix((0.04, 0.12, 0.03), (0.2, 0.35, 0.08), np.clip(0.5 + 0.3 * clumps, 0, 1))
        rough = np.full((size, size), 0.8)
        height = 0.5 + 0.25 * clumps
        bump = 1.0
    elif kind in ("light", "sky"):
        albedo = np.ones((size, size, 3))
        if kind == "sky":  # v from the zenith (0) to below the horizon (1)
            albedo = _mix((0.25, 0.45, 0.95), (0.85, 0.9, 1.0), np.clip(v * 2.0, 0.0, 1.0) ** 0.7)
        rough, height, bump = np.ones((size, size)), np.full((size, size), 0.5), 0.0
    else:  # fabric, paint, skin, fur, rubber: a colour with the texture of the kind
        palette = {"fabric": (0.3, 0.35, 0.55), "paint": (0.6, 0.15, 0.12), "skin": (0.62, 0.42, 0.32),
                   "fur": (0.45, 0.32, 0.2), "rubber": (0.05, 0.05, 0.05)}
        base = _jitter_colour(rng, palette[kind], 0.2)
        weave = (np.sin(2 * np.pi * u * 64) * np.sin(2 * np.pi * v * 64)) if kind == "fabric" else 0.0
        streaks = periodic_noise(rng, size, 20.0) if kind == "fur" else 0.0
        albedo = base * (1.0 + 0.06 * fine[..., None] + 0.1 * np.asarray(weave)[..., None]
                         + 0.25 * np.asarray(streaks)[..., None] + 0.08 * broad[..., None])
        rough = np.full((size, size), {"fabric": 0.9, "paint": 0.3, "skin": 0.6, "fur": 0.95, "rubber": 0.7}[kind])
        height = 0.5 + 0.1 * fine + 0.1 * np.asarray(weave) + 0.2 * np.asarray(streaks)
        bump = 0.2
    albedo = np.clip(_tinted(np.asarray(albedo, np.float64), material.tint), 0.0, 1.0)
    return MaterialMaps(albedo.astype(np.float32), np.clip(rough, 0.02, 1.0).astype(np.float32),
                        np.clip(height, 0.0, 1.0).astype(np.float32), float(bump))
