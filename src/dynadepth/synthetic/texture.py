"""Procedural solid textures: multi-scale colour value noise, evaluated in an object's own frame.

Solid (3D) textures need no UV maps and move rigidly with their object, so the rendered colour of
a surface point is the same in every frame (up to shading): exactly what optical flow and SfM
feature matching assume. Several octaves give detail at every distance; a thresholded octave adds
sharp-edged blotches, which give SIFT corners to lock on to.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

_TABLE_BITS = 16
_PRIMES = np.array([73856093, 19349663, 83492791], dtype=np.int64)


def _hash_table(seed: int) -> np.ndarray:
    return np.random.default_rng(seed).random(1 << _TABLE_BITS)


def value_noise(points: np.ndarray, table: np.ndarray) -> np.ndarray:
    """Smooth lattice value noise in [0, 1] at points (N, 3) (unit lattice spacing)."""
    cell = np.floor(points)
    frac = points - cell
    weight = frac * frac * (3.0 - 2.0 * frac)  # smoothstep: C1-continuous across cells
    cell = cell.astype(np.int64)
    mask = (1 << _TABLE_BITS) - 1
    hashed = [cell[:, axis] * _PRIMES[axis] for axis in range(3)]
    hashed_next = [h + _PRIMES[axis] for axis, h in enumerate(hashed)]
    result = np.zeros(len(points))
    for corner in range(8):
        bits = [(corner >> axis) & 1 for axis in range(3)]
        index = (hashed_next[0] if bits[0] else hashed[0]) ^ (hashed_next[1] if bits[1] else hashed[1])
        index ^= hashed_next[2] if bits[2] else hashed[2]
        w = np.ones(len(points))
        for axis in range(3):
            w *= weight[:, axis] if bits[axis] else 1.0 - weight[:, axis]
        result += w * table[index & mask]
    return result


@dataclass
class SolidTexture:
    """A colourful multi-octave solid texture.

    Attributes:
        seed: seeds the lattice values and the palette.
        frequency: lattice cells per metre of the coarsest octave.
        octaves: number of octaves (each doubles the frequency, halves the amplitude).
    """

    seed: int
    frequency: float = 1.0
    octaves: int = 6
    palette: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        rng = np.random.default_rng(self.seed)
        self.palette = rng.uniform(0.1, 0.95, size=(3, 3))
        self._tables = [_hash_table(self.seed * 7919 + k) for k in range(3)]

    def __call__(self, points: np.ndarray) -> np.ndarray:
        """Albedo (N, 3) in [0, 1] at object-frame points (N, 3) in metres."""
        points = np.asarray(points, np.float64) * self.frequency
        detail = np.zeros(len(points))
        amplitude, total = 1.0, 0.0
        for octave in range(self.octaves):
            detail += amplitude * value_noise(points * (2.0**octave) + 17.0 * octave, self._tables[0])
            total += amplitude
            amplitude *= 0.75
        detail /= total
        hue = value_noise(points * 0.5 + 3.1, self._tables[1])
        blotch = value_noise(points * 3.0 + 5.7, self._tables[2]) > 0.62
        colour = self.palette[0] * (1.0 - hue[:, None]) + self.palette[1] * hue[:, None]
        colour = np.where(blotch[:, None], self.palette[2], colour)
        return np.clip(colour * (1.0 + 2.2 * (detail[:, None] - 0.5)), 0.0, 1.0)
