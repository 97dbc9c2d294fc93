"""Photon emission: every light source as an emitter that samples photon origins, directions and powers.

An emitter's ``sample(n, rng)`` returns an ``EmittedPhotons`` record whose ``power`` is the light's flux estimate
for each photon, Φ·(value / pdf), in watts (RGB): averaging it over many samples gives the light's total flux.
``EmitterSet`` picks emitters in proportion to their flux and divides by that probability, so the mean photon
power over any number of photons is the scene's total emitted flux; the tracer divides the tally by the photon
count. Emitters made for the paper's method (``paper=True``) give each photon the light's colour instead, scaled
so its brightest channel is 1 (times the spot mask), which is what that method's photons carry.

Conventions (Cycles'): point and spot I = P·colour/(4π) W/sr; area L = P·colour/(π·A), one-sided towards the
light's −Z; sun E = strength·colour W/m² on a facing surface; emissive triangles and the world are given as
radiance in W/(m²·sr).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .scene import AreaLight, PointLight, Scene, SpotLight, SunLight

_TWO_PI = 2.0 * np.pi


@dataclass
class EmittedPhotons:
    """A batch of photons leaving the lights, as (3, n) float32 arrays (one row per component)."""

    origin: np.ndarray  # m
    direction: np.ndarray  # any length (the tracer needs no unit vectors)
    power: np.ndarray  # W: flux estimate per photon, RGB; for the paper's method the light colour, brightest 1


def random_generator(seed: int, stream: int) -> np.random.Generator:
    """The random stream (``seed``, ``stream``): SFC64, the fastest of numpy's generators for ``uniform``."""
    return np.random.Generator(np.random.SFC64([seed, stream]))


def uniform(rng: np.random.Generator, *shape: int) -> np.ndarray:
    """float32 uniform random numbers in [0, 1) of ``shape``, the top 24 bits of the generator's raw 32-bit halves
    (half the cost of ``rng.random(dtype=float32)``, which the tracer spends several times per ray)."""
    count = math.prod(shape)  # np.prod of a tuple costs 15 µs
    bits = rng.bit_generator.random_raw((count + 1) // 2).view(np.uint32)[:count]
    bits >>= 8
    return np.multiply(bits, np.float32(2.0**-24), dtype=np.float32).reshape(shape)


def _constant(rgb: np.ndarray, n: int) -> np.ndarray:
    return np.repeat(np.asarray(rgb, np.float32)[:, None], n, axis=1)


# ---------------------------------------------------------------------------------------------------------------
# Sampling primitives: u arguments are uniform random numbers in [0, 1); vectors are (3, n) arrays


class AliasTable:
    """Walker's alias method: index i with probability weights[i] / Σ weights, O(1) per draw whatever the count.

    One 64-bit random word per draw: its low 32 bits pick a column (multiply-shift, bias below count/2³²), its top
    24 bits decide between the column and its alias."""

    def __init__(self, weights: np.ndarray):
        weights = np.asarray(weights, np.float64)
        self.count = len(weights)
        scaled = (weights * (self.count / weights.sum())).tolist()
        keep, alias = np.ones(self.count), np.arange(self.count)
        small = [i for i, w in enumerate(scaled) if w < 1.0]
        large = [i for i, w in enumerate(scaled) if w >= 1.0]
        while small and large:  # Vose: fill each short column from a tall one
            s, t = small.pop(), large[-1]
            keep[s], alias[s] = scaled[s], t
            scaled[t] -= 1.0 - scaled[s]
            if scaled[t] < 1.0:
                small.append(large.pop())
        self.keep, self.alias = keep.astype(np.float32), alias.astype(np.intp)  # leftovers keep 1 (rounding)
        self.equal = bool(np.all(self.keep >= 1.0))  # equal weights (a quad's triangles): the column decides

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """``n`` indices (intp)."""
        bits = rng.bit_generator.random_raw(n)
        column = ((bits & np.uint64(0xFFFFFFFF)) * np.uint64(self.count)) >> np.uint64(32)
        column = column.astype(np.intp)
        if self.equal:
            return column
        bits >>= np.uint64(40)
        accept = np.multiply(bits, np.float32(2.0**-24), dtype=np.float32) < self.keep.take(column)
        return np.where(accept, column, self.alias.take(column))


def uniform_sphere(u1: np.ndarray, u2: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """Uniform unit vectors on the sphere, (3, n) of the dtype of ``u1`` (into ``out`` if given); pdf 1/(4π) sr⁻¹."""
    if out is None:
        out = np.empty((3, len(u1)), u1.dtype)
    z = out[2]
    np.multiply(u1, -2.0, out=z)
    z += 1.0
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = u2 * _TWO_PI
    np.multiply(np.cos(phi), r, out=out[0])
    np.multiply(np.sin(phi), r, out=out[1])
    return out


def uniform_cone(axis: np.ndarray, cos_max: float, u1: np.ndarray, u2: np.ndarray) -> np.ndarray:
    """Uniform unit vectors within ``acos(cos_max)`` of the unit ``axis`` (3,), (3, n); pdf 1/(2π(1 − cos_max))."""
    cos_t = 1.0 - u1 * np.float32(1.0 - cos_max)
    sin_t = np.sqrt(np.maximum(0.0, 1.0 - cos_t * cos_t))
    phi = u2 * _TWO_PI
    e1, e2 = (e.astype(np.float32)[:, None] for e in orthonormal_basis(axis))
    return e1 * (np.cos(phi) * sin_t) + e2 * (np.sin(phi) * sin_t) + axis.astype(np.float32)[:, None] * cos_t


def cosine_hemisphere(normal: np.ndarray, u1: np.ndarray, u2: np.ndarray) -> np.ndarray:
    """Cosine-distributed directions (not unit length) about the unit ``normal`` (3,) or (3, n); pdf cosθ/π.

    A unit normal plus a uniform unit vector points in a cosine-distributed direction."""
    d = uniform_sphere(u1, u2)
    d += normal.reshape(3, -1).astype(d.dtype)
    return d


def uniform_disk(u1: np.ndarray, u2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Uniform points (x, y) in the unit disk."""
    r = np.sqrt(u1)
    phi = u2 * _TWO_PI
    return r * np.cos(phi), r * np.sin(phi)


def orthonormal_basis(direction: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors completing each unit ``direction`` ((3,) or (3, n), rows x, y, z) to a right-handed
    orthonormal basis, of the same shape. Branch-free (Duff et al. 2017, "Building an orthonormal basis,
    revisited"): unit length by construction, no normalisation."""
    x, y, z = direction
    sign = np.copysign(np.ones_like(z), z)
    a = -1.0 / (sign + z)
    b = x * y * a
    e1 = np.stack([1.0 + sign * x * x * a, sign * b, -sign * x])
    e2 = np.stack([b, sign + y * y * a, -y])
    return e1, e2


def smoothstep(x: np.ndarray) -> np.ndarray:
    """Hermite smoothstep of x clamped to [0, 1]."""
    t = np.clip(x, 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _paper_colour(rgb: np.ndarray) -> np.ndarray:
    """``rgb`` (3,) or (n, 3) scaled so each colour's brightest channel is 1 (black stays black)."""
    rgb = np.asarray(rgb, np.float64)
    peak = rgb.max(axis=-1, keepdims=True)
    return rgb / np.where(peak > 0, peak, 1.0)


def _sphere_surface_origins(centre, radius, direction, u1, u2):
    """Origins (3, n) on a sphere of ``radius`` seen from each unit ``direction`` (3, n): a uniformly lit disk
    pushed onto the sphere. Together with its direction this samples a uniformly emitting sphere exactly."""
    centre = np.asarray(centre, np.float32)[:, None]
    if radius <= 0.0:
        return np.repeat(centre, direction.shape[1], axis=1)
    x, y = uniform_disk(u1, u2)
    e1, e2 = orthonormal_basis(direction)
    height = np.sqrt(np.maximum(0.0, 1.0 - x * x - y * y))
    return (centre + np.float32(radius) * (x * e1 + y * e2 + height * direction)).astype(np.float32)


def _box_shadow(direction, centre, half_extent, u1, u2):
    """Origins (3, n) uniform on the rectangle perpendicular to each unit ``direction`` (3, n), or to one
    direction (3, 1), that just covers the shadow of the box ``centre`` ± ``half_extent`` (every line along the
    direction through the box crosses it), placed upstream of the box, and each rectangle's area (n,) or (1,) in
    m²."""
    e1, e2 = orthonormal_basis(direction)
    h = np.asarray(half_extent, np.float32)[:, None]
    w1 = (np.abs(e1) * h).sum(axis=0)  # the box's half width along e1
    w2 = (np.abs(e2) * h).sum(axis=0)
    back = np.float32(1.01 * np.linalg.norm(half_extent))
    origin = (np.asarray(centre, np.float32)[:, None] + ((2 * u1 - 1) * w1) * e1 + ((2 * u2 - 1) * w2) * e2
              - direction * back)
    return origin.astype(np.float32), (4.0 * w1 * w2).astype(np.float32)


def _mean_shadow_area(centre, half_extent, directions: np.ndarray) -> float:
    """Average ``_box_shadow`` rectangle area over the given unit directions (3, n), m²."""
    half = np.full(directions.shape[1], 0.5, np.float32)
    return float(_box_shadow(directions.astype(np.float32), centre, half_extent, half, half)[1].mean())


# ---------------------------------------------------------------------------------------------------------------
# Emitters: one class per kind of light source


class PointEmitter:
    """Point (or sphere) light: total flux Φ = P·colour W, emitted uniformly in all directions."""

    def __init__(self, light: PointLight, paper: bool = False):
        self.light = light
        self.flux_w = light.power_w * light.color
        self.carried = _paper_colour(self.flux_w) if paper else self.flux_w

    def sample(self, n: int, rng: np.random.Generator) -> EmittedPhotons:
        u = uniform(rng, 4, n)
        direction = uniform_sphere(u[0], u[1])
        origin = _sphere_surface_origins(self.light.position, self.light.radius_m, direction, u[2], u[3])
        return EmittedPhotons(origin, direction, _constant(self.carried, n))


class SpotEmitter:
    """Spot light: the point intensity I = P·colour/(4π) W/sr inside the cone, times the smoothstep blend."""

    def __init__(self, light: SpotLight, paper: bool = False):
        self.light = light
        self.intensity_w_sr = light.power_w * light.color / (4.0 * np.pi)
        self.cos_half = float(np.cos(min(light.cone_angle_rad, np.pi) / 2.0))
        self.cone_sr = _TWO_PI * (1.0 - self.cos_half)
        self.flux_w = self.intensity_w_sr * self.cone_sr * self._mean_mask()
        self.carried = _paper_colour(light.color) if paper else self.intensity_w_sr * self.cone_sr

    def mask(self, cos_angle: np.ndarray) -> np.ndarray:
        """Blender's spot falloff for directions at ``acos(cos_angle)`` from the axis (Cycles' spot.h)."""
        width = (1.0 - self.cos_half) * self.light.blend
        inside = cos_angle > self.cos_half
        if width <= 0.0:
            return inside.astype(np.float32)
        return np.where(inside, smoothstep((cos_angle - self.cos_half) / width), 0.0).astype(np.float32)

    def _mean_mask(self) -> float:
        """Average of ``mask`` over the cone's solid angle, integrated in closed form over cosθ."""
        span = 1.0 - self.cos_half
        width = span * self.light.blend
        if width <= 0.0:
            return 1.0
        x_max = span / width  # the smoothstep argument at the axis
        if x_max >= 1.0:  # blend ≤ 1: full smoothstep ramp, then 1 up to the axis
            integral = width * 0.5 + (span - width)
        else:  # the ramp is cut off at the axis: ∫₀ˣ (3t² − 2t³) dt · width
            integral = width * (x_max**3 - 0.5 * x_max**4)
        return integral / span

    def sample(self, n: int, rng: np.random.Generator) -> EmittedPhotons:
        u = uniform(rng, 4, n)
        axis = self.light.direction
        direction = uniform_cone(axis, self.cos_half, u[0], u[1])
        origin = _sphere_surface_origins(self.light.position, self.light.radius_m, direction, u[2], u[3])
        mask = self.mask(axis.astype(np.float32) @ direction)
        return EmittedPhotons(origin, direction, _constant(self.carried, n) * mask)


class AreaEmitter:
    """Area light: flux Φ = P·colour W from a uniform, cosine-distributed (Lambertian) one-sided shape."""

    def __init__(self, light: AreaLight, paper: bool = False):
        self.light = light
        self.flux_w = light.power_w * light.color
        self.carried = _paper_colour(self.flux_w) if paper else self.flux_w

    def sample(self, n: int, rng: np.random.Generator) -> EmittedPhotons:
        light = self.light
        u = uniform(rng, 4, n)
        if light.shape in ("DISK", "ELLIPSE"):
            x, y = uniform_disk(u[0], u[1])
            x, y = 0.5 * x, 0.5 * y
        else:
            x, y = u[0] - 0.5, u[1] - 0.5
        axis_x = (light.axis_x * light.size_x_m).astype(np.float32)[:, None]
        axis_y = (light.axis_y * light.size_y_m).astype(np.float32)[:, None]
        origin = light.position.astype(np.float32)[:, None] + x * axis_x + y * axis_y
        direction = cosine_hemisphere(light.normal, u[2], u[3])
        return EmittedPhotons(origin, direction, _constant(self.carried, n))


class SunEmitter:
    """Sun: parallel photons (within the sun's angular radius) through a rectangle perpendicular to each photon's
    direction that covers the scene's bounding box: flux E·colour·A W through a rectangle of area A."""

    def __init__(self, light: SunLight, centre: np.ndarray, half_extent: np.ndarray, paper: bool = False):
        self.light = light
        self.centre = centre
        self.half_extent = half_extent
        self.cos_half = float(np.cos(light.angle_rad / 2.0))
        self.irradiance = light.irradiance_w_m2 * light.color
        self.flux_w = self.irradiance * _mean_shadow_area(centre, half_extent, light.direction[:, None])
        self.paper_colour = _paper_colour(light.color) if paper else None

    def sample(self, n: int, rng: np.random.Generator) -> EmittedPhotons:
        u = uniform(rng, 4, n)
        if self.cos_half < 1.0:
            direction = uniform_cone(self.light.direction, self.cos_half, u[0], u[1])
            origin, area = _box_shadow(direction, self.centre, self.half_extent, u[2], u[3])
        else:  # one direction: one rectangle
            axis = self.light.direction.astype(np.float32)[:, None]
            origin, area = _box_shadow(axis, self.centre, self.half_extent, u[2], u[3])
            direction, area = np.repeat(axis, n, axis=1), np.repeat(area, n)
        if self.paper_colour is not None:
            return EmittedPhotons(origin, direction, _constant(self.paper_colour, n))
        return EmittedPhotons(origin, direction, self.irradiance.astype(np.float32)[:, None] * area)


class WorldEmitter:
    """Uniform background of radiance L W/(m²·sr): photons from uniformly random directions ω through a
    rectangle perpendicular to ω that covers the scene's bounding box; flux estimate L·4π·A(ω) W."""

    def __init__(self, radiance: np.ndarray, centre: np.ndarray, half_extent: np.ndarray, paper: bool = False):
        self.radiance = radiance
        self.centre = centre
        self.half_extent = half_extent
        # mean rectangle area over a fixed set of directions: only used to share photons between the lights
        u = np.random.default_rng(0).random((2, 4096), dtype=np.float32)
        self.flux_w = radiance * 4.0 * np.pi * _mean_shadow_area(centre, half_extent, uniform_sphere(u[0], u[1]))
        self.paper_colour = _paper_colour(radiance) if paper else None

    def sample(self, n: int, rng: np.random.Generator) -> EmittedPhotons:
        u = uniform(rng, 4, n)
        direction = uniform_sphere(u[0], u[1])
        origin, area = _box_shadow(direction, self.centre, self.half_extent, u[2], u[3])
        if self.paper_colour is not None:
            return EmittedPhotons(origin, direction, _constant(self.paper_colour, n))
        return EmittedPhotons(origin, direction, (self.radiance * 4.0 * np.pi).astype(np.float32)[:, None] * area)


class EmissiveTriangleEmitter:
    """All front faces with emitted radiance L W/(m²·sr): flux π·A·L each, Lambertian; one triangle is picked in
    proportion to A·mean(L)."""

    def __init__(self, corners: np.ndarray, radiance: np.ndarray, offset_m: float, paper: bool = False):
        """``corners``: (E, 3, 3) emissive triangles in metres; ``radiance``: (E, 3); ``offset_m``: how far
        origins are lifted off the surface so the first ray does not hit its own triangle."""
        e1 = corners[:, 1] - corners[:, 0]
        e2 = corners[:, 2] - corners[:, 0]
        cross = np.cross(e1, e2)
        area = 0.5 * np.linalg.norm(cross, axis=1)
        normal = cross / np.maximum(2.0 * area, 1e-30)[:, None]
        weight = area * radiance.mean(axis=1)
        self.choice = AliasTable(weight)
        total_weight = float(weight.sum())
        self.flux_w = np.pi * (area[:, None] * radiance).sum(axis=0)
        if paper:
            carried = _paper_colour(radiance)
        else:  # the flux estimate π·A·L/p (W)
            carried = np.pi * total_weight * radiance / radiance.mean(axis=1, keepdims=True)
        # one column per triangle: lifted first corner, edges, normal, what its photons carry
        self.table = np.concatenate([corners[:, 0] + normal * offset_m, e1, e2, normal, carried],
                                    axis=1).T.astype(np.float32, order="C")

    def sample(self, n: int, rng: np.random.Generator) -> EmittedPhotons:
        tri = self.choice.sample(rng, n)
        col = np.take(self.table, tri, axis=1, mode="clip")  # contiguous rows: strided arithmetic is 5-10x slower
        u = uniform(rng, 4, n)
        s = np.sqrt(u[0])
        b1, b2 = s * (1.0 - u[1]), s * u[1]  # uniform barycentrics
        origin = col[0:3] + b1 * col[3:6] + b2 * col[6:9]
        direction = uniform_sphere(u[2], u[3])
        direction += col[9:12]
        return EmittedPhotons(origin, direction, col[12:15])


# ---------------------------------------------------------------------------------------------------------------


class EmitterSet:
    """All light sources of a scene; photons are drawn from an emitter with probability ∝ its mean RGB flux.
    With ``reweight`` (the physical method) each photon's power is divided by that probability."""

    def __init__(self, emitters: list, reweight: bool = True):
        self.emitters = [e for e in emitters if float(np.mean(e.flux_w)) > 0.0]
        if not self.emitters:
            raise ValueError("the scene emits no light: add a light, an emissive material or a world colour")
        flux = np.array([float(np.mean(e.flux_w)) for e in self.emitters])
        self.pmf = flux / flux.sum()
        self.reweight = reweight

    def sample(self, n: int, rng: np.random.Generator) -> EmittedPhotons:
        """``n`` photons; with ``reweight`` each one's ``power`` is its flux estimate divided by its emitter's
        probability (W), else it is what the emitter gave (the paper's colours)."""
        if len(self.emitters) == 1:  # the probability is 1
            return self.emitters[0].sample(n, rng)
        counts = rng.multinomial(n, self.pmf)
        parts = [e.sample(int(k), rng) for e, k in zip(self.emitters, counts) if k > 0]
        power = np.concatenate([p.power for p in parts], axis=1)
        if self.reweight:
            power *= np.concatenate([np.full(k, 1.0 / p, np.float32) for p, k in zip(self.pmf, counts) if k > 0])
        return EmittedPhotons(np.concatenate([p.origin for p in parts], axis=1),
                              np.concatenate([p.direction for p in parts], axis=1), power)


def scene_bounds(objects) -> tuple[np.ndarray, np.ndarray]:
    """Centre (3,) and half extents (3,) of the objects' axis-aligned bounding box, in metres, slightly enlarged
    (and at least 1 mm thick, so flat scenes still cast a shadow)."""
    points = np.concatenate([o.positions for o in objects]).astype(np.float64)
    lo, hi = points.min(axis=0), points.max(axis=0)
    half = 0.5 * (hi - lo)
    return 0.5 * (lo + hi), half * 1.01 + max(1e-3, 1e-4 * float(half.max()))


@dataclass
class LightSources:
    """What emits light in a scene, in a form that travels to worker processes: the lights, the emissive front
    faces ``emissive_corners`` (E, 3, 3) m with radiance ``emissive_radiance`` (E, 3) W/(m²·sr), the world
    radiance (3,), and the scene's bounding box (which sun and world photons must cover) as ``centre`` and
    ``half_extent`` in metres."""

    lights: list
    emissive_corners: np.ndarray
    emissive_radiance: np.ndarray
    world_radiance: np.ndarray
    centre: np.ndarray
    half_extent: np.ndarray

    @property
    def radius_m(self) -> float:
        """Radius of a sphere around the bounding box, m."""
        return float(np.linalg.norm(self.half_extent))

    @classmethod
    def from_scene(cls, scene: Scene) -> "LightSources":
        corners, radiance = [np.zeros((0, 3, 3))], [np.zeros((0, 3))]
        for obj in scene.objects:
            emissive = np.flatnonzero(obj.emission.max(axis=1) > 0)
            back = emissive[obj.emission_two_sided[emissive]]  # their back faces: the same triangles, flipped
            for faces, order in ((emissive, slice(None)), (back, slice(None, None, -1))):
                corners.append(obj.positions[obj.triangles[faces][:, order]].astype(np.float64))
                radiance.append(obj.emission[faces].astype(np.float64))
        centre, half_extent = scene_bounds(scene.objects)
        return cls(list(scene.lights), np.concatenate(corners), np.concatenate(radiance),
                   np.asarray(scene.world_radiance, dtype=np.float64), centre, half_extent)

    def emitters(self, surface_offset_m: float, paper: bool = False) -> EmitterSet:
        """An ``EmitterSet`` over all sources; emissive-triangle photons start ``surface_offset_m`` off the face.
        With ``paper`` the photons carry the lights' colours (the paper's method) instead of watts."""
        kinds = {SpotLight: SpotEmitter, PointLight: PointEmitter, AreaLight: AreaEmitter}
        emitters = []
        for light in self.lights:
            if isinstance(light, SunLight):
                emitters.append(SunEmitter(light, self.centre, self.half_extent, paper))
            elif type(light) in kinds:
                emitters.append(kinds[type(light)](light, paper))
            else:
                raise TypeError(f"unknown light type {type(light).__name__}")
        if len(self.emissive_corners):
            emitters.append(EmissiveTriangleEmitter(self.emissive_corners, self.emissive_radiance,
                                                    surface_offset_m, paper))
        if np.max(self.world_radiance) > 0:
            emitters.append(WorldEmitter(self.world_radiance, self.centre, self.half_extent, paper))
        return EmitterSet(emitters, reweight=not paper)
