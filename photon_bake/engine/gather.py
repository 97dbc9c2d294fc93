"""The two gathering passes, per texel sample point (``texel_samples``), against one Embree scene per process.

* **direct**: ``light_samples_per_point`` light samples per point (``LightSet.sample_incident``: each one per
  distant source, one for the local ones) and their shadow rays (Embree's occlusion query): E_d(x) = mean over
  points and their samples of the sum of value · cos θ · visible, the irradiance from the lights at the front
  face, W/m², kept in two parts: from the world, and from the other lights.
* **final gather**: ``FINAL_RAYS_PER_POINT`` cosine-distributed rays per point; a ray that hits the front face of a
  surface y adds ρ(y)·E(y), where E = E_d + E_i is the irradiance already known there (E_i: the photons'
  indirect light, as ``photon_density`` estimates it), and a ray that leaves the scene adds π·L, the world's
  radiance L, so E_g(x) = mean over rays of π·L_in estimates ∫ L_in cos θ dω: the indirect irradiance plus the
  world's direct light (L_o(y) = ρ(y)·E(y)/π). A ray that hits a back face adds ρ(y)·E_b(y), the irradiance on
  that side of y's triangle as the photons found it (faces reflect on both sides, as Cycles renders them; a
  back face has no lightmap, so its light is one value per triangle: ``photon_density.triangle_irradiance``).
  The final gather has several times the direct pass's rays per texel, and a point indoors sees the sky through
  windows along only a few of them, so the shown map takes the world's light from here and the other lights'
  from the direct pass; the lookups E(y) hold both. A lookup is a mean over y's texel (E_d) or over a window of
  texels around it (E_i), not the light at y itself, which differs where a ray lands close to its origin, in
  the corner of a concave edge, so a front-face hit closer than ``NEAR_TEXELS`` texels of y's map estimates E(y) at y
  instead: one light sample set of the lights but the world, and one more cosine ray that adds its own hit's
  lookup (or π·L where it leaves the scene) — Jensen's secondary gathering for short rays.

Both passes shade about each point's interpolated shading normal (``TexelPoints.shading``: smooth shading and
custom normals, as Cycles bakes them), so a smooth low-poly object's map is smooth rather than faceted: θ is the
angle to the shading normal, and a direction below the face's geometric plane adds nothing (Cycles' rule for a
diffuse surface; such a ray would enter the object). The photons deposit the irradiance about the shading
normal as well (``PhotonTracer._shade``), so the lookups E(y) and the ``DIRECT`` and ``NONE`` modes' photon
light are smooth too.

The direct pass also finds the points buried in geometry (under a box standing on the floor, inside a wall that
meets it): each point casts four rays along the surface, at a random angle, ``PROBE_TEXELS`` texels long, and is
buried when one of them hits a back face (Godot's unocclude rays and Unity's backface test do the same). A point
whose probes met a surface is also tested against its texel's centre: a texel wider than a wall is thick
straddles it, so a point with a wall (geometry that blocks the way both just off the surface and a texel above it)
between it and the centre belongs to another room (the sunlit ground outside
a dark room) and is left out too (``_separated``). Excluded points are left out of the direct light, and the
share of a texel's weight that is kept is its open fraction f.
The final gather probes its points the same way where the direct pass found a texel partly buried (f < 1) and
leaves the buried ones out too: a point outside a wall that meets the floor would otherwise see the sky or the
sunlit outside. The photons' indirect light is divided by the open part of the texel's area. Both passes add, per
texel, ``weight · value`` and the weight of the points that count, the direct pass also the weights of the open
and of all probed points and the weighted world part, to a ``FluxTally`` of ``CHANNELS[kind]`` channels, with
what the texel's variance and the denoiser's guides need (see ``CHANNELS``).
``PHOTON_BAKE_KEEP_BURIED=1`` in the environment treats every point as open,
``PHOTON_BAKE_JOIN_ALL_POINTS=1`` keeps the points beyond a wall from their texel's centre, and
``PHOTON_BAKE_LOOK_UP_CLOSE_HITS=1`` looks up the light at every final-gather hit (switches for tests that show
the rules' effect).
"""

from __future__ import annotations

import os

import numpy as np

from . import plan as columns
from .lights import SceneLights
from .plan import TracePlan, hit_texels
from .sampling import dot, orthonormal_basis, random_generator, square_to_cosine_hemisphere, uniform
from .scene import PointLight, SpotLight, SunLight
from .tally import FluxTally
from .texel_centres import separated
from .texel_samples import TexelSampler

PASSES = ("direct", "final", "probe")
"""The gathering passes: the direct pass, the final gather, and the lit-side probe (``lit_side``), which takes
both at once on the few points of the regions the photons left undecided: each point's light samples of the
lights but the world, and its gather rays over the photons' lookups, which bring the world's light."""
_STREAM_BASE = {"direct": 1 << 40, "final": 2 << 40, "probe": 3 << 40}  # random streams apart from the photons'
_FAR_M = 1e30  # "unblocked to infinity" for the occlusion query
RGB, WEIGHT, OPEN, PROBED, WORLD_RGB = slice(0, 3), 3, 4, 5, slice(6, 9)
SPREAD, SPREAD_ALL, POSITION, SHADING, SQUARES = 9, 10, slice(11, 14), slice(14, 17), 17
"""Tally channels: the weighted RGB value (the direct pass: from the lights but the world), the weight of the
points that count, the weights of the open points (direct pass) and of all probed points (the final gather: of
all its points), and the direct pass's weighted RGB from the world. For the texel's variance: Σ w² · v over its
points, v the variance of a point's mean luminance (Y = mean of the RGB value) from the spread of its own
samples (``SPREAD``; the direct pass's ``SPREAD_ALL`` of the value with the world's light added, which the
``DIRECT`` mode shows): the variance of the texel's weighted mean is that over (Σ w)² (``point_variance``). The
direct pass's guides for the denoiser: the weighted sums of the points' positions (m) and of their shading
normals; and Σ w · Y² of the points' values (``SQUARES``), how much the points of a texel disagree
(``texel_light.resampled_texels``). The final gather has no world part, ``SPREAD_ALL``, guides or squares."""
CHANNELS = {"direct": 18, "final": 10, "probe": 10}
"""Tally channels of each pass (the final gather's stop before ``SPREAD_ALL``: 56 bytes a texel less per
process)."""
PROBE_TEXELS = 1.5
"""Length of the buried-point probes along the surface, in texels of the point's map."""
MIN_OPEN_FRACTION = 0.1
"""A texel with less of its surface open (not buried in other geometry) holds no trusted value: it is filled by
dilation from its neighbours, and the final gather leaves its points out (``is_open``)."""


def is_open(open_fraction: np.ndarray) -> np.ndarray:
    """Whether texels with these open fractions hold trusted values (at least ``MIN_OPEN_FRACTION``). An open
    fraction is a ratio of float32 sums, so one point of ten open reads 0.1 or 0.09999999 as the sums' order
    has it (the local pool and a cluster add in different orders): the comparison allows for that rounding, or
    the texel, and with it the random numbers of every later point of its chunk in the final gather, would
    depend on the order."""
    return open_fraction >= MIN_OPEN_FRACTION - 1e-6

FINAL_RAYS_PER_POINT = 8
"""Gather rays per final-gather sample point. Making a point (its position, texel and sample numbers) costs
several rays' worth of work, and the final gather's light varies slowly over a texel, so it casts eight rays from
each point, consecutive terms of its texel's sequence. Cornell box, 128 rays per texel, lookups of a uniform
irradiance, noise between two seeds and CPU seconds of the pass in one process: 4 rays per point 2.56 %, 3.4 s;
8: 2.25 %, 2.9 s; 16: 2.18 %, 3.1 s; 32: 2.35 %, 2.8 s (8 keeps 16 points per texel at the default samples)."""

NEAR_TEXELS = 10.0
"""A final-gather ray that hits a front face closer than this many texels of the hit's map estimates the light
there anew (``TexelGatherer._irradiance_at``) rather than looking it up."""

LIGHT_SAMPLES_PER_POINT = 4
"""Light samples per direct-pass point where every light has extent (``light_samples_per_point``). A point and
its four buried-point probes cost about as much as a light sample and its shadow ray, and a point's four samples
are consecutive terms of its texel's sequence, spread over the light, so in a penumbra they resolve its share of
the light better than four points with one sample each. Cornell box, 32 samples per texel, direct noise between
four seeds relative to the pass's mean, and CPU seconds of the pass in one process: one sample per point 4.17 %,
4.04 s; two 4.01 %, 3.19 s; four 3.61 %, 2.47 s; eight 3.47 %, 2.15 s (four keeps eight points per texel for the
open fraction)."""


LIGHT_SAMPLE_BATCH = 8192
"""Points whose light samples are drawn at once: the float64 light warps' dozens of temporaries then stay in the
cache (Cornell box direct pass in one process, CPU: a whole chunk of 65,536 points at once 2.50 s, 16,384 at a
time 1.94 s, 8,192 1.84 s)."""


def light_samples_per_point(lights: SceneLights) -> int:
    """Light samples per direct-pass point: ``LIGHT_SAMPLES_PER_POINT``, or 1 in a scene with a sun or a point or
    spot light of no radius, whose shadow edges are sharp: there the points' positions resolve them, and a
    point's further samples of such a light would repeat its first."""
    sharp = any(isinstance(light, SunLight) or (isinstance(light, (PointLight, SpotLight)) and light.radius_m <= 0)
                for light in lights.lights)
    return 1 if sharp else LIGHT_SAMPLES_PER_POINT


MIN_POINTS_PER_TEXEL = 4
"""Points per texel a pass keeps before it takes several samples from each: with fewer, the slivers of triangles
at a chart's edge get no point, and such a texel shows the photons' lookups instead of the final gather
(Cornell box, texels with direct-pass points but no final-gather point: 91 of 80,083 at 4 points per texel,
2,017 at 2)."""


def samples_per_point(kind: str, samples: int, lights: SceneLights) -> int:
    """Samples per point of the pass ``kind`` (light samples: direct; gather rays: final; both: probe) for ``samples`` per
    texel in a scene with ``lights``: as many as the pass takes, but no more than leave ``MIN_POINTS_PER_TEXEL``
    points per texel."""
    most = light_samples_per_point(lights) if kind == "direct" else FINAL_RAYS_PER_POINT
    return max(1, min(most, samples // MIN_POINTS_PER_TEXEL))


def points_per_texel(kind: str, samples: int, lights: SceneLights) -> int:
    """Sample points per texel of the pass ``kind`` for ``samples`` samples per texel in a scene with ``lights``."""
    return max(1, -(-samples // samples_per_point(kind, samples, lights)))


def point_variance(squares: np.ndarray, mean: np.ndarray, samples: int) -> np.ndarray:
    """(n,) the variance of each point's mean of ``samples`` values from their sum of squares ``squares`` (n,)
    and their ``mean`` (n,): s²/m with s² = (Σ y² − m·ȳ²)/(m − 1). It holds the noise of the point's samples only,
    not how the light varies over the texel, which its stratified points average out, so a texel's variance
    does not grow with its size. The samples of a point are stratified too (consecutive terms of an R2 sequence),
    so it overstates their mean's variance a little. With one sample per point (every light sharp: a sun, or a
    point or spot light of no radius, whose direction is fixed) there is no spread to measure and the variance is
    0: the denoiser leaves such light as it is (it could only be noise where several lights share the samples)."""
    if samples < 2:
        return np.zeros(len(squares))
    return np.maximum(squares / samples - mean * mean, 0.0) / (samples - 1)


class TexelGatherer:
    """Runs one gathering pass (``kind``: one of ``PASSES``) on chunks of a plan's texel sample points.

    ``irradiance``: (texel_count + 1, 3) W/m² E = E_d + E_i per texel, optionally followed by (T, 3) the
    irradiance on each triangle's back face, and ``open_fraction`` (texel_count + 1,) each texel's open share as
    the direct pass found it, for the final gather."""

    def __init__(self, plan: TracePlan, kind: str, per_texel: int, irradiance: np.ndarray | None = None,
                 open_fraction: np.ndarray | None = None):
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        self.plan, self.kind = plan, kind
        self.channels = CHANNELS[kind]
        self.embree = rtcore_scene.EmbreeScene()
        TriangleMesh(self.embree, np.ascontiguousarray(plan.corners, dtype=np.float32))
        self.sampler = TexelSampler(plan, points_per_texel(kind, per_texel, plan.lights),
                                    samples_per_point(kind, per_texel, plan.lights))
        # the final gather's estimates at close hits sample the lights but the world, whose light its rays bring
        gathers = kind in ("final", "probe")
        self.local_lights = plan.lights.light_set(plan.surface_offset_m, world=False) if gathers else None
        self.lights = plan.lights.light_set(plan.surface_offset_m) if kind == "direct" else self.local_lights
        # E per texel as (3, T + 1) float32 rows: the lookups gather three contiguous rows
        self.irradiance = None if irradiance is None else np.ascontiguousarray(np.asarray(irradiance).T, np.float32)
        # lookups that go on past the texels hold each triangle's back-face irradiance, table row r at texel_count + r
        has_back = self.irradiance is not None and self.irradiance.shape[1] > plan.texel_count + 1
        self.back_row = plan.texel_count if has_back else None
        self.open_fraction = open_fraction
        world = np.pi * np.asarray(plan.lights.world_radiance, np.float64)
        self.world_irradiance = world if gathers and world.max() > 0 else None  # π·L, W/m²
        self.uncovered = ~plan.covered
        self.keep_buried = os.environ.get("PHOTON_BAKE_KEEP_BURIED") == "1"
        self.join_all = os.environ.get("PHOTON_BAKE_JOIN_ALL_POINTS") == "1"
        self.map_rows = self.sampler.table_rows[columns.MAP].view(np.int32)
        self.regathers = os.environ.get("PHOTON_BAKE_LOOK_UP_CLOSE_HITS") != "1"
        # per table row, the squared distance (m²) under which a final-gather hit is close: NEAR_TEXELS texels
        self.near2_m2 = np.divide(NEAR_TEXELS**2, plan.sample_density, out=np.zeros(len(plan.sample_density)),
                                  where=plan.sample_density > 0).astype(np.float32)
        self.rays = 0

    def run_chunk(self, chunk: int, tally: FluxTally) -> int:
        """Gather the points of chunk ``chunk`` (random stream (seed, base + chunk)) into ``tally``; returns the
        number of rays cast."""
        rng = random_generator(self.plan.rules.seed, _STREAM_BASE[self.kind] + chunk)
        points = self.sampler.points(chunk)
        if self.kind == "final":  # masked texels are filled from their neighbours: their points would cast in vain
            points = points.subset(np.flatnonzero(is_open(self.open_fraction[points.texel])))
        n = len(points.weight)
        if n == 0:
            return 0
        weighted = np.zeros((self.channels, n))
        if self.kind == "direct":
            counted = points.weight * ~self._excluded(points, np.arange(n), rng)
            value, world, spread, spread_all = self._direct(points)
            weighted[OPEN], weighted[PROBED] = counted, points.weight
            weighted[WORLD_RGB] = world * counted
            weighted[SPREAD_ALL] = spread_all * counted ** 2
            weighted[POSITION] = points.position * counted
            weighted[SHADING] = points.shading * counted
            weighted[SQUARES] = value.mean(axis=0) ** 2 * counted
        elif self.kind == "probe":
            counted = points.weight * ~self._excluded(points, np.arange(n), rng)
            lights, _, spread_lights, _ = self._direct(points)
            gathered, spread_gathered = self._final(points, rng)
            value, spread = lights + gathered, spread_lights + spread_gathered
            weighted[OPEN], weighted[PROBED] = counted, points.weight
        else:  # probe only the points of texels the direct pass found partly buried
            probe = np.flatnonzero(self.open_fraction[points.texel] < 1.0)
            counted = points.weight.copy()
            counted[probe[self._excluded(points, probe, rng)]] = 0.0
            value, spread = self._final(points, rng)
            weighted[PROBED] = points.weight
        weighted[RGB] = value * counted
        weighted[WEIGHT] = counted
        weighted[SPREAD] = spread * counted ** 2
        tally.add_clustered(points.texel, weighted)
        rays, self.rays = self.rays, 0
        return rays

    def _intersect(self, position: np.ndarray, direction: np.ndarray, far: np.ndarray | None = None) -> dict:
        """Embree's closest hits of rays from ``position`` along ``direction`` (both (3, n) float32; unit vectors
        when ``far`` (n,) metres is given, else of any length), with ``rows`` (the hit triangles' table rows, 0 for
        misses) and ``front`` / ``back`` (which side of a triangle was hit: the sign of the direction against
        Embree's geometric normal, which points along the plan's ``NORMAL``) added."""
        hit = self.embree.run(position.T, direction.T, output=1,
                              dists=None if far is None else np.asarray(far, np.float32))
        self.rays += position.shape[1]
        rows = np.add(hit["primID"], 1, dtype=np.intp)
        facing = dot(direction, hit["Ng"].T)
        hit["rows"] = rows
        hit["front"] = (rows > 0) & (facing < 0)
        hit["back"] = (rows > 0) & (facing >= 0)
        return hit

    def _excluded(self, points, which: np.ndarray, rng) -> np.ndarray:
        """(len(which),) whether each of the points ``which`` is left out of its texel: buried in geometry (one of
        four rays along its surface, at a random angle and ``PROBE_TEXELS`` texels of its map long, hits a back
        face), or, where one of those rays met any surface, on the other side of a wall from its texel's centre
        (``_separated``)."""
        n = len(which)
        if self.keep_buried or n == 0:
            return np.zeros(n, bool)
        position, normal = points.position[:, which], points.normal[:, which]
        e1, e2 = orthonormal_basis(normal)
        angle = uniform(rng, n) * np.float32(np.pi / 2)
        length = PROBE_TEXELS / np.sqrt(np.maximum(points.density[which], 1e-30))
        buried, touched = np.zeros(n, bool), np.zeros(n, bool)
        for quarter in range(4):
            phi = angle + quarter * (np.pi / 2)
            along = e1 * np.cos(phi) + e2 * np.sin(phi)
            hit = self._intersect(position, along, length)
            buried |= hit["back"]
            touched |= hit["rows"] > 0
        if not self.join_all:
            near = np.flatnonzero(touched & ~buried)
            buried[near] = self._separated(points, which[near])
        return buried

    def _separated(self, points, which: np.ndarray) -> np.ndarray:
        """(len(which),) whether geometry stands between each of the points ``which`` and its texel's centre
        (``texel_centres.separated``): a texel wider than a wall is thick straddles it, and its points beyond the
        wall belong to another room (the light-leak rule; Godot's unocclude pass and Bakery's sample adjustment
        do the like). A texel whose centre is buried (inside the wall) keeps no point and is filled by dilation
        from the darker of its neighbours (``dilate``)."""
        out, rays = separated(self.embree, self.map_rows, self.plan.centre_m, self.plan.surface_offset_m,
                              points.position[:, which], points.normal[:, which], points.texel[which],
                              1.0 / np.sqrt(np.maximum(points.density[which], 1e-30)))
        self.rays += rays
        return out

    def _direct(self, points) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """E_d per point (3, n) W/m², apart: from the world and from the other lights, each the mean over the
        point's samples of ``_light_sums``, and (n,) the variance of each point's mean luminance of the lights,
        and of the lights with the world (``point_variance``). The samples are taken one per point for
        ``LIGHT_SAMPLE_BATCH`` points at a time."""
        m, n = self.sampler.samples_per_point, points.position.shape[1]
        lights, world = np.zeros((3, n)), np.zeros((3, n))
        squares, squares_all = np.zeros(n), np.zeros(n)
        for j in range(m):
            sample, sample_world = np.zeros((3, n)), np.zeros((3, n))
            for first in range(0, n, LIGHT_SAMPLE_BATCH):
                part = slice(first, min(n, first + LIGHT_SAMPLE_BATCH))
                u = points.u[:, j * n:(j + 1) * n][:, part]
                self._light_sums(self.lights, points.position[:, part], points.shading[:, part],
                                 points.normal[:, part], u, sample[:, part], sample_world[:, part])
            lights += sample
            world += sample_world
            y = sample.mean(axis=0)
            squares += y * y
            squares_all += (y + sample_world.mean(axis=0)) ** 2
        lights, world = lights / m, world / m
        y = lights.mean(axis=0)
        return lights, world, point_variance(squares, y, m), point_variance(squares_all, y + world.mean(axis=0), m)

    def _light_sums(self, light_set, position, shading, normal, u, lights: np.ndarray,
                    world: np.ndarray | None = None) -> None:
        """Adds one light sample set per point (``LightSet.sample_incident`` from ``u`` (2, n)) to ``lights`` and
        ``world`` (3, n) W/m²: value · cos θ to the shading normal where the shadow ray is clear and the direction
        lies above the geometric ``normal``, into ``world`` for the world's samples (a ``light_set`` with the
        world needs ``world``)."""
        for incident in light_set.sample_incident(position, shading, u):
            cos = dot(incident.direction, shading)
            above = dot(incident.direction, normal) > 0
            value = incident.value
            lit = np.flatnonzero((cos > 0) & above & ((value[0] > 0) | (value[1] > 0) | (value[2] > 0)))
            if len(lit) == 0:
                continue
            reach = incident.distance[lit].astype(np.float64) - 2.0 * self.plan.surface_offset_m
            reach = np.where(np.isfinite(reach), np.maximum(reach, 0.0), _FAR_M).astype(np.float32)
            blocked = self.embree.run(position[:, lit].T, incident.direction[:, lit].T, dists=reach,
                                      query="OCCLUDED") != -1
            self.rays += len(lit)
            visible = lit[~blocked]
            into = world if incident.background else lights
            into[:, visible] += value[:, visible] * cos[visible]

    def _final(self, points, rng) -> np.ndarray:
        """The mean over each point's cosine rays (``FINAL_RAYS_PER_POINT``) of what ``_bounce`` finds along them,
        plus π·L for each ray that leaves the scene (the world's radiance L), (3, n) W/m², and (n,) the variance of
        its luminance (``point_variance``). The rays are cast one round of n (one per point) at a time, so a
        chunk's memory is that of n rays."""
        m, n = self.sampler.samples_per_point, points.position.shape[1]
        total = np.zeros((3, n), np.float32)  # ≤ m terms per point: float32 sums lose < 1e-6
        escaped = np.zeros(n, np.intp)
        squares = np.zeros(n)
        world_y = 0.0 if self.world_irradiance is None else float(self.world_irradiance.mean())
        for j in range(m):
            u = points.u[:, j * n:(j + 1) * n]
            value, left = self._bounce(points.position, points.shading, points.normal, u, rng, regather=True)
            total += value
            escaped += left
            squares += (value.mean(axis=0, dtype=np.float64) + world_y * left) ** 2
        mean = total / np.float64(m)
        if self.world_irradiance is not None:
            mean += self.world_irradiance[:, None] * (escaped / m)
        return mean, point_variance(squares, mean.mean(axis=0), m)

    def _bounce(self, position, shading, normal, u, rng, regather: bool) -> tuple[np.ndarray, np.ndarray]:
        """One cosine ray per point about its ``shading`` normal from ``u`` (2, n); returns ρ(y)·E(y) (3, n) W/m²
        at each ray's front-face hit y, ρ(y)·E_b(y) at a back-face hit where the lookups hold back faces, 0 else,
        and (n,) whether the ray left the scene. A direction below the geometric ``normal`` finds nothing.

        E(y) is the lookup of y's texel, except for a hit closer than ``NEAR_TEXELS`` texels of y's map when
        ``regather``: E(y) is then estimated at y itself (``_irradiance_at``)."""
        direction = square_to_cosine_hemisphere(shading, u[0], u[1])  # not unit: Embree needs none
        hit = self._intersect(position, direction)
        above = dot(direction, normal) > 0
        value = np.zeros(direction.shape, np.float32)
        found = np.flatnonzero(hit["front"] & above)
        rows = hit["rows"][found]
        if regather and self.regathers:
            t = hit["tfar"][found]
            close = t * t * dot(direction, direction)[found] < self.near2_m2[rows]  # squared distances, m²
            if close.any():
                near = found[close]
                far = np.flatnonzero(~close)
                found, rows = found[far], rows[far]
                value[:, near] = self._irradiance_at(hit, near, rng)
        col = np.take(self.sampler.table_rows, rows, axis=1)
        texel = hit_texels(col, hit["u"][found], hit["v"][found], rows, self.uncovered, self.plan.fallback_texel)
        value[:, found] = col[columns.ALBEDO] * np.take(self.irradiance, texel, axis=1)
        if self.back_row is not None:
            back = np.flatnonzero(hit["back"] & above)
            rows = hit["rows"][back]
            value[:, back] = (np.take(self.sampler.table_rows[columns.ALBEDO], rows, axis=1)
                              * np.take(self.irradiance, self.back_row + rows, axis=1))
        return value, (hit["rows"] == 0) & above

    def _irradiance_at(self, hit: dict, which: np.ndarray, rng) -> np.ndarray:
        """ρ(y)·E(y) (3, len(which)) W/m² at the front-face hits ``which`` of ``hit``, with E(y) estimated at y
        itself: one light sample set of the lights but the world (``_light_sums``) plus one bounce (``_bounce``,
        whose rays that leave the scene add π·L).

        A lookup returns the mean of y's texel (E_d) or of a window of texels around it (E_i), not the light at y,
        and a ray that lands within a few texels of its origin lands where that light changes fastest: in the
        corner of a concave edge, where it falls off towards the edge. Classroom at 10 texels/m, the black panel
        Black_005's gather rays by the distance to their hit: the lookups read 77 % more than the estimate at y
        within 0.1 m, 46 % within 0.1–0.3 m, 9 % within 0.3–1 m and 1 % beyond."""
        rows = hit["rows"][which]
        y, normal, shading = self.sampler.surface(rows - 1, hit["u"][which], hit["v"][which])
        u = uniform(rng, 4, len(which))
        irradiance = np.zeros((3, len(which)))
        if self.local_lights is not None:
            self._light_sums(self.local_lights, y, shading, normal, u[:2], irradiance)
        bounced, left = self._bounce(y, shading, normal, u[2:], rng, regather=False)
        irradiance += bounced
        if self.world_irradiance is not None:
            irradiance += self.world_irradiance[:, None] * left
        return np.take(self.sampler.table_rows[columns.ALBEDO], rows, axis=1) * irradiance
