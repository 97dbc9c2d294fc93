"""The surface point at the centre of every texel: where the map's triangles put the texel's UV centre in the
world. The gathering passes keep a texel's sample points to the side of a wall its centre lies on
(``gather.TexelGatherer._separated``): a texel wider than a wall is thick straddles it, and its points on the
other side belong to another room.
"""

from __future__ import annotations

import numpy as np


PAIRS_PER_BATCH = 1 << 20
"""(triangle, texel) candidate pairs tested at once (~ 100 B each)."""

_INSIDE = -1e-7
"""Barycentric slack (in units of the triangle) that lets a centre on a shared edge count as covered."""


def texel_centres(texel_uv: np.ndarray, corners_m: np.ndarray, width: int, height: int) -> np.ndarray:
    """(height·width, 3) float32 the world point at each texel's UV centre (x + ½, y + ½ in texel coordinates) of
    one map whose triangles have per-corner ``texel_uv`` (T, 3, 2) in texels and ``corners_m`` (T, 3, 3); NaN
    where no triangle covers the centre (the gutter, and border texels that triangles cover only in part). A
    centre that two triangles cover (on their shared edge) takes the later one's point: the same point."""
    out = np.full((height * width, 3), np.nan, np.float32)
    uv = texel_uv.astype(np.float64)
    lo = np.floor(uv.min(axis=1) - 0.5).astype(np.int64) + 1  # the first texel whose centre ≥ the corner's least
    hi = np.floor(uv.max(axis=1) - 0.5).astype(np.int64)      # the last one whose centre ≤ its largest
    lo = np.maximum(lo, 0)
    hi = np.minimum(hi, (width - 1, height - 1))
    span = np.maximum(hi - lo + 1, 0)
    count = span[:, 0] * span[:, 1]
    triangles = np.flatnonzero(count > 0)
    if len(triangles) == 0:
        return out
    ends = np.cumsum(count[triangles])
    start = 0
    while start < len(triangles):
        stop = int(np.searchsorted(ends, (ends[start] - count[triangles[start]]) + PAIRS_PER_BATCH, side="right"))
        stop = max(stop, start + 1)
        _fill(out, triangles[start:stop], uv, corners_m, lo, span, count, width)
        start = stop
    return out


def _fill(out: np.ndarray, triangles: np.ndarray, uv: np.ndarray, corners_m: np.ndarray, lo: np.ndarray,
          span: np.ndarray, count: np.ndarray, width: int) -> None:
    """Write the covered centres of ``triangles``' candidate texels (their bounding boxes ``lo`` + ``span``)."""
    n = count[triangles]
    tri = np.repeat(triangles, n)
    k = np.arange(int(n.sum())) - np.repeat(np.cumsum(n) - n, n)  # the pair's number in its triangle's box
    sx = span[tri, 0]
    x = lo[tri, 0] + k % sx
    y = lo[tri, 1] + k // sx
    a, b, c = uv[tri, 0], uv[tri, 1], uv[tri, 2]
    e1, e2 = b - a, c - a
    px, py = x + 0.5 - a[:, 0], y + 0.5 - a[:, 1]
    det = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    ok = det != 0
    safe = np.where(ok, det, 1.0)
    b1 = (px * e2[:, 1] - py * e2[:, 0]) / safe
    b2 = (e1[:, 0] * py - e1[:, 1] * px) / safe
    inside = ok & (b1 >= _INSIDE) & (b2 >= _INSIDE) & (b1 + b2 <= 1 - _INSIDE)
    tri, b1, b2, texel = tri[inside], b1[inside, None], b2[inside, None], (y * width + x)[inside]
    p = corners_m[tri].astype(np.float64)
    out[texel] = p[:, 0] + b1 * (p[:, 1] - p[:, 0]) + b2 * (p[:, 2] - p[:, 0])


WALL_RISE_TEXELS = 1.0
"""How high above the surface, in texels of its map, a blocker must reach to separate a point from its texel's
centre: a wall does, a switch plate, a skirting board or a rug's edge does not (a path along the surface goes
round those, and the light on their two sides is the same)."""


def separated(embree, map_rows: np.ndarray, centre_m: np.ndarray, offset_m: float, position: np.ndarray,
              normal: np.ndarray, texel: np.ndarray, texel_m: np.ndarray) -> tuple[np.ndarray, int]:
    """((n,) bool, rays cast): whether a wall stands between each surface point ``position`` (3, n) float32,
    already lifted ``offset_m`` off its face along its front ``normal`` (3, n), and the centre of its ``texel``
    (n,) (``centre_m`` (texels + 1, 3), lifted the same way), in the scene ``embree`` of a plan whose ``map_rows``
    (4, T + 1) int32 (its ``MAP`` columns, one row each) give each hit's map. A wall blocks the straight segment
    between them both just off the surface and ``WALL_RISE_TEXELS`` texels (``texel_m`` (n,) m each) above it. A
    segment is blocked by a front face, or by a back face of another object's map: the point's own object's back
    faces are passed through, as a chord of a convex surface dips below it. A point whose texel has no centre
    (NaN) is never separated."""
    n = len(texel)
    out = np.zeros(n, bool)
    centre = centre_m[texel].T + normal * np.float32(offset_m)
    gap = centre - position
    distance = np.sqrt((gap * gap).sum(axis=0))
    test = np.flatnonzero(np.isfinite(distance) & (distance > 0))
    if len(test) == 0:
        return out, 0
    direction = np.ascontiguousarray(gap[:, test] / distance[test])
    reach = (distance[test] * np.float32(1 - 1e-4)).astype(np.float32)
    blocked = _blocked(embree, map_rows, position[:, test], direction, reach, texel[test])
    rays = len(test)
    low = test[blocked]
    if len(low):
        rise = normal[:, low] * (WALL_RISE_TEXELS * texel_m[low]).astype(np.float32)
        blocked[blocked] = _blocked(embree, map_rows, position[:, low] + rise, direction[:, blocked],
                                    reach[blocked], texel[low])
        rays += len(low)
    out[test] = blocked
    return out, rays


def _blocked(embree, map_rows: np.ndarray, origin: np.ndarray, direction: np.ndarray, reach: np.ndarray,
             texel: np.ndarray) -> np.ndarray:
    """(n,) whether the segments from ``origin`` (3, n) along unit ``direction`` (3, n) for ``reach`` (n,) m meet
    a front face, or a back face of a map other than that of ``texel`` (n,) (see ``separated``)."""
    hit = embree.run(np.ascontiguousarray(origin.T), np.ascontiguousarray(direction.T), output=1, dists=reach)
    rows = np.add(hit["primID"], 1, dtype=np.intp)
    facing = (direction * hit["Ng"].T).sum(axis=0)
    front, back = (rows > 0) & (facing < 0), (rows > 0) & (facing >= 0)
    first, width, _, y_max = np.take(map_rows, rows, axis=1)
    own = (texel >= first) & (texel < first + width * (y_max + 1))
    return front | (back & ~own)
