"""Surface sample points of the lightmaps' texels, for the gathering passes.

Every triangle with a map gets points in proportion to its area (``counts``: about ``per_texel`` points per
covered texel, at least one per triangle), spread over it by a randomly shifted R2 low-discrepancy sequence
(Roberts 2018) warped onto the triangle, so the points of a texel cover the real surface inside it — the pieces of
the triangles it holds — evenly. Each point carries the weight area / count (m²): a texel's value is the
weighted mean of its points, the average over its surface. The points, numbered triangle by triangle, are cut
into chunks of ``POINTS_PER_CHUNK``; a triangle's sequence shift comes from a hash of (seed, triangle), and chunk
k's other random numbers from stream (seed, stream base + k), so the maps do not depend on the number of
workers.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import plan as columns
from .plan import TracePlan, hit_texels
from .sampling import square_to_uniform_triangle

POINTS_PER_CHUNK = 1 << 16
"""Sample points handed to a worker at once."""

_PLASTIC = 1.32471795724474602596  # the R2 sequence's generator: x³ = x + 1
_R2 = np.array([1.0 / _PLASTIC, 1.0 / _PLASTIC**2])


@dataclass(frozen=True)
class TexelPoints:
    """Sample points of one chunk, float64: ``position`` (3, n) m, lifted the plan's surface offset off the front
    face along ``normal`` (3, n), the flat ``texel`` (n,) they belong to, their ``weight`` (n,) m², and the
    texel ``density`` (n,) per m² of their map (one over a texel's world area)."""

    position: np.ndarray
    normal: np.ndarray
    texel: np.ndarray
    weight: np.ndarray
    density: np.ndarray


def triangle_counts(plan: TracePlan, per_texel: int) -> np.ndarray:
    """Sample points per triangle (T,) int64: about ``per_texel`` per covered texel of its map, at least one for
    every triangle of positive area with a map, none for the others."""
    c = plan.corners.astype(np.float64)
    area = 0.5 * np.linalg.norm(np.cross(c[:, 1] - c[:, 0], c[:, 2] - c[:, 0]), axis=1)
    density = plan.sample_density[1:] * per_texel
    counts = np.ceil(area * density - 1e-9).astype(np.int64)
    return np.where((area > 0) & (density > 0), np.maximum(counts, 1), 0)


def chunk_bounds(counts: np.ndarray, points_per_chunk: int = POINTS_PER_CHUNK) -> np.ndarray:
    """Point index bounds (K + 1,) of the chunks of ``points_per_chunk`` points (the last one smaller)."""
    total = int(counts.sum())
    return np.append(np.arange(0, total, points_per_chunk), total).astype(np.int64)


def chunk_points(plan: TracePlan, counts: np.ndarray, ends: np.ndarray, first: int, last: int) -> TexelPoints:
    """Sample points ``first`` … ``last − 1`` (numbered triangle by triangle; ``counts`` from
    ``triangle_counts``, ``ends`` their cumulative sum)."""
    index = np.arange(first, last)
    tri = np.searchsorted(ends, index, side="right")
    k = index - (ends[tri] - counts[tri])  # the point's number within its triangle
    shift = _hashed_uniforms(plan.rules.seed, tri)
    u = (k[None, :] * _R2[:, None] + shift) % 1.0
    b1, b2 = square_to_uniform_triangle(u[0], u[1])
    c = plan.corners[tri].astype(np.float64)
    e1, e2 = c[:, 1] - c[:, 0], c[:, 2] - c[:, 0]
    area = 0.5 * np.linalg.norm(np.cross(e1, e2), axis=1)
    rows = tri + 1  # table row 0 is the miss row
    col = np.ascontiguousarray(plan.table[rows].T)
    normal = col[columns.NORMAL].astype(np.float64)
    position = (c[:, 0] + b1[:, None] * e1 + b2[:, None] * e2).T + normal * plan.surface_offset_m
    texel = hit_texels(col, b1.astype(np.float32), b2.astype(np.float32), rows, ~plan.covered, plan.fallback_texel)
    return TexelPoints(position, normal, texel, area / counts[tri], plan.sample_density[rows])


def _hashed_uniforms(seed: int, index: np.ndarray) -> np.ndarray:
    """Two uniform numbers in [0, 1) per ``index`` (2, n), a fixed function of (seed, index): SplitMix64's
    finaliser of two counters."""
    out = np.empty((2, len(index)))
    with np.errstate(over="ignore"):
        for row in range(2):
            z = (np.asarray(index, np.uint64) * np.uint64(2) + np.uint64(row)
                 + np.uint64((seed * 0x9E3779B97F4A7C15) % 2**64))
            z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
            z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
            z ^= z >> np.uint64(31)
            out[row] = (z >> np.uint64(11)).astype(np.float64) * 2.0**-53
    return out
