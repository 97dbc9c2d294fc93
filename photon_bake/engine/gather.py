"""The two gathering passes, per texel sample point (``texel_samples``), against one Embree scene per process.

* **direct**: one light sample per point (``LightSet.sample_incident``) and its shadow ray (Embree's occlusion
  query): E_d(x) = mean of value · cos θ · visible, the irradiance from the lights at the front face, W/m².
* **final gather**: one cosine-distributed ray per point; a ray that hits the front face of a surface y adds
  ρ(y)·E(y), where E = E_d + E_i is the irradiance already known there (E_i: the photons' indirect light), so
  E_g(x) = mean over rays of ρ(y)·E(y) estimates the indirect irradiance ∫ L_o cos θ dω = π·mean(L_o) with
  L_o(y) = ρ(y)·E(y)/π. Escaping rays and back faces add nothing (the world is direct light, in E_d).

Both add ``weight · value`` and ``weight`` per texel to a 4-channel ``FluxTally`` (RGB sums, weight sum), so a
texel's value is the weighted mean of its points: its surface average.
"""

from __future__ import annotations

import numpy as np

from . import plan as columns
from .plan import TracePlan, hit_texels
from .sampling import random_generator, square_to_cosine_hemisphere
from .tally import FluxTally
from .texel_samples import chunk_points, triangle_counts

PASSES = ("direct", "final")
_STREAM_BASE = {"direct": 1 << 40, "final": 2 << 40}  # random streams apart from the photon batches'
_FAR_M = 1e30  # "unblocked to infinity" for the occlusion query


class TexelGatherer:
    """Runs one gathering pass (``kind``: one of ``PASSES``) on chunks of a plan's texel sample points.

    ``irradiance``: (texel_count + 1, 3) W/m² E = E_d + E_i per texel, for the final gather."""

    def __init__(self, plan: TracePlan, kind: str, per_texel: int, irradiance: np.ndarray | None = None):
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        self.plan, self.kind = plan, kind
        self.embree = rtcore_scene.EmbreeScene()
        TriangleMesh(self.embree, np.ascontiguousarray(plan.corners, dtype=np.float32))
        self.counts = triangle_counts(plan, per_texel)
        self.ends = np.cumsum(self.counts)
        self.lights = plan.lights.light_set(plan.surface_offset_m) if kind == "direct" else None
        self.irradiance = irradiance
        self.uncovered = ~plan.covered
        self.rays = 0

    def run_chunk(self, chunk: int, first: int, last: int, tally: FluxTally) -> int:
        """Gather points ``first`` … ``last − 1`` (chunk ``chunk``, random stream (seed, base + chunk)) into
        ``tally``; returns the number of points."""
        rng = random_generator(self.plan.rules.seed, _STREAM_BASE[self.kind] + chunk)
        points = chunk_points(self.plan, self.counts, self.ends, first, last)
        n = len(points.weight)
        if n == 0:
            return 0
        value = self._direct(points, rng) if self.kind == "direct" else self._final(points, rng)
        self.rays += n
        weighted = np.empty((4, n))
        weighted[:3] = value * points.weight
        weighted[3] = points.weight
        tally.add(points.texel, weighted, np.ones(n, bool))
        return n

    def _direct(self, points, rng) -> np.ndarray:
        incident = self.lights.sample_incident(points.position, points.normal, rng)
        cos = (incident.direction * points.normal).sum(axis=0)
        lit = np.flatnonzero((cos > 0) & (incident.value.max(axis=0) > 0))
        value = np.zeros((3, len(cos)))
        if len(lit) == 0:
            return value
        reach = incident.distance[lit].astype(np.float64) - 2.0 * self.plan.surface_offset_m
        reach = np.where(np.isfinite(reach), np.maximum(reach, 0.0), _FAR_M).astype(np.float32)
        origin = np.ascontiguousarray(points.position[:, lit].T, dtype=np.float32)
        direction = np.ascontiguousarray(incident.direction[:, lit].T)
        blocked = self.embree.run(origin, direction, dists=reach, query="OCCLUDED") != -1
        visible = np.flatnonzero(~blocked)
        value[:, lit[visible]] = incident.value[:, lit[visible]] * cos[lit[visible]]
        return value

    def _final(self, points, rng) -> np.ndarray:
        n = len(points.weight)
        u = rng.random((2, n))
        direction = square_to_cosine_hemisphere(points.normal, u[0], u[1])
        origin = np.ascontiguousarray(points.position.T, dtype=np.float32)
        hit = self.embree.run(origin, np.ascontiguousarray(direction.T, dtype=np.float32), output=1)
        prim = hit["primID"]
        value = np.zeros((3, n))
        found = np.flatnonzero(prim >= 0)
        if len(found) == 0:
            return value
        rows = (prim[found] + 1).astype(np.intp)
        col = np.ascontiguousarray(self.plan.table[rows].T)
        front = (direction[:, found] * col[columns.NORMAL]).sum(axis=0) < 0
        texel = hit_texels(col, hit["u"][found], hit["v"][found], rows, self.uncovered, self.plan.fallback_texel)
        albedo = col[columns.ALBEDO].astype(np.float64)
        value[:, found] = albedo * self.irradiance[texel].T * front
        return value
