"""Every light source of a scene behind one interface, built from the scene's light records.

A source has ``flux_w`` (its total emitted flux, RGB W) and ``sample_emission(n, rng)``, which returns photons
leaving it as an ``EmittedPhotons`` record whose ``power`` is the flux estimate of each photon, Φ·(value / pdf),
in watts (RGB): averaging it over many photons gives ``flux_w``. Beside it, ``sample_incident(points, normals,
u)`` samples the light arriving at surface points: an ``IncidentLight`` record with a unit direction towards the
light, the distance a shadow ray must stay clear for, and the irradiance estimate E·(value / pdf) it brings to a
surface facing it (W/m², RGB; the caller multiplies by the cosine at its own surface). Averaging ``value ·
max(0, cos θ)`` over many samples gives the irradiance that light alone puts on an unshadowed surface.
``LightSet`` picks photon sources in proportion to their flux and divides by that probability; for incident light it
samples every distant source (sun, world) and picks one local source.

Conventions (Cycles'): point and spot I = P·colour/(4π) W/sr; area L = P·colour/(π·A), one-sided towards the
light's −Z; sun E = strength·colour W/m² on a facing surface; emissive triangles and the world are given as
radiance in W/(m²·sr).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .sampling import (TWO_PI, AliasTable, dot, normalized, orthonormal_basis, pick_rescaled, smoothstep,
                       spherical_triangle_products, spherical_triangle_solid_angle, square_to_cosine_hemisphere,
                       square_to_spherical_triangle, square_to_uniform_cone, square_to_uniform_disk,
                       square_to_uniform_sphere, square_to_uniform_triangle, uniform)
from .scene import AreaLight, PointLight, Scene, SpotLight, SunLight


@dataclass(frozen=True)
class EmittedPhotons:
    """A batch of photons leaving the lights, as (3, n) float32 arrays (one row per component)."""

    origin: np.ndarray  # m
    direction: np.ndarray  # any length (the tracer needs no unit vectors)
    power: np.ndarray  # W: flux estimate per photon, RGB


@dataclass(frozen=True)
class IncidentLight:
    """Light arriving at n surface points, as float32 arrays: ``direction`` (3, n) unit vectors towards the light,
    ``distance`` (n,) metres a shadow ray must travel unblocked (inf: to infinity), ``value`` (3, n) W/m² the
    irradiance estimate on a surface facing the light (0 where the sample carries nothing). ``background``: the
    light is the world, what every ray that leaves the scene sees (a final gather can estimate it too)."""

    direction: np.ndarray
    distance: np.ndarray
    value: np.ndarray
    background: bool = False


def _towards(origin: np.ndarray, target: np.ndarray):
    """Unit directions (3, n), distances (n,) and squared distances from ``origin`` to ``target`` (both (3, n))."""
    offset = target - origin
    squared = np.maximum(dot(offset, offset), 1e-20)
    distance = np.sqrt(squared)
    return offset / distance, distance, squared


def _sphere_cone(centre: np.ndarray, radius: float, points: np.ndarray, u: np.ndarray):
    """Directions (3, n) uniform in the cone that a sphere (``centre`` (3,), ``radius`` m) subtends from each
    point, the distance (n,) to its near surface along them, the cone's solid angle (n,) sr and the squared
    distance to the centre; for points inside the sphere (or radius 0) the direction to the centre (solid angle
    0)."""
    to_centre, d_centre, d2 = _towards(points, np.asarray(centre, np.float64)[:, None])
    sin2 = np.minimum(radius * radius / d2, 1.0)
    cos_max = np.sqrt(1.0 - sin2)
    outside = (sin2 < 1.0) & (radius > 0.0)
    cos_t = 1.0 - u[0] * (1.0 - cos_max)
    sin_t = np.sqrt(np.maximum(0.0, 1.0 - cos_t * cos_t))
    phi = u[1] * TWO_PI
    e1, e2 = orthonormal_basis(to_centre)
    direction = e1 * (np.cos(phi) * sin_t) + e2 * (np.sin(phi) * sin_t) + to_centre * cos_t
    direction = np.where(outside, direction, to_centre)
    # distance to the near intersection with the sphere along the direction
    b = d_centre * cos_t
    near = b - np.sqrt(np.maximum(0.0, b * b - (d2 - radius * radius)))
    distance = np.where(outside, near, np.maximum(d_centre - radius, 0.0))
    solid_angle = np.where(outside, TWO_PI * (1.0 - cos_max), 0.0)
    return direction, distance, solid_angle, d2


def _constant(rgb: np.ndarray, n: int) -> np.ndarray:
    return np.repeat(np.asarray(rgb, np.float32)[:, None], n, axis=1)


def _sphere_surface_origins(centre, radius, direction, u1, u2):
    """Origins (3, n) on a sphere of ``radius`` seen from each unit ``direction`` (3, n): a uniformly lit disk
    pushed onto the sphere. Together with its direction this samples a uniformly emitting sphere exactly."""
    centre = np.asarray(centre, np.float32)[:, None]
    if radius <= 0.0:
        return np.repeat(centre, direction.shape[1], axis=1)
    x, y = square_to_uniform_disk(u1, u2)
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


class PointSource:
    """Point (or sphere) light: total flux Φ = P·colour W, emitted uniformly in all directions."""

    def __init__(self, light: PointLight):
        self.light = light
        self.flux_w = light.power_w * light.color

    def sample_emission(self, n: int, rng: np.random.Generator) -> EmittedPhotons:
        u = uniform(rng, 4, n)
        direction = square_to_uniform_sphere(u[0], u[1])
        origin = _sphere_surface_origins(self.light.position, self.light.radius_m, direction, u[2], u[3])
        return EmittedPhotons(origin, direction, _constant(self.flux_w, n))

    def sample_incident(self, points: np.ndarray, normals: np.ndarray, u: np.ndarray) -> IncidentLight:
        """A point light brings I/r²; a sphere light of radiance L = Φ/(4π²r²) is sampled uniformly over the
        cone it subtends (value L·Ω), which tends to I/d² far away."""
        return _point_incident(self.light, self.flux_w / (4.0 * np.pi), points, u, None)


def _point_incident(light, intensity_w_sr, points, u, mask) -> IncidentLight:
    """Incident light from a point or sphere light of intensity ``intensity_w_sr`` (3,) W/sr, times ``mask`` (a
    function of the cosine between the emission direction and the spot axis) when given."""
    direction, distance, solid_angle, d2 = _sphere_cone(light.position, light.radius_m, points, u)
    # a sphere's radiance is I/(πr²): value L·Ω; a point (or a point inside the sphere): I/d²
    disc_m2 = np.pi * light.radius_m**2
    scale = np.where(solid_angle > 0, solid_angle / max(disc_m2, 1e-300), 1.0 / d2)
    value = np.asarray(intensity_w_sr, np.float64)[:, None] * scale
    if mask is not None:
        value = value * mask(-(light.direction @ direction))
    return IncidentLight(direction.astype(np.float32), distance.astype(np.float32), value.astype(np.float32))


class SpotSource:
    """Spot light: the point intensity I = P·colour/(4π) W/sr inside the cone, times the smoothstep blend.

    Photon directions are drawn in proportion to that intensity (uniform in the cone, kept with probability
    ``mask``), so every photon carries the same power, the spot's flux."""

    def __init__(self, light: SpotLight):
        self.light = light
        self.intensity_w_sr = light.power_w * light.color / (4.0 * np.pi)
        self.cos_half = float(np.cos(min(light.cone_angle_rad, np.pi) / 2.0))
        self.mean_mask = self._mean_mask()
        self.flux_w = self.intensity_w_sr * TWO_PI * (1.0 - self.cos_half) * self.mean_mask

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
        # blend ≤ 1 (Blender's range): the full smoothstep ramp (mean ½ over its width), then 1 up to the axis
        return (width * 0.5 + (span - width)) / span

    def _directions(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """``n`` unit directions with density ∝ ``mask`` in the cone: uniform cone samples, each kept with
        probability ``mask`` (rejection), drawn in rounds until ``n`` are kept."""
        axis = self.light.direction
        kept, have = [], 0
        while have < n:
            draw = int((n - have) / self.mean_mask * 1.1) + 16
            u = uniform(rng, 3, draw)
            d = square_to_uniform_cone(axis, self.cos_half, u[0], u[1])
            accepted = d[:, u[2] < self.mask(axis.astype(np.float32) @ d)]
            kept.append(accepted)
            have += accepted.shape[1]
        return np.concatenate(kept, axis=1)[:, :n]

    def sample_emission(self, n: int, rng: np.random.Generator) -> EmittedPhotons:
        direction = self._directions(n, rng)
        u = uniform(rng, 2, n)
        origin = _sphere_surface_origins(self.light.position, self.light.radius_m, direction, u[0], u[1])
        return EmittedPhotons(origin, direction, _constant(self.flux_w, n))

    def sample_incident(self, points: np.ndarray, normals: np.ndarray, u: np.ndarray) -> IncidentLight:
        """The point (or sphere) light's incident light times the spot mask of the direction it arrives from."""
        return _point_incident(self.light, self.intensity_w_sr, points, u, self.mask)


class AreaSource:
    """Area light: flux Φ = P·colour W from a uniform, cosine-distributed (Lambertian) one-sided shape."""

    def __init__(self, light: AreaLight):
        self.light = light
        self.flux_w = light.power_w * light.color

    def sample_emission(self, n: int, rng: np.random.Generator) -> EmittedPhotons:
        light = self.light
        u = uniform(rng, 4, n)
        if light.shape in ("DISK", "ELLIPSE"):
            x, y = square_to_uniform_disk(u[0], u[1])
            x, y = 0.5 * x, 0.5 * y
        else:
            x, y = u[0] - 0.5, u[1] - 0.5
        axis_x = (light.axis_x * light.size_x_m).astype(np.float32)[:, None]
        axis_y = (light.axis_y * light.size_y_m).astype(np.float32)[:, None]
        origin = light.position.astype(np.float32)[:, None] + x * axis_x + y * axis_y
        direction = square_to_cosine_hemisphere(light.normal, u[2], u[3])
        return EmittedPhotons(origin, direction, _constant(self.flux_w, n))

    def sample_incident(self, points: np.ndarray, normals: np.ndarray, u: np.ndarray) -> IncidentLight:
        """A square or rectangle: one of its two triangles picked by u[0] (rescaled), then
        ``_triangle_incident`` (value L·Ω·2). A disk or ellipse: a point uniform on it (pdf 1/A), value
        L·A·cos θ_light / r². Zero behind the light."""
        light = self.light
        radiance = self.flux_w / (np.pi * light.area_m2)
        half_x = 0.5 * light.size_x_m * light.axis_x
        half_y = 0.5 * light.size_y_m * light.axis_y
        if light.shape not in ("DISK", "ELLIPSE"):
            n = points.shape[1]
            half, u0 = pick_rescaled(np.array([0.5, 0.5]), u[0])
            second = half == 1
            rectangle = [light.position + sx * half_x + sy * half_y for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
            corners = np.empty((3, 3, n))
            for k, (first, other) in enumerate(((0, 0), (1, 2), (2, 3))):  # triangles (0, 1, 2) and (0, 2, 3)
                corners[k] = np.where(second, rectangle[other][:, None], rectangle[first][:, None])
            normal = np.repeat(light.normal[:, None], n, axis=1)
            direction, distance, scale = _triangle_incident(points, corners, normal,
                                                            np.full(n, 0.5 * light.area_m2), u0, u[1])
            value = radiance[:, None] * (2.0 * scale)
        else:
            x, y = square_to_uniform_disk(u[0], u[1])
            target = light.position[:, None] + x * half_x[:, None] + y * half_y[:, None]
            direction, distance, d2 = _towards(points, target)
            cos_light = np.maximum(-(light.normal @ direction), 0.0)
            value = radiance[:, None] * (light.area_m2 * cos_light / d2)
        return IncidentLight(direction.astype(np.float32), distance.astype(np.float32), value.astype(np.float32))


class SunSource:
    """Sun: parallel photons (within the sun's angular radius) through a rectangle perpendicular to each photon's
    direction that covers the scene's bounding box: flux E·colour·A W through a rectangle of area A."""

    def __init__(self, light: SunLight, centre: np.ndarray, half_extent: np.ndarray):
        self.light = light
        self.centre = centre
        self.half_extent = half_extent
        self.cos_half = float(np.cos(light.angle_rad / 2.0))
        self.irradiance = light.irradiance_w_m2 * light.color
        self.flux_w = self.irradiance * _mean_shadow_area(centre, half_extent, light.direction[:, None])

    def sample_emission(self, n: int, rng: np.random.Generator) -> EmittedPhotons:
        u = uniform(rng, 4, n)
        if self.cos_half < 1.0:
            direction = square_to_uniform_cone(self.light.direction, self.cos_half, u[0], u[1])
            origin, area = _box_shadow(direction, self.centre, self.half_extent, u[2], u[3])
        else:  # one direction: one rectangle
            axis = self.light.direction.astype(np.float32)[:, None]
            origin, area = _box_shadow(axis, self.centre, self.half_extent, u[2], u[3])
            direction, area = np.repeat(axis, n, axis=1), np.repeat(area, n)
        return EmittedPhotons(origin, direction, self.irradiance.astype(np.float32)[:, None] * area)

    def sample_incident(self, points: np.ndarray, normals: np.ndarray, u: np.ndarray) -> IncidentLight:
        """Directions uniform in the sun's disc (or its one direction), each bringing the full irradiance E."""
        n = points.shape[1]
        towards = -self.light.direction
        if self.cos_half < 1.0:
            direction = square_to_uniform_cone(towards, self.cos_half, u[0].astype(np.float32),
                                               u[1].astype(np.float32))
        else:
            direction = np.repeat(towards.astype(np.float32)[:, None], n, axis=1)
        return IncidentLight(direction, np.full(n, np.inf, np.float32), _constant(self.irradiance, n))


class WorldSource:
    """Uniform background of radiance L W/(m²·sr): photons from uniformly random directions ω through a
    rectangle perpendicular to ω that covers the scene's bounding box; flux estimate L·4π·A(ω) W."""

    def __init__(self, radiance: np.ndarray, centre: np.ndarray, half_extent: np.ndarray):
        self.radiance = radiance
        self.centre = centre
        self.half_extent = half_extent
        # mean rectangle area over a fixed set of directions: only used to share photons between the lights
        u = np.random.default_rng(0).random((2, 4096), dtype=np.float32)
        directions = square_to_uniform_sphere(u[0], u[1])
        self.flux_w = radiance * 4.0 * np.pi * _mean_shadow_area(centre, half_extent, directions)

    def sample_emission(self, n: int, rng: np.random.Generator) -> EmittedPhotons:
        u = uniform(rng, 4, n)
        direction = square_to_uniform_sphere(u[0], u[1])
        origin, area = _box_shadow(direction, self.centre, self.half_extent, u[2], u[3])
        return EmittedPhotons(origin, direction, (self.radiance * 4.0 * np.pi).astype(np.float32)[:, None] * area)

    def sample_incident(self, points: np.ndarray, normals: np.ndarray, u: np.ndarray) -> IncidentLight:
        """Cosine-distributed directions about each normal (pdf cos θ/π): value L·π/cos θ, so that value·cos θ
        is πL for every ray that escapes."""
        direction = square_to_cosine_hemisphere(np.asarray(normals, np.float64), u[0], u[1])
        direction /= np.sqrt(dot(direction, direction))
        cos = np.maximum(dot(direction, normals), 1e-6)
        value = (np.pi * self.radiance)[:, None] / cos
        return IncidentLight(direction.astype(np.float32), np.full(points.shape[1], np.inf, np.float32),
                             value.astype(np.float32), background=True)


class EmissiveTriangles:
    """All front faces with emitted radiance L W/(m²·sr): flux π·A·L each, Lambertian; one triangle is picked in
    proportion to A·mean(L)."""

    def __init__(self, corners: np.ndarray, radiance: np.ndarray, offset_m: float):
        """``corners``: (E, 3, 3) emissive triangles in metres; ``radiance``: (E, 3); ``offset_m``: how far
        origins are lifted off the surface so the first ray does not hit its own triangle."""
        e1 = corners[:, 1] - corners[:, 0]
        e2 = corners[:, 2] - corners[:, 0]
        cross = np.cross(e1, e2)
        area = 0.5 * np.linalg.norm(cross, axis=1)
        normal = cross / np.maximum(2.0 * area, 1e-30)[:, None]
        weight = area * radiance.mean(axis=1)
        self.choice = AliasTable(weight)
        self.corners, self.normal, self.area, self.radiance = corners, normal, area, radiance
        self.corner_rows = np.ascontiguousarray(corners.transpose(1, 2, 0))  # (corner, xyz, E), for gathers
        self.normal_rows = np.ascontiguousarray(normal.T)
        self.flux_w = np.pi * (area[:, None] * radiance).sum(axis=0)
        power = np.pi * float(weight.sum()) * radiance / radiance.mean(axis=1, keepdims=True)  # π·A·L / p, W
        # one column per triangle: lifted first corner, edges, normal, photon power
        self.table = np.concatenate([corners[:, 0] + normal * offset_m, e1, e2, normal, power],
                                    axis=1).T.astype(np.float32, order="C")

    def sample_emission(self, n: int, rng: np.random.Generator) -> EmittedPhotons:
        tri = self.choice.sample(rng, n)
        col = np.take(self.table, tri, axis=1, mode="clip")  # contiguous rows: strided arithmetic is 5-10x slower
        u = uniform(rng, 4, n)
        b1, b2 = square_to_uniform_triangle(u[0], u[1])
        origin = col[0:3] + b1 * col[3:6] + b2 * col[6:9]
        direction = square_to_uniform_sphere(u[2], u[3])
        direction += col[9:12]
        return EmittedPhotons(origin, direction, col[12:15])

    def sample_incident(self, points: np.ndarray, normals: np.ndarray, u: np.ndarray) -> IncidentLight:
        """A triangle picked with probability p ∝ A·mean(L) by inverting the cumulative distribution with u[0]
        (rescaled within the pick, so the samples stay as spread as ``u``), then ``_triangle_incident``: value
        L·Ω/p, zero behind its front face."""
        tri, u0 = pick_rescaled(self.choice.pmf, u[0])
        corners = np.take(self.corner_rows, tri, axis=2)
        direction, distance, scale = _triangle_incident(points, corners, np.take(self.normal_rows, tri, axis=1),
                                                        self.area[tri], u0, u[1])
        value = self.radiance[tri].T * (scale / self.choice.pmf[tri])
        return IncidentLight(direction.astype(np.float32), distance.astype(np.float32), value.astype(np.float32))


def _triangle_incident(points: np.ndarray, corners: np.ndarray, normal: np.ndarray, area_m2: np.ndarray,
                       u0: np.ndarray, u1: np.ndarray):
    """Light from one-sided Lambertian triangles (``corners`` (3 corners, 3, n) m, front ``normal`` (3, n),
    ``area_m2`` (n,)) at ``points`` (3, n): a direction uniform in the solid angle Ω the triangle subtends
    (``square_to_spherical_triangle``: no variance from its distance or tilt, which dominates close to a lamp),
    or, where Ω is outside ``SOLID_ANGLE_SAMPLED_SR``, towards a point uniform on its area. Returns the unit
    directions (3, n), the distances to the triangle (n,) m and the irradiance per unit radiance on a facing
    surface (n,) sr: Ω, or cos θ_light · A / r² for area samples; distance and irradiance 0 behind the front
    face."""
    p = np.asarray(points, np.float64)
    u1 = np.asarray(u1, np.float64)
    in_front = dot(p - corners[0], normal) > 0
    a, b, c = (normalized(corner - p) for corner in corners)
    products = spherical_triangle_products(a, b, c)
    solid_angle = spherical_triangle_solid_angle(a, b, c, products)
    by_angle = (solid_angle > SOLID_ANGLE_SAMPLED_SR[0]) & (solid_angle < SOLID_ANGLE_SAMPLED_SR[1])
    with np.errstate(invalid="ignore", divide="ignore"):  # the others are replaced below
        direction = square_to_spherical_triangle(a, b, c, u0, u1, products, solid_angle)
        distance = dot(corners[0] - p, normal) / np.minimum(dot(direction, normal), -1e-300)
    scale = solid_angle
    k = np.flatnonzero(in_front & ~by_angle)  # the points behind get 0 whatever their direction
    if len(k):
        b1, b2 = square_to_uniform_triangle(u0[k], u1[k])
        c0 = corners[0][:, k]
        target = c0 + b1 * (corners[1][:, k] - c0) + b2 * (corners[2][:, k] - c0)
        direction[:, k], distance[k], d2 = _towards(p[:, k], target)
        cos_light = np.maximum(-dot(normal[:, k], direction[:, k]), 0.0)
        scale[k] = cos_light / d2 * area_m2[k]
    return direction, distance * in_front, scale * in_front  # (behind: no distance of meaning)


SOLID_ANGLE_SAMPLED_SR = (1e-5, 6.0)
"""Solid angles (sr) of a light's triangle seen from a point within which its incident light is sampled by
solid angle: a smaller one (far, tiny) has little variance from area sampling, and the spherical warp loses
precision on it; a larger one nearly touches the point."""


def emits(source) -> bool:
    """Whether a light source (one with ``flux_w``) sends out any power."""
    return float(np.mean(source.flux_w)) > 0.0


class LightSet:
    """All light sources of a scene.

    Photons are drawn from a source with probability ∝ its mean RGB flux, and each photon's power is divided by
    that probability. Incident light is sampled in strata: every distant source (a sun, the world) at every point,
    since each lights most of a scene at once and a pick between them would put the pick's noise into every
    texel, and one local source (point, spot, area, the emissive triangles) per point, picked ∝ flux."""

    def __init__(self, sources: list):
        self.sources = [s for s in sources if emits(s)]
        if not self.sources:
            raise ValueError("the scene emits no light: add a light, an emissive material or a world colour")
        flux = np.array([float(np.mean(s.flux_w)) for s in self.sources])
        self.pmf = flux / flux.sum()
        self.distant = [s for s in self.sources if isinstance(s, (SunSource, WorldSource))]
        self.local = [s for s in self.sources if not isinstance(s, (SunSource, WorldSource))]
        local_flux = np.array([float(np.mean(s.flux_w)) for s in self.local])
        self.local_pmf = local_flux / local_flux.sum() if len(self.local) else local_flux

    def sample_emission(self, n: int, rng: np.random.Generator) -> EmittedPhotons:
        """``n`` photons; each one's ``power`` is its flux estimate divided by its source's probability (W)."""
        if len(self.sources) == 1:  # the probability is 1
            return self.sources[0].sample_emission(n, rng)
        counts = rng.multinomial(n, self.pmf)
        parts = [s.sample_emission(int(k), rng) for s, k in zip(self.sources, counts) if k > 0]
        power = np.concatenate([p.power for p in parts], axis=1)
        power *= np.concatenate([np.full(k, 1.0 / p, np.float32) for p, k in zip(self.pmf, counts) if k > 0])
        return EmittedPhotons(np.concatenate([p.origin for p in parts], axis=1),
                              np.concatenate([p.direction for p in parts], axis=1), power)

    def sample_incident(self, points: np.ndarray, normals: np.ndarray, u: np.ndarray) -> list[IncidentLight]:
        """Light samples at each point (``points``, ``normals`` (3, n)) from the point's sample ``u`` (2, n) in
        [0, 1)²: one ``IncidentLight`` per distant source, and one for the local sources, picked with their
        probability by inverting the cumulative distribution with u[0] (rescaled within the pick, so the samples
        stay as spread as ``u``) and divided by it. The samples' values add up to the irradiance estimate."""
        samples = [source.sample_incident(points, normals, u) for source in self.distant]
        if not self.local:
            return samples
        if len(self.local) == 1:
            return samples + [self.local[0].sample_incident(points, normals, u)]
        n = points.shape[1]
        which, u0 = pick_rescaled(self.local_pmf, u[0])
        picked = np.vstack([u0, u[1]])
        direction = np.zeros((3, n), np.float32)
        distance = np.zeros(n, np.float32)
        value = np.zeros((3, n), np.float32)
        for k, source in enumerate(self.local):
            at = np.flatnonzero(which == k)
            if len(at) == 0:
                continue
            part = source.sample_incident(points[:, at], normals[:, at], picked[:, at].astype(u.dtype))
            direction[:, at], distance[at] = part.direction, part.distance
            value[:, at] = part.value / np.float32(self.local_pmf[k])
        return samples + [IncidentLight(direction, distance, value)]


def scene_bounds(objects) -> tuple[np.ndarray, np.ndarray]:
    """Centre (3,) and half extents (3,) of the axis-aligned bounding box of the objects' triangles, in metres,
    slightly enlarged (and at least 1 mm thick, so flat scenes still cast a shadow). Vertices that no triangle
    uses (loose ones, often far away in imported meshes) are left out: they would widen the surface offset."""
    points = np.concatenate([o.positions[o.triangles].reshape(-1, 3) for o in objects]).astype(np.float64)
    lo, hi = points.min(axis=0), points.max(axis=0)
    half = 0.5 * (hi - lo)
    return 0.5 * (lo + hi), half * 1.01 + max(1e-3, 1e-4 * float(half.max()))


_SOURCE_KINDS = {PointLight: PointSource, SpotLight: SpotSource, AreaLight: AreaSource}


@dataclass(frozen=True)
class SceneLights:
    """What emits light in a scene, in a form that travels to worker processes: the light records, the emissive
    front faces ``emissive_corners`` (E, 3, 3) m with radiance ``emissive_radiance`` (E, 3) W/(m²·sr), the world
    radiance (3,), and the scene's bounding box (which sun and world photons must cover) as ``centre`` and
    ``half_extent`` in metres."""

    lights: tuple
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
    def from_scene(cls, scene: Scene) -> "SceneLights":
        corners, radiance = [np.zeros((0, 3, 3))], [np.zeros((0, 3))]
        for obj in scene.objects:
            emissive = np.flatnonzero(obj.emission.max(axis=1) > 0)
            back = emissive[obj.emission_two_sided[emissive]]  # their back faces: the same triangles, flipped
            for faces, order in ((emissive, slice(None)), (back, slice(None, None, -1))):
                corners.append(obj.positions[obj.triangles[faces][:, order]].astype(np.float64))
                radiance.append(obj.emission[faces].astype(np.float64))
        centre, half_extent = scene_bounds(scene.objects)
        return cls(tuple(scene.lights), np.concatenate(corners), np.concatenate(radiance),
                   np.asarray(scene.world_radiance, dtype=np.float64), centre, half_extent)

    def light_set(self, surface_offset_m: float, world: bool = True) -> LightSet | None:
        """A ``LightSet`` over all sources, the world among them when ``world``; emissive-triangle photons start
        ``surface_offset_m`` off the face. None where ``world`` is false and the world is the only source."""
        sources = []
        for light in self.lights:
            if isinstance(light, SunLight):
                sources.append(SunSource(light, self.centre, self.half_extent))
            elif type(light) in _SOURCE_KINDS:
                sources.append(_SOURCE_KINDS[type(light)](light))
            else:
                raise TypeError(f"unknown light type {type(light).__name__}")
        if len(self.emissive_corners):
            sources.append(EmissiveTriangles(self.emissive_corners, self.emissive_radiance, surface_offset_m))
        if world and np.max(self.world_radiance) > 0:
            sources.append(WorldSource(self.world_radiance, self.centre, self.half_extent))
        if not world and not any(emits(s) for s in sources):
            return None
        return LightSet(sources)
