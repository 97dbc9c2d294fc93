"""Lightmap charts of a dense mesh by projection, in time linear in its face count.

xatlas grows every chart one face at a time and re-fits the whole chart at each step, so charting a scan of a
million triangles takes it minutes. A dense mesh (a scan, a sculpt, a subdivided surface) is charted here instead:

1. each face is given one of the six axis directions (±x, ±y, ±z): the one nearest its normal smoothed over its
   neighbourhood (``SMOOTHING_ROUNDS`` of face → vertex → face averaging), so that the noise of a scan does not
   scatter a surface into specks; a face that faces that axis by less than ``MIN_FACING`` takes its own normal's;
2. the mesh is cut into compact cells of at most ``CELL_FACES`` faces (``spatial_cells``); a chart is
   a set of edge-connected faces of one cell and one direction, and charts of fewer than ``MIN_CHART_FACES``
   faces join a neighbour where they face its projection direction (each chart costs a gutter in the map);
3. each chart is projected onto the plane across its area-weighted mean normal when all its faces face that normal
   by at least ``MIN_FACING``, else across its axis, so every face keeps a positive orientation in UV: a chart
   can then overlap itself only where it folds over at a larger scale;
4. such folds are found (a face on a chart's border whose centroid lies inside another face of the chart) and
   the chart is halved until none is left.

UVs are in the mesh's own units (a UV length of 1 is a length of 1 on the surface, shortened by the projection's
cosine across the slope): ``unwrap`` scales them to texels and has xatlas pack the charts.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .corners import corner_max, corner_mean, corner_min
from .sampling import normalized, orthonormal_basis

CELL_FACES = 4000
"""Faces per cell: a chart never spans more (bounding each chart's size and the chance that it folds over)."""

SMOOTHING_ROUNDS = 2
"""Rounds of face → vertex → face normal averaging before the directions are chosen."""

MIN_FACING = 0.2
"""The least cosine between a face's normal and its chart's projection direction (a UV area of at least this
fraction of the face's area)."""

MIN_CHART_FACES = 16
"""Charts of fewer faces are joined to a neighbour where they face its direction (``_merge_small``)."""

FLAT_RADIANS = 1e-3
"""Charts whose faces all lie within this angle of their projection direction are not tested for folds."""

_CELLS_PER_FACE = 8.0
"""The most grid cells per face, on average over a chart, that the fold test bins faces into."""

_TESTS_PER_FACE = 64
"""The most centroid-in-face tests per face of a chart that the fold test makes; a chart that would need more
(one of long slivers) is halved instead."""

_AXES = np.concatenate([np.eye(3), -np.eye(3)])


class Charts(NamedTuple):
    """``uv`` (T, 3, 2) float64 per-corner UVs in mesh units, ``chart`` (T,) int64 chart index, −1 for a face of
    zero area (left out of every chart), ``count`` charts, ``border`` the summed length of their borders in UV
    (mesh units: what a gutter of a given width costs in map area)."""

    uv: np.ndarray
    chart: np.ndarray
    count: int
    border: float


def projection_charts(positions: np.ndarray, triangles: np.ndarray) -> Charts:
    """Chart the mesh ``positions`` (V, 3), ``triangles`` (T, 3) as the module describes."""
    corners = positions[triangles].astype(np.float64)
    cross = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    length = np.linalg.norm(cross, axis=1)
    solid = length > 0
    normal = np.zeros_like(cross)
    normal[solid] = cross[solid] / length[solid, None]
    direction = _directions(normal, cross, triangles, len(positions))
    cell = np.empty(len(triangles), np.int64)
    for i, faces in enumerate(spatial_cells(corner_mean(corners), CELL_FACES)):
        cell[faces] = i
    first, second, first_edge = _shared_edges(triangles)
    group = np.where(solid, cell * len(_AXES) + direction, -1)
    chart = _components(group, first, second)
    across = _projection_directions(normal[solid], cross[solid], chart[solid], direction[solid])
    chart = _merge_small(chart, first, second, normal, across)
    uv = np.zeros(corners.shape[:2] + (2,))
    uv[solid] = _project(corners[solid], across[chart[solid]])
    # a flat chart (a fan of slivers on a cylinder's cap, say) cannot fold: where its faces overlap they overlap
    # on the surface too, within its size times FLAT_RADIANS, and receive the same light
    worst = _least_facing(normal[solid], chart[solid], across)
    suspect = np.flatnonzero(solid & (worst[chart] < np.cos(FLAT_RADIANS)))  # charts not yet known not to fold
    while len(suspect):
        checked = np.zeros(int(chart.max()) + 1, bool)
        checked[chart[suspect]] = True
        faces = np.flatnonzero(solid & checked[np.maximum(chart, 0)])
        suspect = faces[_folded(uv[faces], chart[faces], _rim(chart, first, second, checked)[faces])]
        if len(suspect):
            group[suspect] = _halves(chart[suspect], uv[suspect], int(group.max()) + 1)
            local = np.full(len(group), -1)
            local[suspect] = np.arange(len(suspect))
            inner = (local[first] >= 0) & (local[second] >= 0)
            halves = _components(group[suspect], local[first[inner]], local[second[inner]])
            halves_across = _projection_directions(normal[suspect], cross[suspect], halves, direction[suspect])
            chart[suspect] = chart.max() + 1 + halves
            uv[suspect] = _project(corners[suspect], halves_across[halves])
    chart[solid] = np.unique(chart[solid], return_inverse=True)[1]
    return Charts(uv, chart, int(chart.max(initial=-1)) + 1, _border_length(uv, chart, first, second, first_edge))


def spatial_cells(centroids: np.ndarray, max_faces: int) -> list[np.ndarray]:
    """Split the faces with ``centroids`` (T, 3) into ceil(T / max_faces) compact cells of near-equal face count,
    by halving each cell at a face-count quantile along the longest side of its bounding box (a k-d tree cut).

    Returns the cells as sorted arrays of face indices; together they hold every face once."""
    count = len(centroids)
    rows = np.ascontiguousarray(centroids.T)                 # (3, T): reductions along a row are fast
    parts = max(1, -(-count // max(1, max_faces)))
    out = []
    todo = [(np.arange(count), parts)]
    while todo:
        faces, k = todo.pop()
        if k == 1:
            out.append(np.sort(faces))
            continue
        points = rows[:, faces]
        axis = int(np.argmax(points.max(axis=1) - points.min(axis=1)))
        left = k // 2
        cut = len(faces) * left // k
        order = np.argpartition(points[axis], cut) if 0 < cut < len(faces) else np.arange(len(faces))
        todo.append((faces[order[cut:]], k - left))
        todo.append((faces[order[:cut]], left))
    return out


def _directions(normal: np.ndarray, cross: np.ndarray, triangles: np.ndarray, vertices: int) -> np.ndarray:
    """Index into ``_AXES`` of each face's direction (see the module)."""
    smooth = cross
    for _ in range(SMOOTHING_ROUNDS):
        at_vertex = np.stack([np.bincount(triangles.ravel(), np.repeat(smooth[:, k], 3), vertices)
                              for k in range(3)], axis=1)
        smooth = corner_mean(at_vertex[triangles])
    direction = np.argmax(np.concatenate([smooth, -smooth], axis=1), axis=1)
    facing = np.concatenate([normal, -normal], axis=1)
    astray = facing[np.arange(len(normal)), direction] < MIN_FACING
    direction[astray] = np.argmax(facing[astray], axis=1)
    return direction


def _shared_edges(triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pairs of faces (first, second) that share an edge (at a non-manifold edge, faces in a row), and which edge
    of ``first`` it is (k: from corner k to corner k + 1)."""
    edges = np.sort(triangles[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1).astype(np.int64)
    key = edges[:, 0] * (int(triangles.max(initial=0)) + 1) + edges[:, 1]
    order = np.argsort(key, kind="stable")
    pair = np.flatnonzero(key[order][1:] == key[order][:-1])
    return order[pair] // 3, order[pair + 1] // 3, order[pair] % 3


def _components(group: np.ndarray, first: np.ndarray, second: np.ndarray) -> np.ndarray:
    """Chart index 0 … C − 1 of each face: the connected components of the links first–second between faces of
    one ``group`` ≥ 0; −1 where ``group`` is −1. Each link hooks the larger label under the smaller, then labels
    jump to their roots, until no link joins two labels."""
    same = (group[first] == group[second]) & (group[first] >= 0)
    first, second = first[same], second[same]
    label = np.arange(len(group))
    while True:
        a, b = label[first], label[second]
        apart = a != b
        if not apart.any():
            break
        first, second, a, b = first[apart], second[apart], a[apart], b[apart]
        np.minimum.at(label, np.maximum(a, b), np.minimum(a, b))
        while True:
            root = label[label]
            if np.array_equal(root, label):
                break
            label = root
    chart = np.full(len(group), -1, np.int64)
    keep = group >= 0
    chart[keep] = np.unique(label[keep], return_inverse=True)[1]
    return chart


def _border_length(uv: np.ndarray, chart: np.ndarray, first: np.ndarray, second: np.ndarray,
                   first_edge: np.ndarray) -> float:
    """The summed UV length of the charts' borders: all edges of the charted faces, less both sides of each edge
    two faces of one chart share (one projection gives both sides the same length)."""
    charted = chart >= 0
    edges = np.linalg.norm(np.roll(uv[charted], -1, axis=1) - uv[charted], axis=2)
    inner = (chart[first] == chart[second]) & charted[first]
    shared = uv[first[inner], (first_edge[inner] + 1) % 3] - uv[first[inner], first_edge[inner]]
    return float(edges.sum() - 2.0 * np.linalg.norm(shared, axis=1).sum())


def _rim(chart: np.ndarray, first: np.ndarray, second: np.ndarray, charts: np.ndarray) -> np.ndarray:
    """(T,) bool: the faces of the charts marked in ``charts`` (C,) that share fewer than three edges with faces of
    their chart (``first``–``second``: the faces that share an edge); False for all other faces."""
    marked = np.r_[charts, False]                            # faces of no chart (−1) look up the last entry
    inner = (chart[first] == chart[second]) & marked[chart[first]]
    shared = np.bincount(first[inner], minlength=len(chart)) + np.bincount(second[inner], minlength=len(chart))
    return marked[chart] & (shared < 3)


def _projection_directions(normal: np.ndarray, cross: np.ndarray, chart: np.ndarray,
                           direction: np.ndarray) -> np.ndarray:
    """(C, 3) the unit direction each chart is projected along (see the module), for faces in charts ``chart``
    (all of each chart's faces)."""
    count = int(chart.max(initial=-1)) + 1
    mean = normalized(np.stack([np.bincount(chart, cross[:, k], count) for k in range(3)])).T
    worst = _least_facing(normal, chart, mean)
    axis = np.zeros(count, np.int64)
    axis[chart] = direction
    return np.where((worst >= MIN_FACING)[:, None], mean, _AXES[axis])


def _least_facing(normal: np.ndarray, chart: np.ndarray, across: np.ndarray) -> np.ndarray:
    """(C,) per chart the least cosine between a face's ``normal`` (n, 3) and its chart's direction ``across``
    (C, 3), for faces in charts ``chart`` (n,); +inf for a chart without faces."""
    worst = np.full(len(across), np.inf)
    np.minimum.at(worst, chart, np.einsum("ij,ij->i", normal, across[chart]))
    return worst


def _project(corners: np.ndarray, across: np.ndarray) -> np.ndarray:
    """Per-corner UVs (n, 3, 2) of faces with ``corners`` (n, 3, 3) projected along their ``across`` (n, 3) unit
    directions, oriented so that a face facing its direction turns counter-clockwise in UV."""
    tangent, bitangent = orthonormal_basis(across.T)
    return np.stack([np.einsum("tcj,jt->tc", corners, tangent), np.einsum("tcj,jt->tc", corners, bitangent)],
                    axis=-1)


def _merge_small(chart: np.ndarray, first: np.ndarray, second: np.ndarray, normal: np.ndarray,
                 across: np.ndarray) -> np.ndarray:
    """``chart`` (faces of no chart −1) with each chart of fewer than MIN_CHART_FACES faces joined to its largest
    edge neighbour, where all its faces face that neighbour's ``across`` direction by MIN_FACING: the specks that
    the scan's noise leaves along the border of two directions would each cost a chart's gutter."""
    size = np.bincount(chart[chart >= 0], minlength=len(across))
    a, b = chart[first], chart[second]
    link = (a != b) & (a >= 0) & (b >= 0)
    small, large = np.concatenate([a[link], b[link]]), np.concatenate([b[link], a[link]])
    keep = (size[small] < MIN_CHART_FACES) & (size[large] >= MIN_CHART_FACES)
    small, large = small[keep], large[keep]
    order = np.lexsort((-size[large], small))
    small, large = small[order], large[order]
    head = np.flatnonzero(np.diff(small, prepend=-1))        # each small chart's largest neighbour
    target = np.full(len(across), -1)
    target[small[head]] = large[head]
    target = np.r_[target, -1]                               # faces of no chart (−1) look up the last entry
    moving = np.flatnonzero(target[chart] >= 0)
    facing = np.einsum("ij,ij->i", normal[moving], across[target[chart[moving]]]) >= MIN_FACING
    target[chart[moving[~facing]]] = -1
    moving = np.flatnonzero(target[chart] >= 0)
    joined = chart.copy()
    joined[moving] = target[chart[moving]]
    return joined


def _folded(uv: np.ndarray, chart: np.ndarray, rim: np.ndarray) -> np.ndarray:
    """(n,) bool for faces with ``uv`` (n, 3, 2) in charts ``chart`` (n,) ≥ 0, those given being all of each chart's
    faces, ``rim`` (n,) marking the faces on their chart's border: whether the face's chart folds over itself.

    Where a chart whose faces all keep their orientation overlaps itself, the border of the doubly covered region
    is the chart's own border, so a rim face lies over another face of the chart there: a chart folds when a rim
    face's centroid lies strictly inside another of its faces (overlaps narrower than about a face are missed), or
    when testing that would take more than _TESTS_PER_FACE tests per face.
    Faces are binned by their UV boxes into a grid per chart with cells of the chart's mean face size (coarser
    where the boxes would cover more than _CELLS_PER_FACE cells per face), so each centroid is tested against the
    few faces whose boxes share its cell."""
    _, first, index = np.unique(chart, return_index=True, return_inverse=True)
    count = len(first)
    e1, e2 = uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]
    area = 0.5 * (e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    faces = np.bincount(index, minlength=count)
    cell = np.maximum(np.sqrt(np.bincount(index, area, count) / faces), 1e-300)
    origin = uv[first, 0]                                    # a corner of each chart: grid coordinates stay small
    box_low, box_high = corner_min(uv), corner_max(uv)
    low, high = _grid(box_low, index, origin, cell), _grid(box_high, index, origin, cell)
    # slivers (a fan of long thin faces) have boxes far larger than their area: coarser cells bound the work
    per_face = np.bincount(index, np.prod(high - low + 1, axis=1), count) / faces
    cell *= np.sqrt(np.maximum(per_face / _CELLS_PER_FACE, 1.0))
    low, high = _grid(box_low, index, origin, cell), _grid(box_high, index, origin, cell)
    base = low.min(axis=0, initial=0)
    low, high = low - base, high - base
    columns, rows = high.max(axis=0, initial=0) + 1
    span = high - low + 1
    cells = span[:, 0] * span[:, 1]
    # every (face, cell) its box covers, keyed (chart, row, column)
    owner = np.repeat(np.arange(len(uv)), cells)
    step = np.arange(len(owner)) - np.repeat(np.cumsum(cells) - cells, cells)
    key = ((index[owner] * rows + low[owner, 1] + step // span[owner, 0]) * columns
           + low[owner, 0] + step % span[owner, 0])
    order = np.argsort(key)
    key, owner = key[order], owner[order]
    point = np.flatnonzero(rim)
    centroid = corner_mean(uv[point])
    at = _grid(centroid, index[point], origin, cell) - base
    point_key = (index[point] * rows + at[:, 1]) * columns + at[:, 0]
    start, stop = np.searchsorted(key, point_key), np.searchsorted(key, point_key, side="right")
    hits = stop - start
    # a chart of slivers whose boxes overlap in bulk would cost up to faces² tests: it counts as folded (is halved)
    costly = np.bincount(index[point], hits, count) > _TESTS_PER_FACE * faces
    hits[costly[index[point]]] = 0
    pair = np.repeat(np.arange(len(point)), hits)
    other = owner[np.arange(len(pair)) - np.repeat(np.cumsum(hits) - hits, hits) + np.repeat(start, hits)]
    candidate = other != point[pair]
    pair, other = pair[candidate], other[candidate]
    inside = _strictly_inside(centroid[pair], uv[other], area[other])
    folded = costly
    folded[index[point[pair[inside]]]] = True
    return folded[index]


def _grid(xy: np.ndarray, chart: np.ndarray, origin: np.ndarray, cell: np.ndarray) -> np.ndarray:
    """Grid cell (n, 2) int64 of points ``xy`` (n, 2) of charts ``chart`` (n,) in their chart's grid of ``cell``
    (C,) sides from ``origin`` (C, 2)."""
    return np.floor((xy - origin[chart]) / cell[chart, None]).astype(np.int64)


def _strictly_inside(p: np.ndarray, tri: np.ndarray, area: np.ndarray) -> np.ndarray:
    """Whether each point p (n, 2) lies inside its triangle (n, 3, 2) of signed ``area`` (n,) > 0, by more than a
    millionth of the triangle's area from each edge (points on a shared edge or corner are not inside)."""
    inside = area > 0
    for i in range(3):
        a, b = tri[:, i], tri[:, (i + 1) % 3]
        edge = 0.5 * ((b[:, 0] - a[:, 0]) * (p[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (p[:, 0] - a[:, 0]))
        inside &= edge > 1e-6 * area
    return inside


def _halves(chart: np.ndarray, uv: np.ndarray, first_group: int) -> np.ndarray:
    """A new group for each face (all faces of some charts ``chart``, UVs ``uv``): per chart, two groups from
    ``first_group`` on, the faces on either side of the median UV centroid along the chart's longer side."""
    group = np.empty(len(chart), np.int64)
    centroid = corner_mean(uv)
    for i, c in enumerate(np.unique(chart)):
        mine = np.flatnonzero(chart == c)
        points = centroid[mine]
        axis = int(np.argmax(points.max(axis=0) - points.min(axis=0)))
        upper = points[:, axis] > np.median(points[:, axis])
        if upper.all() or not upper.any():                   # centroids in a line across that side
            upper = np.arange(len(mine)) >= len(mine) // 2
        group[mine] = first_group + 2 * i + upper
    return group
