"""Exact world-space surface area inside every lightmap texel.

Each triangle's UV footprint is intersected with every texel of its bounding box. The intersection area comes from
Green's theorem along the triangle's own edges only: for the texel [0, 1]² (texel-local coordinates),

    area(T ∩ texel) = ∮_∂T clamp(x, 0, 1) · [0 ≤ y ≤ 1] dy,

so no polygon clipping with variable vertex counts is needed and shared edges are never counted twice. Texels whose
four corners lie inside the triangle get 1 texel² without that work, texels wholly outside are dropped. A triangle's
world area is then split over its texels in proportion to its pieces (so each triangle deposits exactly its world
area), and a triangle whose pieces add up to (almost) nothing puts its whole area into one texel.

Conventions (shared with the tracer): arrays are (H, W) indexed [y, x], row 0 is v in [0, 1/H); a UV (u, v) lies in
texel x = floor(u·W), y = floor(v·H); flat index y·W + x.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .scene import MeshObject
from .unwrap import Atlas

PAIRS_PER_CHUNK = 1 << 19
"""(triangle, texel) pairs handled at once: bounds the temporary memory (~ 250 B per pair)."""

MIN_PIECES_TEXEL2 = 1e-12
"""A triangle whose UV pieces add up to less than this many texels² puts its whole area into its fallback texel."""


@dataclass
class TexelGrid:
    """Per-texel surface areas of one object's lightmap.

    ``area_m2``: (H, W) float64 world-space area of the surface inside each texel, m².
    ``covered``: (H, W) bool, ``area_m2 > 0``.
    ``fallback_texel``: (T,) int32 flat index (y·W + x) of a texel each triangle covers: the texel holding its
    largest UV piece, or, for a triangle with (almost) zero UV area, the texel of its UV centroid, which then holds
    its whole area. It is covered for every triangle of positive world area; for a triangle of zero world area it
    is the texel of its UV centroid and may be uncovered (such triangles receive no photons).
    """

    width: int
    height: int
    area_m2: np.ndarray
    covered: np.ndarray
    fallback_texel: np.ndarray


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
    lo = np.floor(tex.min(axis=1)).astype(np.int64)
    hi = np.ceil(tex.max(axis=1)).astype(np.int64) - 1
    lo = np.minimum(lo, (width - 1, height - 1))
    hi = np.clip(hi, lo, (width - 1, height - 1))
    box = hi - lo + 1                                        # (T, 2) bounding box size in texels
    centroid = np.minimum(np.floor(tex.mean(axis=1)).astype(np.int64), (width - 1, height - 1))
    fallback = centroid[:, 1] * width + centroid[:, 0]

    area = np.zeros(width * height, np.float64)
    todo = np.flatnonzero(world > 0)
    pairs = box[todo, 0] * box[todo, 1]
    local = tex - lo[:, None, :]                             # corners relative to the bounding box, texels
    unresolved = []
    for group in _chunks(pairs):
        tris = todo[group]
        if len(tris) == 1 and pairs[group[0]] > PAIRS_PER_CHUNK:
            t = tris[0]
            total, best = _big_triangle_summary(local[t], lo[t], box[t], width)
            if total > MIN_PIECES_TEXEL2:
                fallback[t] = best
                for texel, piece in _big_triangle_pieces(local[t], lo[t], box[t], width):
                    area += np.bincount(texel, piece * (world[t] / total), minlength=area.size)
            else:
                unresolved.append(tris)
            continue
        index, texel, piece = _pieces(local[tris], lo[tris], box[tris], width)
        total = np.bincount(index, piece, minlength=len(tris))
        ok = total > MIN_PIECES_TEXEL2
        weight = np.divide(world[tris], total, out=np.zeros(len(tris)), where=ok)
        area += np.bincount(texel, piece * weight[index], minlength=area.size)
        fallback[tris[ok]] = _largest_piece_texel(index, texel, piece, len(tris))[ok]
        unresolved.append(tris[~ok])
    if unresolved:
        lost = np.concatenate(unresolved)
        area += np.bincount(fallback[lost], world[lost], minlength=area.size)

    area = area.reshape(height, width)
    return TexelGrid(width, height, area, area > 0, fallback.astype(np.int32))


def _chunks(pairs: np.ndarray):
    """Yield index arrays of consecutive triangles whose pair counts sum to at most ``PAIRS_PER_CHUNK`` (a triangle
    with more pairs comes alone)."""
    ends = np.cumsum(pairs)
    start = 0
    while start < len(pairs):
        base = ends[start - 1] if start else 0
        stop = max(int(np.searchsorted(ends, base + PAIRS_PER_CHUNK, side="right")), start + 1)
        yield np.arange(start, stop)
        start = stop


def _pieces(local: np.ndarray, lo: np.ndarray, box: np.ndarray, width: int):
    """UV pieces of n triangles over their bounding boxes.

    ``local``: (n, 3, 2) corners relative to the box corner ``lo`` (n, 2) int; ``box``: (n, 2) box size in texels.
    Returns (index into the n triangles, flat texel, piece in texels²) of the pairs with a positive piece, ordered
    by triangle."""
    counts = box[:, 0] * box[:, 1]
    index = np.repeat(np.arange(len(local)), counts)
    cell = np.arange(len(index)) - np.repeat(np.cumsum(counts) - counts, counts)
    jx, jy = cell % box[index, 0], cell // box[index, 0]
    piece = _pair_pieces(local, index, jx, jy)
    keep = np.flatnonzero(piece > 0)
    index = index[keep]
    texel = (lo[index, 1] + jy[keep]) * width + lo[index, 0] + jx[keep]
    return index, texel, piece[keep]


def _big_triangle_pieces(local: np.ndarray, lo: np.ndarray, box: np.ndarray, width: int):
    """Yield (flat texel, piece) arrays for one triangle (``local`` (3, 2)) over sub-ranges of its box."""
    cells = int(box[0] * box[1])
    for start in range(0, cells, PAIRS_PER_CHUNK):
        cell = np.arange(start, min(start + PAIRS_PER_CHUNK, cells))
        jx, jy = cell % box[0], cell // box[0]
        piece = _pair_pieces(local[None], np.zeros(len(cell), np.int64), jx, jy)
        keep = np.flatnonzero(piece > 0)
        yield (lo[1] + jy[keep]) * width + lo[0] + jx[keep], piece[keep]


def _big_triangle_summary(local: np.ndarray, lo: np.ndarray, box: np.ndarray, width: int) -> tuple[float, int]:
    """(sum of the pieces, texel of the largest piece) of one big triangle."""
    total, best, best_piece = 0.0, -1, 0.0
    for texel, piece in _big_triangle_pieces(local, lo, box, width):
        total += piece.sum()
        if len(piece) and piece.max() > best_piece:
            best, best_piece = int(texel[np.argmax(piece)]), piece.max()
    return total, best


def _largest_piece_texel(index: np.ndarray, texel: np.ndarray, piece: np.ndarray, n: int) -> np.ndarray:
    """(n,) texel of each triangle's largest piece (-1 for triangles without pieces); ``index`` is sorted."""
    best = np.full(n, -1, np.int64)
    if len(index) == 0:
        return best
    starts = np.flatnonzero(np.r_[True, index[1:] != index[:-1]])
    peak = np.maximum.reduceat(piece, starts)
    at_peak = np.flatnonzero(piece == np.repeat(peak, np.diff(np.r_[starts, len(index)])))
    first = at_peak[np.r_[True, index[at_peak][1:] != index[at_peak][:-1]]]
    best[index[first]] = texel[first]
    return best


def _pair_pieces(local: np.ndarray, index: np.ndarray, jx: np.ndarray, jy: np.ndarray) -> np.ndarray:
    """(N,) area in texels² of triangle ``local[index]`` inside the texel [jx, jx+1) × [jy, jy+1) (same frame)."""
    # Edge functions e(X) = a·X.x + b·X.y + c, ≥ 0 inside (sign-corrected for clockwise triangles); per edge the
    # value at the texel's (0, 0) corner plus the smallest / largest change over the texel's four corners.
    edge = np.roll(local, -1, axis=1) - local                               # (n, 3, 2)
    orient = np.sign(edge[:, 0, 0] * edge[:, 1, 1] - edge[:, 0, 1] * edge[:, 1, 0])
    a, b = -edge[..., 1] * orient[:, None], edge[..., 0] * orient[:, None]
    c = -(a * local[..., 0] + b * local[..., 1])
    coef = np.stack([a, b, c, np.minimum(a, 0) + np.minimum(b, 0), np.maximum(a, 0) + np.maximum(b, 0)], axis=-1)
    g = coef[index]                                                          # (N, 3, 5)
    e00 = g[..., 0] * jx[:, None] + g[..., 1] * jy[:, None] + g[..., 2]
    inside = (e00 + g[..., 3] >= 0).all(axis=1) & (orient[index] != 0)
    border = np.flatnonzero(~inside & (e00 + g[..., 4] > 0).all(axis=1))

    piece = inside.astype(np.float64)
    i = index[border]
    start = local[i] - np.stack([jx[border], jy[border]], axis=-1)[:, None, :]  # (B, 3, 2) texel-local corners
    piece[border] = np.clip(_green(start, edge[i]) * orient[i], 0.0, 1.0)
    return piece


def _green(start: np.ndarray, edge: np.ndarray) -> np.ndarray:
    """(B,) ∮ clamp(x, 0, 1)·[0 ≤ y ≤ 1] dy along the 3 edges start + t·edge, t ∈ [0, 1], of (B, 3, 2) arrays."""
    x0, y0 = start[..., 0], start[..., 1]
    dx, dy = edge[..., 0], edge[..., 1]
    moving = dy != 0
    step = np.where(moving, dy, 1.0)
    t_a, t_b = -y0 / step, (1.0 - y0) / step
    t_lo = np.maximum(np.minimum(t_a, t_b), 0.0)
    t_hi = np.minimum(np.maximum(t_a, t_b), 1.0)
    span = np.where(moving, np.maximum(t_hi - t_lo, 0.0), 0.0)
    xa, xb = x0 + t_lo * dx, x0 + t_hi * dx
    mean_clamped = _mean_ramp(xa, xb) - _mean_ramp(xa - 1.0, xb - 1.0)
    return (dy * span * mean_clamped).sum(axis=1)


def _mean_ramp(ua: np.ndarray, ub: np.ndarray) -> np.ndarray:
    """Mean of max(u, 0) over u running linearly from ``ua`` to ``ub``."""
    high, low = np.maximum(ua, ub), np.minimum(ua, ub)
    crossing = (high > 0) & (low < 0)
    out = np.divide(high * high, 2.0 * (high - low), out=np.zeros_like(high), where=crossing)
    return np.where(low >= 0, 0.5 * (high + low), out)
