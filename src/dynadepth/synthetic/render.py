"""Physically based rendering of a :class:`~dynadepth.synthetic.scene.Scene` with Mitsuba 3 (extra ``render``).

The renderer paints the scene's own primitives (the same planes, boxes, spheres, cylinders and sky dome
that the ray caster intersects for the ground truth) with the primitives' :class:`Material` maps, lights
them with area lights, a sun and the sky, and path-traces each frame; Intel Open Image Denoise (pyoidn)
removes the remaining noise with the albedo and normal passes as guides. The camera is the scene's
pinhole camera with our pixel-centre convention (pixel (u, v) is film position ((u + 0.5) / W,
(v + 0.5) / H)), so :meth:`MitsubaRenderer.surface_points` reads back the renderer's own intersection at
any pixel for the independent check of the ground truth.

Only the colour comes from Mitsuba's path tracer: the albedo and normal guides of the denoiser come from
the scene's own ray cast (Mitsuba's AOV integrator is 40x slower than its path tracer in the scalar variant).
"""

from __future__ import annotations

import logging
import math

import numpy as np

from dynadepth.extras import require
from dynadepth.io.errors import UsageError
from dynadepth.synthetic.materials import Material, material_maps
from dynadepth.synthetic.scene import Primitive, Scene

log = logging.getLogger(__name__)

VARIANT = "scalar_rgb"
"""Mitsuba's variant: scalar RGB, multi-threaded over image blocks. (Its JIT variants compile one kernel per
scene whose size grows with the number of materials: minutes a frame for these scenes on a CPU.)"""


BUMPY = frozenset({"brick", "grass", "leaves", "fur", "asphalt", "road", "concrete", "plaster"})
"""Material kinds rendered with their height map as a bump map (on a diffuse surface)."""


def _mitsuba():
    mi = require("mitsuba", "physically based rendering (dynadepth synth with a photoreal scene)")
    mi.set_variant(VARIANT)
    return mi


def _matrix(mi, pose: np.ndarray):
    return mi.ScalarTransform4f(np.asarray(pose, np.float64).tolist())


def _scale(*s: float) -> np.ndarray:
    return np.diag([*s, 1.0])


def _translate(x: float, y: float, z: float) -> np.ndarray:
    m = np.eye(4)
    m[:3, 3] = (x, y, z)
    return m


def _frame(normal_axis: int, sign: float) -> np.ndarray:
    """(4, 4) rotation taking local +z to sign * e_axis (x, y onto the other two axes, right-handed)."""
    b, c = [(1, 2), (2, 0), (0, 1)][normal_axis]
    m = np.eye(4)
    m[:3, 0] = np.eye(3)[b] * sign
    m[:3, 1] = np.eye(3)[c]
    m[:3, 2] = np.eye(3)[normal_axis] * sign
    return m


class MitsubaRenderer:
    """Renders the frames of a scene whose primitives all have a :class:`Material`.

    Args:
        scene: the scene (its cameras, primitives and their motions).
        spp: path-tracing samples per pixel.
        max_depth: longest light path (2 = direct light only).
        denoise: run Intel Open Image Denoise on each frame (albedo and normal passes as guides).
        texture_size: texels of a side of each material's maps.
    """

    def __init__(self, scene: Scene, spp: int = 16, max_depth: int = 3, denoise: bool = True,
                 texture_size: int = 256) -> None:
        missing = [o.name for o in scene.objects if o.material is None]
        if missing:
            raise UsageError(f"scene {scene.name}: objects without a material cannot be rendered physically: "
                             f"{', '.join(missing)}")
        K = scene.K
        if abs(K[0, 0] - K[1, 1]) > 1e-9 * K[0, 0] or abs(K[0, 2] - (scene.width - 1) / 2) > 1e-6 \
                or abs(K[1, 2] - (scene.height - 1) / 2) > 1e-6:
            raise UsageError(f"scene {scene.name}: the renderer's camera needs square pixels and a centred "
                             f"principal point, got K = {K.tolist()}")
        self.scene, self.spp, self.max_depth, self.denoise = scene, spp, max_depth, denoise
        self.mi = _mitsuba()
        self.texture_size = texture_size
        self._maps: dict[Material, object] = {}
        self._bsdfs: dict[tuple, object] = {}
        self._emitters: dict[tuple, dict] = {}
        self.exposure: float | None = None
        if denoise:
            self._oidn = require("pyoidn", "denoising the physically based renders")

    # -- scene description -----------------------------------------------------------------------
    def _bitmap(self, data: np.ndarray, tiles: tuple[float, float]):
        mi = self.mi
        data = np.ascontiguousarray(data if data.ndim == 3 else data[..., None], np.float32)
        return {"type": "bitmap", "bitmap": mi.Bitmap(data), "raw": True, "wrap_mode": "repeat",
                "filter_type": "bilinear", "to_uv": mi.ScalarTransform4f().scale([tiles[0], tiles[1], 1.0])}

    def _material_maps(self, material: Material):
        if material not in self._maps:
            self._maps[material] = material_maps(material, self.texture_size)
        return self._maps[material]

    def _bsdf(self, material: Material, tiles: tuple[float, float]):
        maps = self._material_maps(material)
        albedo = self._bitmap(maps.albedo, tiles)
        if material.kind in BUMPY:  # a bump map on a specular lobe gives NaN samples in Mitsuba 3.9: diffuse there
            inner = {"type": "bumpmap", "scale": maps.bump * 0.02, "arbitrary": self._bitmap(maps.height, tiles),
                     "bsdf": {"type": "diffuse", "reflectance": albedo}}
        else:
            inner = {"type": "principled", "base_color": albedo, "roughness": self._bitmap(maps.roughness, tiles),
                     "specular": 0.4}
            if material.kind == "paint":
                inner |= {"clearcoat": 0.6, "clearcoat_gloss": 0.8}
        return self.mi.load_dict({"type": "twosided", "bsdf": inner})

    def _emitter(self, material: Material, tiles: tuple[float, float]) -> dict:
        maps = self._material_maps(material)
        colour = maps.albedo * material.emission
        radiance = self._bitmap(colour, tiles) if material.kind == "sky" else {
            "type": "rgb", "value": colour.reshape(-1, 3).mean(axis=0).tolist()}
        return {"type": "area", "radiance": radiance}

    def _appearance(self, obj: Primitive, tiles: tuple[float, float]) -> dict:
        material = obj.material
        if material is None:
            raise ValueError(f"{obj.name}: a physically rendered primitive needs a material")
        key = (material, tiles)
        if material.emits:
            if key not in self._emitters:
                self._emitters[key] = self._emitter(material, tiles)
            return {"emitter": self._emitters[key], "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb",
                                                                                                  "value": 0.0}}}
        if key not in self._bsdfs:
            self._bsdfs[key] = self._bsdf(material, tiles)
        return {"bsdf": self._bsdfs[key]}

    def _shapes(self, obj: Primitive, pose: np.ndarray) -> dict[str, dict]:
        mi, tile, size = self.mi, obj.material.tile if obj.material is not None else 1.0, obj.size
        if obj.kind == "plane":
            if not all(math.isfinite(s) for s in size[:2]):
                raise UsageError(f"object {obj.name}: an unbounded plane cannot be rendered; give it a size")
            return {obj.name: {"type": "rectangle", "to_world": _matrix(mi, pose @ _scale(size[0], size[1], 1.0))}
                    | self._appearance(obj, (2 * size[0] / tile, 2 * size[1] / tile))}
        if obj.kind == "box":
            shapes = {}
            for axis in range(3):
                b, c = [(1, 2), (2, 0), (0, 1)][axis]
                for sign in (-1.0, 1.0):
                    offset = np.zeros(3)
                    offset[axis] = sign * size[axis]
                    face = pose @ _translate(*offset) @ _frame(axis, sign) @ _scale(size[b], size[c], 1.0)
                    shapes[f"{obj.name}_face{axis}{'p' if sign > 0 else 'n'}"] = (
                        {"type": "rectangle", "to_world": _matrix(mi, face)}
                        | self._appearance(obj, (2 * size[b] / tile, 2 * size[c] / tile)))
            return shapes
        if obj.kind in ("sphere", "dome"):
            radius = size[0]
            up = _frame(1, -1.0)  # the sphere's poles on the world's vertical: a sky's v runs zenith to horizon
            shape = {"type": "sphere", "to_world": _matrix(mi, pose @ up @ _scale(radius, radius, radius))}
            if obj.kind == "dome":
                shape["flip_normals"] = True
            return {obj.name: shape | self._appearance(obj, (2 * math.pi * radius / tile, math.pi * radius / tile))}
        radius, half = size[0], size[1]
        along_y = _frame(1, 1.0)
        shapes = {obj.name: {"type": "cylinder", "to_world": _matrix(
            mi, pose @ _translate(0.0, -half, 0.0) @ along_y @ _scale(radius, radius, 2 * half))}
            | self._appearance(obj, (2 * math.pi * radius / tile, 2 * half / tile))}
        for sign in (-1.0, 1.0):
            cap = pose @ _translate(0.0, sign * half, 0.0) @ _frame(1, sign) @ _scale(radius, radius, 1.0)
            shapes[f"{obj.name}_cap{'p' if sign > 0 else 'n'}"] = (
                {"type": "disk", "to_world": _matrix(mi, cap)} | self._appearance(obj, (radius / tile, radius / tile)))
        return shapes

    def _sensor(self, i: int) -> dict:
        mi, scene = self.mi, self.scene
        fov = math.degrees(2.0 * math.atan(0.5 * scene.width / scene.K[0, 0]))
        # Mitsuba's camera looks along +z with x to the left and y up; ours has x right and y down
        to_world = scene.world_from_cam(i) @ _scale(-1.0, -1.0, 1.0)
        return {"type": "perspective", "fov": fov, "fov_axis": "x", "near_clip": 1e-3, "far_clip": 1e5,
                "to_world": _matrix(mi, to_world),
                "film": {"type": "hdrfilm", "width": scene.width, "height": scene.height, "rfilter": {"type": "box"},
                         "pixel_format": "rgb"},
                "sampler": {"type": "independent", "sample_count": self.spp}}

    def mitsuba_scene(self, i: int):
        """The Mitsuba scene of frame i."""
        description = {"type": "scene", "sensor": self._sensor(i),
                       "integrator": {"type": "path", "max_depth": self.max_depth}}
        for obj in self.scene.objects:
            description |= self._shapes(obj, obj.trajectory.pose(i))
        return self.mi.load_dict(description)

    # -- rendering -------------------------------------------------------------------------------
    def render_linear(self, i: int) -> np.ndarray:
        """(H, W, 3) float32 linear radiance of frame i, denoised when asked."""
        colour = np.asarray(self.mi.render(self.mitsuba_scene(i), spp=self.spp, seed=i), np.float32)[..., :3]
        colour = np.nan_to_num(colour, nan=0.0, posinf=0.0, neginf=0.0)
        if self.denoise:
            colour = np.asarray(self._oidn.denoise(np.ascontiguousarray(colour), hdr=True), np.float32)
        return np.maximum(colour, 0.0)

    def render(self, i: int) -> np.ndarray:
        """(H, W, 3) float32 display colour in [0, 1] of frame i: exposed once for the whole clip (from the
        first frame rendered), a soft shoulder for highlights, sRGB-encoded."""
        linear = self.render_linear(i)
        if self.exposure is None:
            luminance = linear @ np.array([0.2126, 0.7152, 0.0722], np.float32)
            self.exposure = float(0.22 / max(np.exp(np.mean(np.log(luminance + 1e-4))), 1e-6))
        exposed = 1.0 - np.exp(-self.exposure * linear)
        return np.where(exposed <= 0.0031308, 12.92 * exposed,
                        1.055 * np.power(exposed, 1 / 2.4) - 0.055).astype(np.float32)

    def surface_points(self, i: int, uv: np.ndarray) -> np.ndarray:
        """(N, 3) world points where the renderer's own camera rays through pixels uv (N, 2) of frame i hit
        its geometry (nan where they hit nothing)."""
        mi, scene = self.mi, self.scene
        mscene = self.mitsuba_scene(i)
        sensor = mscene.sensors()[0]
        uv = np.asarray(uv, np.float64).reshape(-1, 2)
        film = np.stack([(uv[:, 0] + 0.5) / scene.width, (uv[:, 1] + 0.5) / scene.height], axis=1)
        out = np.full((len(uv), 3), np.nan)
        for k, (x, y) in enumerate(film):
            ray, _ = sensor.sample_ray(0.0, 0.5, mi.Point2f(float(x), float(y)), mi.Point2f(0.5, 0.5))
            hit = mscene.ray_intersect(ray)
            if hit.is_valid():
                out[k] = np.array(hit.p, np.float64)
        return out
