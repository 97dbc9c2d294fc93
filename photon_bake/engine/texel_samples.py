"""Surface sample points of the lightmaps' texels, for the gathering passes.

Every triangle with a map gets points in proportion to its area (``counts``: about ``per_texel`` points per
covered texel, at least one per triangle), spread over it by a randomly shifted R2 sequence (Roberts 2018)
warped onto the triangle, so the points of a texel cover the real surface inside it — the pieces of the
triangles it holds — evenly. A texel that a chart's border cuts to a sliver (``SLIVER_COVERAGE``) would get
points in proportion to its covered share only, one or none where it is thin, and show the noise of so few; its
points come instead from its own square: an R2 sequence over the square, each term kept where it falls inside one
of the triangles that overlap it (``square_pieces``), with as many terms as give it ``SLIVER_COVERAGE`` ·
``per_texel`` points on average; the triangles' own points that land there are left out. A plan that resamples
chosen texels (``TracePlan.resampled``: the direct pass's second look at shadow edges) has no triangle points:
each chosen texel takes a whole ``per_texel`` points from its square the same way. Each point also
carries its pass's samples ``u`` (gather directions, points on a light): the points of one texel in a chunk, in
an order of their own (a hash of each point's number), take consecutive terms of a second R2 sequence shifted
by a hash of (seed, texel, chunk), m terms each for m samples per point, so one texel's samples are spread over
their square, not independent draws, and do not follow its points' positions. Each point
carries the weight of the surface it stands for (m²: a triangle's area / its count; a sliver's term the world
area of a texel² of its triangle / the terms): a texel's value is the weighted mean of its points, the average
over its surface. The points, numbered triangle by triangle and then piece by piece (a sliver's terms,
triangle by triangle), are cut into chunks of ``POINTS_PER_CHUNK`` numbers; a triangle's or a piece's sequence
shift comes from a hash of (seed, its number), and chunk k's other random numbers from stream (seed, stream
base + k), so the maps do not depend on the number of workers.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import plan as columns
from .plan import TEXEL_EDGE1, TEXEL_EDGE2, TEXEL_ORIGIN, TracePlan, hit_texels
from .rasterize import item_batches
from .sampling import dot, square_to_uniform_triangle

POINTS_PER_CHUNK = 1 << 16
"""Sample points handed to a worker at once (point numbers: a sliver's terms count whether kept or not)."""

SLIVER_COVERAGE = 0.5
"""A covered texel whose UVs cover less than this share of its square is a sliver and gets its points from its
square: at least this share of a whole texel's points. Japanese classroom at the defaults, against 16× the
samples: texels with under 0.35 of a whole texel's surface, 12 % of all, held 85 % of the raw map's squared
error (those under 0.05 had an RMS error of 48 % of their RMS light, 14 % with this); lifting every texel to
half a texel's points costs 4 % more points, to a whole texel's 21 %."""

SLIVER_TERMS = 32
"""A sliver's square takes at most this many times its share of terms (the share over ``1 / SLIVER_TERMS`` of
the square is covered in full): thinner ones get fewer points, the cost of the terms that miss stays bounded."""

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
    every triangle of positive area with a map, none for the others, and none at all in a plan that resamples
    chosen texels (``TracePlan.resampled``). ``area``: the triangles' areas (m²) when already known."""
    area = plan.triangle_areas() if area is None else area
    if plan.resampled is not None:
        return np.zeros(len(area), np.int64)
    density = plan.sample_density[1:] * per_texel
    counts = np.ceil(area * density - 1e-9).astype(np.int64)
    return np.where((area > 0) & (density > 0), np.maximum(counts, 1), 0)


def chunk_bounds(counts: np.ndarray, points_per_chunk: int = POINTS_PER_CHUNK) -> np.ndarray:
    """Point index bounds (K + 1,) of the chunks of ``points_per_chunk`` points (the last one smaller)."""
    total = int(counts.sum())
    return np.append(np.arange(0, total, points_per_chunk), total).astype(np.int64)


def sample_bounds(plan: TracePlan, per_texel: int) -> np.ndarray:
    """The chunk bounds (K + 1,) of ``TexelSampler(plan, per_texel)``: what the passes hand out as work."""
    _, texel = square_pieces(plan)
    return chunk_bounds(np.concatenate([triangle_counts(plan, per_texel), square_terms(plan, texel, per_texel)]))


def square_terms(plan: TracePlan, texel: np.ndarray, per_texel: int) -> np.ndarray:
    """(P,) int64 the terms each piece of the flat ``texel`` (P,) takes over the texel's square: enough for
    ``square_texels``' share of ``per_texel`` points on average, at most ``SLIVER_TERMS`` times that."""
    _, points = square_texels(plan)
    share = np.maximum(plan.coverage[texel].astype(np.float64), 1.0 / SLIVER_TERMS)
    return np.ceil(points * per_texel / share - 1e-9).astype(np.int64)


def square_texels(plan: TracePlan) -> tuple[np.ndarray, float]:
    """(texel_count + 1,) bool the texels whose points come from their own squares, and the share of a whole
    texel's points each gets: the plan's ``resampled`` texels, a whole texel's points each; else the slivers,
    covered texels of a map under ``SLIVER_COVERAGE`` covered (never the dummy texel, whose coverage is 1),
    ``SLIVER_COVERAGE`` of them each."""
    if plan.resampled is not None:
        chosen = np.zeros(plan.texel_count + 1, bool)
        chosen[plan.resampled] = True
        return chosen & plan.covered, 1.0
    return plan.covered & (plan.coverage < SLIVER_COVERAGE), SLIVER_COVERAGE


def square_pieces(plan: TracePlan) -> tuple[np.ndarray, np.ndarray]:
    """(triangle (P,) plan numbering from 0, flat texel (P,)) int64: every pair of a texel sampled from its
    square (``square_texels``) and a triangle of positive world and UV area whose UV triangle overlaps the
    square (separating-axis test), triangle by triangle."""
    sliver, _ = square_texels(plan)
    rows = plan.table[1:]
    origin, e1, e2 = (rows[:, c].astype(np.float64) for c in (TEXEL_ORIGIN, TEXEL_EDGE1, TEXEL_EDGE2))
    first, width, x_max, y_max = (rows[:, columns.MAP].view(np.int32)[:, k].astype(np.int64) for k in range(4))
    uv_area = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    candidate = np.flatnonzero((first < plan.texel_count) & (uv_area > 0) & (plan.sample_density[1:] > 0))
    if not sliver.any() or len(candidate) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    corners = origin[:, None, :] + np.stack([np.zeros_like(e1), e1, e2], axis=1)  # (T, 3, 2) texels
    lo = np.clip(np.floor(corners.min(axis=1)).astype(np.int64), 0, np.stack([x_max, y_max], 1))
    hi = np.clip(np.floor(corners.max(axis=1)).astype(np.int64), lo, np.stack([x_max, y_max], 1))
    size = hi - lo + 1
    tris, texels = [], []
    for group in item_batches(size[candidate, 0] * size[candidate, 1], 1 << 20):
        t = candidate[group]
        n = size[t, 0] * size[t, 1]
        tri = np.repeat(t, n)
        k = np.arange(int(n.sum())) - np.repeat(np.cumsum(n) - n, n)
        x = lo[tri, 0] + k % size[tri, 0]
        y = lo[tri, 1] + k // size[tri, 0]
        texel = first[tri] + y * width[tri] + x
        keep = np.flatnonzero(sliver[texel])
        tri, x, y, texel = tri[keep], x[keep], y[keep], texel[keep]
        keep = _overlaps(corners[tri], x.astype(np.float64), y.astype(np.float64))
        tris.append(tri[keep])
        texels.append(texel[keep])
    return np.concatenate(tris), np.concatenate(texels)


def _overlaps(corners: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """(n,) bool whether triangles ``corners`` (n, 3, 2) overlap the unit squares [x, x + 1] × [y, y + 1] (the
    squares lie in the triangles' bounding boxes, so only the edges' axes can separate them)."""
    overlap = np.ones(len(x), bool)
    for i in range(3):
        a, b, c = corners[:, i], corners[:, (i + 1) % 3], corners[:, (i + 2) % 3]
        normal = np.stack([a[:, 1] - b[:, 1], b[:, 0] - a[:, 0]], axis=1)  # the edge a→b turned by 90°
        side = np.sign(((c - a) * normal).sum(axis=1))  # where the triangle lies
        normal *= side[:, None]
        # the square's corner farthest along the normal, over the edge's line
        reach = normal[:, 0] * (x + (normal[:, 0] > 0)) + normal[:, 1] * (y + (normal[:, 1] > 0))
        overlap &= reach > (a * normal).sum(axis=1)
    return overlap


class TexelSampler:
    """The sample points of a plan at ``per_texel`` points per texel, each with ``samples_per_point`` samples,
    chunk by chunk; what every point of a triangle shares (its lifted first corner, edges, normal, corner shading
    normals, weight, sequence shift) is computed once. Point numbers run over the triangles' points, then over
    the pieces' terms of the texels sampled from their squares (``square_pieces``)."""

    def __init__(self, plan: TracePlan, per_texel: int, samples_per_point: int = 1):
        self.plan = plan
        self.samples_per_point = samples_per_point
        area = plan.triangle_areas()
        counts = triangle_counts(plan, per_texel, area)
        self.piece_tri, self.piece_texel = square_pieces(plan)
        self.piece_terms = square_terms(plan, self.piece_texel, per_texel)
        # items: the triangles, then the pieces; item i's points are numbers ends[i] − counts[i] … ends[i] − 1
        self.counts = np.concatenate([counts, self.piece_terms])
        self.ends = np.cumsum(self.counts)
        self.bounds = chunk_bounds(self.counts)
        c = plan.corners.astype(np.float64)
        normal = plan.table[1:, columns.NORMAL].astype(np.float64)
        # one column per triangle: lifted first corner, edges, normal and ``TracePlan.shading_rows`` (float32,
        # gathered per point)
        self.rows = np.ascontiguousarray(np.concatenate(
            [np.concatenate([c[:, 0] + normal * plan.surface_offset_m, c[:, 1] - c[:, 0], c[:, 2] - c[:, 0],
                             normal], axis=1).T, plan.shading_rows()]).astype(np.float32))
        self.weight = np.divide(area, counts, out=np.zeros(len(c)), where=counts > 0)
        # a piece's term stands for 1 / terms of its texel's square, on its triangle: the world area of that
        tri = self.piece_tri
        e1, e2 = (plan.table[tri + 1, col].astype(np.float64) for col in (TEXEL_EDGE1, TEXEL_EDGE2))
        uv_area = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
        self.piece_weight = area[tri] / uv_area / self.piece_terms
        self.shift = _hashed_words(plan.rules.seed, np.arange(len(self.counts)), 2)
        self.table_rows = np.ascontiguousarray(plan.table.T)  # (COLUMNS, T + 1), for the texel mapping
        self.uncovered = ~plan.covered
        self.square, _ = square_texels(plan)

    @property
    def chunks(self) -> int:
        return len(self.bounds) - 1

    def points(self, chunk: int) -> TexelPoints:
        """The sample points of chunk ``chunk``: the triangles' points (but those in squares sampled on their own),
        then the pieces' terms that fall on their triangles."""
        first, last = int(self.bounds[chunk]), int(self.bounds[chunk + 1])
        i0, i1 = np.searchsorted(self.ends, [first, last - 1], side="right")
        starts = self.ends[i0:i1 + 1] - self.counts[i0:i1 + 1]  # first point of each of those items
        runs = np.minimum(self.ends[i0:i1 + 1], last) - np.maximum(starts, first)
        item = np.repeat(np.arange(i0, i1 + 1), runs)
        number = np.arange(first, last)
        k = (number - starts[item - i0]).astype(np.uint64)  # the point's number in its item
        u = k * _R2_WORDS[:, None]
        u += self.shift[:, item]
        u = _unit_floats(u)
        triangles = len(self.weight)
        own = item < triangles
        b1, b2 = square_to_uniform_triangle(u[0, own], u[1, own])
        tri = item[own]
        rows = tri + 1  # table row 0 is the miss row
        texel = hit_texels(np.take(self.table_rows, rows, axis=1), b1, b2, rows, self.uncovered,
                           self.plan.fallback_texel)
        keep = ~self.square[texel]
        tri, b1, b2, texel, weight = tri[keep], b1[keep], b2[keep], texel[keep], self.weight[tri[keep]]
        kept = number[own][keep]
        if not own.all():
            piece = item[~own] - triangles
            p_tri, p_b1, p_b2, on = self._on_triangle(piece, u[:, ~own])
            tri = np.concatenate([tri, p_tri])
            b1, b2 = np.concatenate([b1, p_b1]), np.concatenate([b2, p_b2])
            texel = np.concatenate([texel, self.piece_texel[piece[on]]])
            weight = np.concatenate([weight, self.piece_weight[piece[on]]])
            kept = np.concatenate([kept, number[~own][on]])
        position, normal, shading = self.surface(tri, b1, b2)
        return TexelPoints(position, normal, shading, texel, weight, self.plan.sample_density[tri + 1],
                           self._texel_samples(texel, kept, chunk))

    def _on_triangle(self, piece: np.ndarray, u: np.ndarray):
        """The terms ``u`` (2, n) in the squares of pieces ``piece`` (n,) that fall on the pieces'
        triangles: (triangle, b1, b2) of those, and (n,) bool which they are."""
        tri = self.piece_tri[piece]
        col = np.take(self.table_rows, tri + 1, axis=1)
        local = self.piece_texel[piece] - col[columns.MAP].view(np.int32)[0]
        width = col[columns.MAP].view(np.int32)[1]
        # the term in texel coordinates, from the triangle's first corner
        px = (local % width + u[0]).astype(np.float64) - col[TEXEL_ORIGIN][0]
        py = (local // width + u[1]).astype(np.float64) - col[TEXEL_ORIGIN][1]
        (x1, y1), (x2, y2) = col[TEXEL_EDGE1].astype(np.float64), col[TEXEL_EDGE2].astype(np.float64)
        det = x1 * y2 - y1 * x2
        b1 = (px * y2 - py * x2) / det
        b2 = (x1 * py - y1 * px) / det
        on = (b1 >= 0) & (b2 >= 0) & (b1 + b2 <= 1)
        return tri[on], b1[on].astype(np.float32), b2[on].astype(np.float32), on

    def surface(self, tri: np.ndarray, b1: np.ndarray, b2: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The points of triangles ``tri`` (n,) (plan numbering, from 0) at barycentric weights ``b1``, ``b2`` of
        their second and third corners (Embree's u, v): (3, n) float32 each, the position lifted the surface
        offset off the front face, the geometric normal and the unit shading normal."""
        per = np.take(self.rows, tri, axis=1)
        position = per[0:3] + b1 * per[3:6] + b2 * per[6:9]
        shading = per[12:15] + b1 * per[15:18] + b2 * per[18:21]
        shading /= np.sqrt(dot(shading, shading))
        return position, np.ascontiguousarray(per[9:12]), shading

    def _texel_samples(self, texel: np.ndarray, number: np.ndarray, chunk: int) -> np.ndarray:
        """(2, m·n) float32 in [0, 1)²: for the points of each texel, in an order of their own (a hash of each
        point's ``number`` (n,) in the sampler), m consecutive R2 terms each, shifted by a hash of (seed, texel,
        chunk); sample j of point i at column j·n + i.

        The order is not the points' own: a texel's points that come from one sequence of positions (a piece's
        terms, or a triangle inside the texel) would take term k of their samples with term k of their
        positions, one lattice of (position, sample) pairs, and in a soft sun's penumbra (one sample per point)
        its error would not fall with the points' number (a 5° sun, the direct pass's second look at the penumbra
        texels, between two seeds: 0.27 of E RMS at 32, 128 and 512 points a texel; in this order 0.081, 0.031
        and 0.016)."""
        n, m = len(texel), self.samples_per_point
        if n == 0:  # every term of the chunk missed its triangle
            return np.zeros((2, 0), np.float32)
        first = int(texel.min())
        local = texel - first
        # sorted by a 16-bit hash of the point's number, then stably by texel: two radix sorts when the chunk's
        # local texel numbers fit 16 bits (several times faster than one sort of a combined 64-bit key)
        tie = _hashed_words(self.plan.rules.seed, np.asarray(number, np.uint64) | np.uint64(1 << 63), 1)[0]
        shuffled = np.argsort((tie >> np.uint64(48)).astype(np.uint16), kind="stable")
        local_type = np.min_scalar_type(int(local.max()))
        order = shuffled[np.argsort(local[shuffled].astype(local_type), kind="stable")]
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
