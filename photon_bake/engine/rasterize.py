"""Exact world-space surface area inside every lightmap texel, and the share of the texel its UVs cover.

Each triangle is scanned row by row in texel space. In a row, the texels whose four corners lie inside the
triangle form one run that gets 1 texel² each; only the few texels on the triangle's border are intersected
exactly, by Green's theorem along the triangle's own edges: for the texel [0, 1]² (texel-local coordinates),

    area(T ∩ texel) = ∮_∂T clamp(x, 0, 1) · [0 ≤ y ≤ 1] dy,

which needs no polygon clipping and never counts a shared edge twice. A triangle's world area is then split over
its texels in proportion to these UV pieces, so each triangle deposits exactly its world area; a triangle whose
pieces add up to (almost) nothing puts its whole area into the texel of its UV centroid.

Conventions (shared with the tracer): arrays are (H, W) indexed [y, x], row 0 is v in [0, 1/H); a UV (u, v) lies in
texel x = floor(u·W), y = floor(v·H); flat index y·W + x.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .corners import corner_max, corner_mean, corner_min
from .scene import MeshObject
from .object_map import Atlas, TexelGrid

ROWS_PER_CHUNK = 1 << 16
"""(triangle, texel row) pairs scanned at once (~ 1 kB each)."""

BORDER_PER_BATCH = 1 << 18
"""Border texels intersected exactly at once (~ 500 B each)."""

FILL_PER_BATCH = 1 << 19
"""Interior texels deposited at once (~ 40 B each)."""

MIN_PIECES_TEXEL2 = 1e-12
"""A triangle whose UV pieces add up to less than this many texels² puts its whole area into one texel."""


class _Strips(NamedTuple):
    """Each triangle's edges clipped to each texel row of its box (R rows): the clipped ends' x ``xa``, ``xb``
    (R, 3) in the box frame, their y extent ``dy`` (R, 3) (signed, 0 for edges missing the row) and the
    triangle's orientation ``sign`` (R,) (+1 counter-clockwise in UV, -1 clockwise)."""

    xa: np.ndarray
    xb: np.ndarray
    dy: np.ndarray
    sign: np.ndarray


class _Runs(NamedTuple):
    """Horizontal runs of texels in each triangle's box frame: triangle (index into the chunk), row, first column,
    length, and the strip (index into ``_Strips``) they lie in."""

    tri: np.ndarray
    row: np.ndarray
    col: np.ndarray
    length: np.ndarray
    strip: np.ndarray

    def take(self, index) -> "_Runs":
        return _Runs(*(a[index] for a in self))


def rasterize(mesh: MeshObject, atlas: Atlas) -> TexelGrid:
    """Measure the world area of ``mesh`` inside every texel of ``atlas``.

    Invariant: ``area_m2.sum()`` equals ``mesh.triangle_areas().sum()`` up to rounding (~1e-12 relative).
    """
    width, height = atlas.width, atlas.height
    uv = np.asarray(atlas.uv)
    if uv.shape != (len(mesh.triangles), 3, 2):
        raise ValueError(f"Object '{mesh.name}': the atlas has UVs of shape {uv.shape}, "
                         f"expected ({len(mesh.triangles)}, 3, 2).")
    if not (np.isfinite(uv).all() and uv.min(initial=0.0) >= 0.0 and uv.max(initial=1.0) <= 1.0):
        raise ValueError(f"Object '{mesh.name}': lightmap UVs must be finite and inside [0, 1].")
    world = mesh.triangle_areas()
    if not np.isfinite(world).all():
        raise ValueError(f"Object '{mesh.name}' has vertices with NaN or infinite coordinates.")

    tex = uv.astype(np.float64) * (width, height)            # (T, 3, 2) texel coordinates
    size = np.array([width, height])
    lo = np.minimum(np.floor(corner_min(tex)).astype(np.int64), size - 1)
    hi = np.clip(np.ceil(corner_max(tex)).astype(np.int64) - 1, lo, size - 1)
    box = hi - lo + 1                                        # (T, 2) bounding box in texels
    local = tex - lo[:, None, :]                             # corners in the box frame (keeps precision)
    centroid = np.minimum(np.floor(corner_mean(tex)).astype(np.int64), size - 1)
    fallback = centroid[:, 1] * width + centroid[:, 0]

    area = np.zeros(width * height, np.float64)
    coverage = np.zeros(width * height, np.float64)
    todo = np.flatnonzero(world > 0)
    lost = []
    for group in item_batches(box[todo, 1], ROWS_PER_CHUNK):
        tris = todo[group]
        best = _deposit(area, coverage, local[tris], lo[tris], box[tris], world[tris], width)
        fallback[tris[best >= 0]] = best[best >= 0]
        lost.append(tris[best < 0])
    if lost:
        lost = np.concatenate(lost)
        area += np.bincount(fallback[lost], world[lost], minlength=area.size)

    area = area.reshape(height, width)
    # overlapping UVs could add up to more than the texel
    coverage = np.minimum(coverage, 1.0).reshape(height, width).astype(np.float32)
    return TexelGrid(width, height, area, area > 0, fallback.astype(np.int32), coverage)


def item_batches(lengths: np.ndarray, limit: int):
    """Yield slices of consecutive items whose ``lengths`` add up to at most ``limit`` (a longer item comes alone)."""
    ends = np.cumsum(lengths)
    start = 0
    while start < len(lengths):
        base = ends[start - 1] if start else 0
        stop = max(int(np.searchsorted(ends, base + limit, side="right")), start + 1)
        yield slice(start, stop)
        start = stop


def _deposit(area: np.ndarray, coverage: np.ndarray, local: np.ndarray, lo: np.ndarray, box: np.ndarray,
             world: np.ndarray, width: int) -> np.ndarray:
    """Add n triangles' world areas ``world`` (n,) to the flat ``area`` and their UV pieces (texels²) to the flat
    ``coverage``; ``local`` (n, 3, 2) are their corners relative to their bounding boxes ``lo`` (n, 2), ``box``
    (n, 2).

    Returns (n,) the flat texel of each triangle's largest piece, or -1 where the pieces add up to almost nothing
    (those triangles deposit nothing here)."""
    n = len(local)
    strips, border, inner = _scan_rows(local, box)
    total = np.bincount(inner.tri, inner.length, minlength=n).astype(np.float64)
    best = np.full(n, -1, np.int64)
    best_piece = np.zeros(n)
    border_batches = list(item_batches(border.length, BORDER_PER_BATCH))
    kept = None
    for batch in border_batches:
        index, texel, piece = _border_pieces(strips, lo, border.take(batch), width)
        total += np.bincount(index, piece, minlength=n)
        _keep_largest(best, best_piece, index, texel, piece)
        if len(border_batches) == 1:
            kept = index, texel, piece
    if len(inner.tri):                                       # an interior texel (piece 1) is a largest piece
        first = np.flatnonzero(np.r_[True, inner.tri[1:] != inner.tri[:-1]])
        best[inner.tri[first]] = _flat(lo, inner.tri[first], inner.col[first], inner.row[first], width)

    ok = total > MIN_PIECES_TEXEL2
    weight = np.divide(world, total, out=np.zeros(n), where=ok)
    for batch in border_batches:
        index, texel, piece = kept or _border_pieces(strips, lo, border.take(batch), width)
        _accumulate(area, texel, piece * weight[index])
        _accumulate(coverage, texel, piece * ok[index])
    for batch in item_batches(inner.length, FILL_PER_BATCH):
        tri, col, row, _ = _expand(inner.take(batch))
        texel = _flat(lo, tri, col, row, width)
        _accumulate(area, texel, weight[tri])
        _accumulate(coverage, texel, ok[tri].astype(np.float64))
    best[~ok] = -1
    return best


def _accumulate(area: np.ndarray, texel: np.ndarray, value: np.ndarray) -> None:
    """``area[texel] += value`` with repeated texels summed, over just the span of texels touched."""
    if len(texel):
        first = int(texel.min())
        sums = np.bincount(texel - first, value)
        area[first:first + len(sums)] += sums


def _scan_rows(local: np.ndarray, box: np.ndarray) -> tuple[_Strips, _Runs, _Runs]:
    """Clip every triangle to every texel row of its box and split the row into border runs (to intersect
    exactly) and one interior run (texels wholly inside). Returns (strips, border, inner), runs ordered by
    triangle."""
    tri = np.repeat(np.arange(len(local)), box[:, 1])
    row = np.arange(len(tri)) - np.repeat(np.cumsum(box[:, 1]) - box[:, 1], box[:, 1])
    start = local[tri]                                       # (R, 3, 2)
    x0, y0 = start[..., 0], start[..., 1]
    edge = np.roll(start, -1, axis=1) - start
    dx, dy = edge[..., 0], edge[..., 1]
    sign = np.sign(dx[:, 0] * dy[:, 1] - dy[:, 0] * dx[:, 1])
    bottom, top = row[:, None].astype(np.float64), row[:, None] + 1.0

    # The edges clipped to the strip bottom ≤ y ≤ top; their ends give the triangle's x extent in the row.
    t_lo, t_hi = _strip_clip(y0, dy, bottom, top)
    valid = t_hi >= t_lo
    xa, xb = x0 + t_lo * dx, x0 + t_hi * dx
    strips = _Strips(xa, xb, np.where(valid, dy * (t_hi - t_lo), 0.0), sign)
    has_any = valid.any(axis=1)                              # else the row is left empty: [0, -1]
    x_min = np.where(has_any, corner_min(np.where(valid, np.minimum(xa, xb), np.inf)), 0.0)
    x_max = np.where(has_any, corner_max(np.where(valid, np.maximum(xa, xb), -np.inf)), 0.0)
    first, last = np.floor(x_min).astype(np.int64), np.ceil(x_max).astype(np.int64) - 1
    first, last = np.clip(first, 0, box[tri, 0] - 1), np.minimum(last, box[tri, 0] - 1)

    # Texels wholly inside: the strip lies within the triangle's y range and x ≥ left(y), x + 1 ≤ right(y) on
    # both strip lines (the triangle ∩ strip is convex, so its corners decide).
    left_b, right_b = _line_extent(x0, y0, dx, dy, bottom)
    left_t, right_t = _line_extent(x0, y0, dx, dy, top)
    within = (corner_min(y0) <= row) & (corner_max(y0) >= row + 1)
    inner_first = np.ceil(np.where(within, np.maximum(left_b, left_t), 0.0)).astype(np.int64)
    inner_last = np.floor(np.where(within, np.minimum(right_b, right_t), 0.0)).astype(np.int64) - 1
    inner_first, inner_last = np.maximum(inner_first, first), np.minimum(inner_last, last)
    has_inner = within & (inner_last >= inner_first)
    inner_first = np.where(has_inner, inner_first, last + 1)
    inner_last = np.where(has_inner, inner_last, last)

    strip = np.arange(len(tri))
    inner = _Runs(tri, row, inner_first, inner_last - inner_first + 1, strip).take(has_inner)
    border = _Runs(*(np.repeat(a, 2) for a in (tri, row)),                   # left, then right of the interior
                   np.stack([first, inner_last + 1], axis=1).ravel(),
                   np.stack([inner_first - first, last - inner_last], axis=1).ravel(),
                   np.repeat(strip, 2))
    return strips, border.take(border.length > 0), inner


def _strip_clip(y0: np.ndarray, dy: np.ndarray, bottom, top) -> tuple[np.ndarray, np.ndarray]:
    """Parameter range [t_lo, t_hi] ⊂ [0, 1] of the edges y0 + t·dy inside bottom ≤ y ≤ top (empty: t_hi < t_lo)."""
    moving = dy != 0
    step = np.where(moving, dy, 1.0)
    t_a, t_b = (bottom - y0) / step, (top - y0) / step
    t_lo = np.where(moving, np.maximum(np.minimum(t_a, t_b), 0.0), 0.0)
    flat_inside = (y0 >= bottom) & (y0 <= top)
    t_hi = np.where(moving, np.minimum(np.maximum(t_a, t_b), 1.0), np.where(flat_inside, 1.0, -1.0))
    return t_lo, t_hi


def _line_extent(x0, y0, dx, dy, y) -> tuple[np.ndarray, np.ndarray]:
    """(R,) leftmost and rightmost x where the triangle's slanted edges cross the line ``y`` (R, 1); ±inf if none.
    (A horizontal edge's ends lie on its slanted neighbours, so they need no separate case.)"""
    moving = dy != 0
    crosses = moving & (y >= np.minimum(y0, y0 + dy)) & (y <= np.maximum(y0, y0 + dy))
    x = x0 + (y - y0) * np.divide(dx, dy, out=np.zeros_like(dx), where=moving)
    return corner_min(np.where(crosses, x, np.inf)), corner_max(np.where(crosses, x, -np.inf))


def _expand(runs: _Runs) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(triangle, column, row, strip) of every texel in ``runs``."""
    step = np.arange(runs.length.sum()) - np.repeat(np.cumsum(runs.length) - runs.length, runs.length)
    tri, col, row, strip = (np.repeat(a, runs.length) for a in (runs.tri, runs.col, runs.row, runs.strip))
    return tri, col + step, row, strip


def _flat(lo: np.ndarray, tri: np.ndarray, col: np.ndarray, row: np.ndarray, width: int) -> np.ndarray:
    """Flat texel index of box-frame texel (col, row) of triangle ``tri``."""
    return (lo[tri, 1] + row) * width + lo[tri, 0] + col


def _border_pieces(strips: _Strips, lo: np.ndarray, runs: _Runs, width: int):
    """(triangle, flat texel, piece in texels²) for the texels of ``runs`` with a positive piece.

    Green's theorem on the edges already clipped to the texel's row: piece = Σ dy · mean of clamp(x − col, 0, 1)
    along each clipped edge."""
    tri, col, row, strip = _expand(runs)
    xa, xb = strips.xa[strip] - col[:, None], strips.xb[strip] - col[:, None]
    mean_clamped = _mean_ramp(xa, xb) - _mean_ramp(xa - 1.0, xb - 1.0)
    piece = np.clip((strips.dy[strip] * mean_clamped).sum(axis=1) * strips.sign[strip], 0.0, 1.0)
    keep = np.flatnonzero(piece > 0)
    tri = tri[keep]
    return tri, _flat(lo, tri, col[keep], row[keep], width), piece[keep]


def _mean_ramp(ua: np.ndarray, ub: np.ndarray) -> np.ndarray:
    """Mean of max(u, 0) over u running linearly from ``ua`` to ``ub``."""
    high, low = np.maximum(ua, ub), np.minimum(ua, ub)
    crossing = (high > 0) & (low < 0)
    out = np.divide(high * high, 2.0 * (high - low), out=np.zeros_like(high), where=crossing)
    return np.where(low >= 0, 0.5 * (high + low), out)


def _keep_largest(best: np.ndarray, best_piece: np.ndarray, index: np.ndarray, texel: np.ndarray,
                  piece: np.ndarray) -> None:
    """Update ``best`` / ``best_piece`` (n,) with each triangle's largest piece in this batch (``index`` sorted)."""
    if len(index) == 0:
        return
    starts = np.flatnonzero(np.r_[True, index[1:] != index[:-1]])
    peak = np.maximum.reduceat(piece, starts)
    at_peak = np.flatnonzero(piece == np.repeat(peak, np.diff(np.r_[starts, len(index)])))
    first = at_peak[np.r_[True, index[at_peak][1:] != index[at_peak][:-1]]]
    better = piece[first] > best_piece[index[first]]
    best[index[first][better]] = texel[first][better]
    best_piece[index[first][better]] = piece[first][better]
