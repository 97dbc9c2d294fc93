"""Surface sample points of the lightmaps' texels, for the gathering passes.

Every triangle with a map gets points in proportion to its area (``counts``: about ``per_texel`` points per
covered texel, at least one per triangle), spread over it by a randomly shifted R2 sequence (Roberts 2018)
warped onto the triangle, so the points of a texel cover the real surface inside it — the pieces of the
triangles it holds — evenly. Each point also carries its pass's samples ``u`` (gather directions, points on a
light): the points of one texel in a chunk, in order, take consecutive terms of a second R2 sequence shifted by a
hash of (seed, texel, chunk), m terms each for m samples per point, so one texel's samples are spread over their
square, not independent draws. Each point carries the weight area / count (m²): a texel's value is the weighted
mean of its points, the average over its surface. The points, numbered triangle by triangle, are cut into chunks
of ``POINTS_PER_CHUNK``; a triangle's sequence shift comes from a hash of (seed, triangle), and chunk k's other
random numbers from stream (seed, stream base + k), so the maps do not depend on the number of workers.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import plan as columns
from .plan import TracePlan, hit_texels
from .sampling import dot, square_to_uniform_triangle

POINTS_PER_CHUNK = 1 << 16
"""Sample points handed to a worker at once."""

_PLASTIC = 1.32471795724474602596  # the R2 sequence's generator: x³ = x + 1
_R2_WORDS = np.array([int(2.0**64 / _PLASTIC), int(2.0**64 / _PLASTIC**2)], np.uint64)
"""The R2 sequence's steps (1/g, 1/g²) as 64-bit fixed-point fractions: term k of a sequence shifted by s is
k·step + s modulo 2⁶⁴, exact wrap-around integer arithmetic in place of a float64 product and its fraction."""
_R2_WORDS_32 = (_R2_WORDS >> np.uint64(32)).astype(np.uint32)
"""The same steps in 32 bits, for sequences of fewer than about 2¹⁸ terms (a texel's samples in one chunk)."""


@dataclass(frozen=True)
class TexelPoints:
    """Sample points of one chunk: ``position`` (3, n) float32 m, lifted the plan's surface offset off the front
    face along its geometric ``normal`` (3, n) float32, the unit ``shading`` normal (3, n) float32 there (the
    plan's corner shading normals interpolated, on the front side of ``normal``), the flat ``texel`` (n,) they
    belong to, their ``weight`` (n,) m², the
    texel ``density`` (n,) per m² of their map (one over a texel's world area), and ``u`` (2, m·n) float32 in
    [0, 1)² the points' own m samples for their pass, sample j of point i at column j·n + i."""

    position: np.ndarray
    normal: np.ndarray
    shading: np.ndarray
    texel: np.ndarray
    weight: np.ndarray
    density: np.ndarray
    u: np.ndarray

    def subset(self, which: np.ndarray) -> "TexelPoints":
        """The points ``which`` (indices, in order) with their samples."""
        n, m = len(self.weight), self.u.shape[1] // max(len(self.weight), 1)
        if len(which) == n:
            return self
        columns = (np.arange(m)[:, None] * n + which).ravel()
        return TexelPoints(self.position[:, which], self.normal[:, which], self.shading[:, which], self.texel[which],
                           self.weight[which], self.density[which], self.u[:, columns])


def triangle_counts(plan: TracePlan, per_texel: int, area: np.ndarray | None = None) -> np.ndarray:
    """Sample points per triangle (T,) int64: about ``per_texel`` per covered texel of its map, at least one for
    every triangle of positive area with a map, none for the others. ``area``: the triangles' areas (m²) when
    already known."""
    area = plan.triangle_areas() if area is None else area
    density = plan.sample_density[1:] * per_texel
    counts = np.ceil(area * density - 1e-9).astype(np.int64)
    return np.where((area > 0) & (density > 0), np.maximum(counts, 1), 0)


def chunk_bounds(counts: np.ndarray, points_per_chunk: int = POINTS_PER_CHUNK) -> np.ndarray:
    """Point index bounds (K + 1,) of the chunks of ``points_per_chunk`` points (the last one smaller)."""
    total = int(counts.sum())
    return np.append(np.arange(0, total, points_per_chunk), total).astype(np.int64)


class TexelSampler:
    """The sample points of a plan at ``per_texel`` points per texel, each with ``samples_per_point`` samples,
    chunk by chunk; what every point of a triangle shares (its lifted first corner, edges, normal, corner shading
    normals, weight, sequence shift) is computed once."""

    def __init__(self, plan: TracePlan, per_texel: int, samples_per_point: int = 1):
        self.plan = plan
        self.samples_per_point = samples_per_point
        area = plan.triangle_areas()
        self.counts = triangle_counts(plan, per_texel, area)
        self.ends = np.cumsum(self.counts)
        self.bounds = chunk_bounds(self.counts)
        c = plan.corners.astype(np.float64)
        normal = plan.table[1:, columns.NORMAL].astype(np.float64)
        # one column per triangle: lifted first corner, edges, normal and ``TracePlan.shading_rows`` (float32,
        # gathered per point)
        self.rows = np.ascontiguousarray(np.concatenate(
            [np.concatenate([c[:, 0] + normal * plan.surface_offset_m, c[:, 1] - c[:, 0], c[:, 2] - c[:, 0],
                             normal], axis=1).T, plan.shading_rows()]).astype(np.float32))
        self.weight = np.divide(area, self.counts, out=np.zeros(len(c)), where=self.counts > 0)
        self.shift = _hashed_words(plan.rules.seed, np.arange(len(c)), 2)
        self.table_rows = np.ascontiguousarray(plan.table.T)  # (COLUMNS, T + 1), for the texel mapping
        self.uncovered = ~plan.covered

    @property
    def chunks(self) -> int:
        return len(self.bounds) - 1

    def points(self, chunk: int) -> TexelPoints:
        """The sample points of chunk ``chunk`` (numbered triangle by triangle)."""
        first, last = int(self.bounds[chunk]), int(self.bounds[chunk + 1])
        t0, t1 = np.searchsorted(self.ends, [first, last - 1], side="right")
        starts = self.ends[t0:t1 + 1] - self.counts[t0:t1 + 1]  # first point of each of those triangles
        stops = self.ends[t0:t1 + 1]
        runs = np.minimum(stops, last) - np.maximum(starts, first)
        tri = np.repeat(np.arange(t0, t1 + 1), runs)
        k = (np.arange(first, last) - starts[tri - t0]).astype(np.uint64)  # the point's number in its triangle
        u = k * _R2_WORDS[:, None]
        u += self.shift[:, tri]
        b1, b2 = square_to_uniform_triangle(*_unit_floats(u))
        position, normal, shading = self.surface(tri, b1, b2)
        rows = tri + 1  # table row 0 is the miss row
        col = np.take(self.table_rows, rows, axis=1)
        texel = hit_texels(col, b1, b2, rows, self.uncovered, self.plan.fallback_texel)
        return TexelPoints(position, normal, shading, texel, self.weight[tri], self.plan.sample_density[rows],
                           self._texel_samples(texel, chunk))

    def surface(self, tri: np.ndarray, b1: np.ndarray, b2: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The points of triangles ``tri`` (n,) (plan numbering, from 0) at barycentric weights ``b1``, ``b2`` of
        their second and third corners (Embree's u, v): (3, n) float32 each, the position lifted the surface
        offset off the front face, the geometric normal and the unit shading normal."""
        per = np.take(self.rows, tri, axis=1)
        position = per[0:3] + b1 * per[3:6] + b2 * per[6:9]
        shading = per[12:15] + b1 * per[15:18] + b2 * per[18:21]
        shading /= np.sqrt(dot(shading, shading))
        return position, np.ascontiguousarray(per[9:12]), shading

    def _texel_samples(self, texel: np.ndarray, chunk: int) -> np.ndarray:
        """(2, m·n) float32 in [0, 1)²: for the points of each texel, in order, m consecutive R2 terms each,
        shifted by a hash of (seed, texel, chunk); sample j of point i at column j·n + i."""
        n, m = len(texel), self.samples_per_point
        first = int(texel.min())
        local = texel - first
        # a stable sort of the chunk's local texel numbers, a radix sort when they fit 16 bits (7× faster)
        order = np.argsort(local.astype(np.min_scalar_type(int(local.max()))), kind="stable")
        ordered = local[order]
        starts = np.flatnonzero(np.r_[True, ordered[1:] != ordered[:-1]])
        runs = np.diff(np.r_[starts, n])
        rank = (np.arange(n) - np.repeat(starts, runs)).astype(np.uint32)  # the point's number in its texel
        key = (ordered[starts] + first).astype(np.int64) * 1_000_003 + chunk
        shift = (_hashed_words(self.plan.rules.seed, key, 2) >> np.uint64(32)).astype(np.uint32)
        words = np.empty((2, n), np.uint32)
        for d in range(2):  # term rank·m of the texel's sequence, in the points' own order
            step = np.uint32(m * int(_R2_WORDS_32[d]) % 2**32)
            words[d, order] = rank * step + np.repeat(shift[d], runs)
        u = np.empty((2, m * n), np.float32)
        for j in range(m):  # term rank·m + j
            u[:, j * n:(j + 1) * n] = _unit_floats(words)
            words += _R2_WORDS_32[:, None]
        return u


def _unit_floats(words: np.ndarray) -> np.ndarray:
    """float32 in [0, 1): the top 24 bits of fixed-point fractions ``words`` (unsigned integers)."""
    bits = words.dtype.itemsize * 8
    return np.multiply(words >> words.dtype.type(bits - 24), np.float32(2.0**-24), dtype=np.float32)


def _hashed_words(seed: int, index: np.ndarray, count: int) -> np.ndarray:
    """``count`` uniform 64-bit words per ``index`` (count, n) uint64, a fixed function of (seed, index):
    SplitMix64's finaliser of ``count`` counters."""
    out = np.empty((count, len(index)), np.uint64)
    with np.errstate(over="ignore"):
        for row in range(count):
            z = (np.asarray(index, np.uint64) * np.uint64(count) + np.uint64(row)
                 + np.uint64((seed * 0x9E3779B97F4A7C15) % 2**64))
            z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
            z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
            out[row] = z ^ (z >> np.uint64(31))
    return out
