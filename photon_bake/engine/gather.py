"""The two gathering passes, per texel sample point (``texel_samples``), against one Embree scene per process.

* **direct**: light samples per point (``LightSet.sample_incident``: one per distant source, one for the local
  ones) and their shadow rays (Embree's occlusion query): E_d(x) = mean over points of the sum of value · cos θ ·
  visible, the irradiance from the lights at the front face, W/m².
* **final gather**: one cosine-distributed ray per point; a ray that hits the front face of a surface y adds
  ρ(y)·E(y), where E = E_d + E_i is the irradiance already known there (E_i: the photons' indirect light, as
  ``photon_density`` estimates it), so
  E_g(x) = mean over rays of ρ(y)·E(y) estimates the indirect irradiance ∫ L_o cos θ dω = π·mean(L_o) with
  L_o(y) = ρ(y)·E(y)/π. Escaping rays and back faces add nothing (the world is direct light, in E_d).

The direct pass also finds the points buried in geometry (under a box standing on the floor, inside a wall that
meets it): each point casts four rays along the surface, at a random angle, ``PROBE_TEXELS`` texels long, and is
buried when one of them hits a back face (Godot's unocclude rays and Unity's backface test do the same). Buried
points are left out of the direct light, and the share of a texel's weight that is open is its open fraction f.
The final gather's buried points start inside geometry and bring nothing, so the bake divides its mean (and the
photons' indirect light) by f to get the mean over the open surface. Both passes add, per texel, ``weight ·
value`` and the weight of the points that count, and the weights of the open and of all probed points, to a
6-channel ``FluxTally``. ``PHOTON_BAKE_KEEP_BURIED=1`` in the environment treats every point as open (a switch
for tests that show the rule's effect).
"""

from __future__ import annotations

import os

import numpy as np

from . import plan as columns
from .plan import TracePlan, hit_texels
from .sampling import orthonormal_basis, random_generator, square_to_cosine_hemisphere, uniform
from .tally import FluxTally
from .texel_samples import TexelSampler

PASSES = ("direct", "final")
_STREAM_BASE = {"direct": 1 << 40, "final": 2 << 40}  # random streams apart from the photon batches'
_FAR_M = 1e30  # "unblocked to infinity" for the occlusion query
CHANNELS = 6  # weighted RGB, the points' weight, the weights of the open and of all probed points
PROBE_TEXELS = 1.5
"""Length of the buried-point probes along the surface, in texels of the point's map."""


class TexelGatherer:
    """Runs one gathering pass (``kind``: one of ``PASSES``) on chunks of a plan's texel sample points.

    ``irradiance``: (texel_count + 1, 3) W/m² E = E_d + E_i per texel, for the final gather."""

    def __init__(self, plan: TracePlan, kind: str, per_texel: int, irradiance: np.ndarray | None = None):
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        self.plan, self.kind = plan, kind
        self.embree = rtcore_scene.EmbreeScene()
        TriangleMesh(self.embree, np.ascontiguousarray(plan.corners, dtype=np.float32))
        self.sampler = TexelSampler(plan, per_texel)
        self.normals = np.ascontiguousarray(plan.table[:, columns.NORMAL])  # (T + 1, 3), row 0 for misses
        self.lights = plan.lights.light_set(plan.surface_offset_m) if kind == "direct" else None
        self.irradiance = irradiance
        self.uncovered = ~plan.covered
        self.keep_buried = os.environ.get("PHOTON_BAKE_KEEP_BURIED") == "1"
        self.rays = 0

    def run_chunk(self, chunk: int, tally: FluxTally) -> int:
        """Gather the points of chunk ``chunk`` (random stream (seed, base + chunk)) into ``tally``; returns the
        number of rays cast."""
        rng = random_generator(self.plan.rules.seed, _STREAM_BASE[self.kind] + chunk)
        points = self.sampler.points(chunk)
        n = len(points.weight)
        if n == 0:
            return 0
        weighted = np.zeros((CHANNELS, n))
        if self.kind == "direct":
            counted = points.weight * ~self._buried(points, rng)
            value = self._direct(points)
            weighted[4], weighted[5] = counted, points.weight
        else:
            counted = points.weight
            value = self._final(points)
        weighted[:3] = value * counted
        weighted[3] = counted
        tally.add_clustered(points.texel, weighted)
        rays, self.rays = self.rays, 0
        return rays

    def _intersect(self, position: np.ndarray, direction: np.ndarray, far: np.ndarray | None = None) -> dict:
        """Embree's closest hits of rays from ``position`` along unit ``direction`` (both (3, n)), up to ``far``
        (n,) metres if given, with ``rows`` (the hit triangles' table rows, 0 for misses) and ``front`` / ``back``
        (which side of a triangle was hit) added."""
        hit = self.embree.run(position.T, np.asarray(direction, np.float32).T, output=1,
                              dists=None if far is None else np.asarray(far, np.float32))
        self.rays += position.shape[1]
        rows = np.add(hit["primID"], 1, dtype=np.intp)
        facing = (direction * np.take(self.normals, rows, axis=0).T).sum(axis=0)
        hit["rows"] = rows
        hit["front"] = (rows > 0) & (facing < 0)
        hit["back"] = (rows > 0) & (facing >= 0)
        return hit

    def _buried(self, points, rng) -> np.ndarray:
        """(n,) whether each point lies inside geometry: one of four rays along its surface (at a random angle,
        ``PROBE_TEXELS`` texels of its map long) hits a back face."""
        position, normal = points.position, points.normal
        n = position.shape[1]
        if self.keep_buried:
            return np.zeros(n, bool)
        e1, e2 = orthonormal_basis(normal)
        angle = uniform(rng, n) * np.float32(np.pi / 2)
        length = PROBE_TEXELS / np.sqrt(np.maximum(points.density, 1e-30))
        buried = np.zeros(n, bool)
        for quarter in range(4):
            phi = angle + quarter * (np.pi / 2)
            along = e1 * np.cos(phi) + e2 * np.sin(phi)
            buried |= self._intersect(position, along, length)["back"]
        return buried

    def _direct(self, points) -> np.ndarray:
        """E_d per point (3, n) W/m²: the sum over its light samples (``LightSet.sample_incident``) of value ·
        cos θ where the shadow ray is clear."""
        value = np.zeros((3, points.position.shape[1]))
        for incident in self.lights.sample_incident(points.position, points.normal, points.u):
            cos = (incident.direction * points.normal).sum(axis=0)
            lit = np.flatnonzero((cos > 0) & (incident.value.max(axis=0) > 0))
            if len(lit) == 0:
                continue
            reach = incident.distance[lit].astype(np.float64) - 2.0 * self.plan.surface_offset_m
            reach = np.where(np.isfinite(reach), np.maximum(reach, 0.0), _FAR_M).astype(np.float32)
            origin = points.position[:, lit].T
            direction = incident.direction[:, lit].T
            blocked = self.embree.run(origin, direction, dists=reach, query="OCCLUDED") != -1
            self.rays += len(origin)
            visible = lit[~blocked]
            value[:, visible] += incident.value[:, visible] * cos[visible]
        return value

    def _final(self, points) -> np.ndarray:
        """ρ(y)·E(y) at the front-face hit y of one cosine ray per point, 0 for misses and back faces."""
        direction = square_to_cosine_hemisphere(points.normal, points.u[0], points.u[1])
        direction /= np.linalg.norm(direction, axis=0)
        hit = self._intersect(points.position, direction)
        value = np.zeros(direction.shape)
        found = np.flatnonzero(hit["front"] & (hit["rows"] > 0))
        if len(found) == 0:
            return value
        rows = hit["rows"][found]
        col = np.take(self.sampler.table_rows, rows, axis=1)
        texel = hit_texels(col, hit["u"][found], hit["v"][found], rows, self.uncovered, self.plan.fallback_texel)
        value[:, found] = col[columns.ALBEDO].astype(np.float64) * self.irradiance[texel].T
        return value
