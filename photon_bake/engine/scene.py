"""The engine's scene description: world-space triangle meshes, their materials, and the lights.

Everything here is plain numpy in SI units, already converted from Blender's conventions by the Blender glue
(``photon_bake.blender.extract``), so the engine never needs ``bpy``. Front faces are those whose vertices run
counter-clockwise seen from the side the geometric normal ``cross(p1 - p0, p2 - p0)`` points to (Blender's
convention). Colours are linear Rec.709 RGB.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


def _vec3(value) -> np.ndarray:
    return np.asarray(value, dtype=np.float64).reshape(3)


def _unit(value) -> np.ndarray:
    v = _vec3(value)
    return v / np.linalg.norm(v)


def _set(record, name: str, value) -> None:
    """Store the normalised form of a field of a frozen record while it is being built."""
    object.__setattr__(record, name, value)


@dataclass(frozen=True)
class MeshObject:
    """One object's triangles in world space with per-triangle material values.

    ``positions``: (V, 3) float32, metres, world space.
    ``triangles``: (T, 3) int32 vertex indices.
    ``albedo``: (T, 3) float32 diffuse reflectance in [0, 1].
    ``emission``: (T, 3) float32 emitted radiance of the front face, W/(m²·sr).
    ``unwrap_like``: index (in ``Scene.objects``) of another baked object with the same triangles (an instance of
    the same mesh) whose unwrap this one reuses, so both share one UV layout; it still gets its own map and
    texel areas. ``None``: unwrap on its own.
    ``emission_two_sided``: (T,) bool, whether a triangle also emits ``emission`` from its back face (Cycles'
    Emission shader does, unless the material makes it one-sided).
    ``bake``: whether the object gets a lightmap; an object with ``bake=False`` still occludes, reflects and emits.
    ``resolution``: 0 derives the lightmap size from ``texels_per_metre``; otherwise the map is exactly
    ``resolution`` × ``resolution`` texels.
    ``lightmap_uv``: optional (T, 3, 2) float32 per-corner UVs in [0, 1] (V up, Blender's convention) to bake into
    instead of unwrapping with xatlas.
    ``corner_normals``: optional (T, 3, 3) float32 world-space unit shading normals at each triangle's corners
    (Blender's corner normals: smooth shading, custom normals), which the gathering passes interpolate over the
    triangle as Cycles does; ``None``: every triangle is shaded with its geometric normal (flat).
    """

    name: str
    positions: np.ndarray
    triangles: np.ndarray
    albedo: np.ndarray
    emission: np.ndarray
    bake: bool = True
    resolution: int = 0
    lightmap_uv: np.ndarray | None = None
    emission_two_sided: np.ndarray | bool = False
    unwrap_like: int | None = None
    corner_normals: np.ndarray | None = None

    def __post_init__(self):
        _set(self, "positions", np.ascontiguousarray(self.positions, dtype=np.float32).reshape(-1, 3))
        _set(self, "triangles", np.ascontiguousarray(self.triangles, dtype=np.int32).reshape(-1, 3))
        n = len(self.triangles)
        _set(self, "albedo", np.ascontiguousarray(np.broadcast_to(self.albedo, (n, 3)), dtype=np.float32))
        _set(self, "emission", np.ascontiguousarray(np.broadcast_to(self.emission, (n, 3)), dtype=np.float32))
        _set(self, "emission_two_sided",
             np.ascontiguousarray(np.broadcast_to(self.emission_two_sided, (n,)), dtype=bool))
        if self.lightmap_uv is not None:
            _set(self, "lightmap_uv", np.ascontiguousarray(self.lightmap_uv, dtype=np.float32).reshape(n, 3, 2))
        if self.corner_normals is not None:
            _set(self, "corner_normals",
                 np.ascontiguousarray(self.corner_normals, dtype=np.float32).reshape(n, 3, 3))

    @property
    def corners(self) -> np.ndarray:
        """(T, 3, 3) float64 triangle corner positions in metres."""
        return self.positions[self.triangles].astype(np.float64)

    def triangle_areas(self) -> np.ndarray:
        """(T,) float64 world-space triangle areas in m²."""
        c = self.corners
        return 0.5 * np.linalg.norm(np.cross(c[:, 1] - c[:, 0], c[:, 2] - c[:, 0]), axis=1)


@dataclass(frozen=True)
class PointLight:
    """Omnidirectional light: radiant intensity I = power_w · colour / (4π) W/sr (Cycles' convention).

    ``radius_m`` > 0 makes it a uniformly emitting sphere of that radius with the same total power.
    """

    position: np.ndarray
    power_w: float
    color: np.ndarray = field(default_factory=lambda: np.ones(3))
    radius_m: float = 0.0

    def __post_init__(self):
        _set(self, "position", _vec3(self.position))
        _set(self, "color", _vec3(self.color))


@dataclass(frozen=True)
class SpotLight:
    """A point light masked to a cone: the point's intensity P·colour/(4π) W/sr inside the cone, times Blender's
    smoothstep blend towards the edge, with no extra cosine (Cycles 4.x).

    ``direction``: unit vector the spot shines along (the light's local −Z). ``cone_angle_rad``: the full opening
    angle (Blender's ``spot_size``). ``blend``: Blender's ``spot_blend`` in [0, 1].
    """

    position: np.ndarray
    direction: np.ndarray
    power_w: float
    cone_angle_rad: float
    blend: float = 0.15
    color: np.ndarray = field(default_factory=lambda: np.ones(3))
    radius_m: float = 0.0

    def __post_init__(self):
        _set(self, "position", _vec3(self.position))
        _set(self, "direction", _unit(self.direction))
        _set(self, "color", _vec3(self.color))


AREA_SHAPES = ("SQUARE", "RECTANGLE", "DISK", "ELLIPSE")


@dataclass(frozen=True)
class AreaLight:
    """One-sided Lambertian emitter of total flux power_w · colour W, radiance L = P·colour/(π·A) W/(m²·sr).

    ``position``: centre. ``axis_x``/``axis_y``: unit world vectors of the light's local X and Y (the shape's
    width and height directions). It emits from the side of ``normal`` = the light's local −Z.
    ``shape``: one of ``AREA_SHAPES``; ``size_x_m``, ``size_y_m``: width and height in metres (SQUARE and DISK use
    ``size_x_m`` for both). Area A = w·h, or π/4·w·h for DISK and ELLIPSE.
    """

    position: np.ndarray
    axis_x: np.ndarray
    axis_y: np.ndarray
    power_w: float
    shape: str = "SQUARE"
    size_x_m: float = 1.0
    size_y_m: float = 1.0
    color: np.ndarray = field(default_factory=lambda: np.ones(3))

    def __post_init__(self):
        _set(self, "position", _vec3(self.position))
        _set(self, "axis_x", _unit(self.axis_x))
        _set(self, "axis_y", _unit(self.axis_y))
        _set(self, "color", _vec3(self.color))
        if self.shape not in AREA_SHAPES:
            raise ValueError(f"area light shape must be one of {AREA_SHAPES}, not {self.shape!r}")
        if self.shape in ("SQUARE", "DISK"):
            _set(self, "size_y_m", self.size_x_m)

    @property
    def normal(self) -> np.ndarray:
        """Unit emission direction (the light's local −Z)."""
        return -np.cross(self.axis_x, self.axis_y)

    @property
    def area_m2(self) -> float:
        """Emitting area in m²."""
        a = self.size_x_m * self.size_y_m
        return a * np.pi / 4.0 if self.shape in ("DISK", "ELLIPSE") else a


@dataclass(frozen=True)
class SunLight:
    """Distant light: irradiance ``irradiance_w_m2`` · colour W/m² on a surface facing it (Blender's strength).

    ``direction``: unit vector the light travels along (the sun's local −Z). ``angle_rad``: the sun disc's full
    angular diameter (soft shadows).
    """

    direction: np.ndarray
    irradiance_w_m2: float
    color: np.ndarray = field(default_factory=lambda: np.ones(3))
    angle_rad: float = 0.0

    def __post_init__(self):
        _set(self, "direction", _unit(self.direction))
        _set(self, "color", _vec3(self.color))


@dataclass(frozen=True)
class Scene:
    """Everything the bake needs: objects, lights, and a uniform world background of ``world_radiance``
    W/(m²·sr) (RGB; zero for none). Emissive triangles in the objects are light sources too."""

    objects: list[MeshObject]
    lights: list = field(default_factory=list)
    world_radiance: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self):
        _set(self, "objects", list(self.objects))
        _set(self, "lights", list(self.lights))
        _set(self, "world_radiance", _vec3(self.world_radiance))

    def triangle_owners(self) -> np.ndarray:
        """(T,) for each triangle of the scene (the objects' triangles one object after another) the index of
        its object."""
        return np.repeat(np.arange(len(self.objects)), [len(o.triangles) for o in self.objects])

    def emits_light(self) -> bool:
        """Whether anything emits: a light with power, an emissive triangle or a world colour."""
        lights = any(float(getattr(light, "power_w", getattr(light, "irradiance_w_m2", 0.0))) > 0
                     and float(np.max(light.color)) > 0 for light in self.lights)
        emissive = any(float(o.emission.max(initial=0.0)) > 0 for o in self.objects)
        return lights or emissive or float(self.world_radiance.max()) > 0
