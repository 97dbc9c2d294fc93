"""Lightmap UVs for one object: the user's own UV layer, or an xatlas unwrap packed to a texel density.

xatlas's own "fit this resolution" estimate is far off (a 128² request can give 170 × 144), so sizes are met here:
the charts are computed once from the mesh (the slow part), then, when the atlas must fit a size, only the
resulting UV charts are re-packed by xatlas at smaller or larger scales (fast), keeping ``padding`` of gutter exact
in the final texels.

xatlas charts a mesh in time that grows with its face count times its chart size (minutes for a scan of a million
triangles), so a mesh of more than DENSE_FACES faces is charted by projection instead (``projection_charts``,
seconds) and xatlas only packs those charts.

Each chart's texels grown by ``padding`` rings never reach another chart, so ``dilate`` with that radius
fills gutters without bleeding. xatlas ignores faces below an absolute area, so it is handed the mesh in units of
its median triangle. Triangles it still leaves out of every chart (zero area) get all three UVs at the UV centroid
of a charted neighbour (a triangle sharing a vertex, else any charted one): they carry no area, and any lookup
lands in a covered texel next to them.

xatlas 0.0.11 can crash the process (SIGSEGV while packing) on some meshes, e.g. an exact 81,920-face icosphere;
run ``unwrap`` in a worker process (as ``bake`` does) so that a crash cannot take the caller down. Its atlases are
only destroyed once their task threads sleep, because destroying one can otherwise deadlock (see ``_run_xatlas``).
"""

from __future__ import annotations

import math
import os
import time
from typing import Callable

import numpy as np
import xatlas

from .corners import corner_max, corner_min
from .object_map import Atlas
from .projection_charts import Charts, projection_charts
from .scene import MeshObject
from .settings import UnwrapSettings
from .validation import MIN_RESOLUTION

FIT_TRIES = 8
"""How many re-packs may be tried to fit the charts into a size."""

DENSE_FACES = 20_000
"""Meshes of more faces are charted by projection (``projection_charts``) and only packed by xatlas: xatlas's own
charting took 54 s of CPU for the 69 k-triangle bunny scan, the projection 0.3 s."""

PACK_FILL = 0.45
"""The share of a packed map that xatlas's charts are expected to cover, a little below what they typically do
(the dragon scan's 46 %)."""

GUTTERED_FILL = 0.72
"""The share of a packed map that projection charts and a gutter of the padding's width along their borders
cover: 0.67–0.76 for the bunny, the dragon and a 1 M-triangle torus packed at 3000 and 4000 texels/m, where the
charts alone covered 0.48–0.61."""

_SHELF_GAP = 4.0
"""Texels between charts moved apart for xatlas (``_uv_mesh``)."""

_FILLED_ENOUGH = 0.93
"""A pack whose longest side is at least this share of the size it must fit is kept (the first pack's expected
fill varies by about ±6 % between meshes, ±3 % in the side)."""
_AIM = 0.965
"""The side a pack aims at, of the size it must fit: the middle of [_FILLED_ENOUGH, 1]."""
_NO_CHART = 0xFFFFFFFF


def unwrap(mesh: MeshObject, settings: UnwrapSettings) -> Atlas:
    """Lay out ``mesh``'s lightmap (the mesh and settings passed ``validation``).

    With ``mesh.lightmap_uv`` the user's UVs are used as they are (clamped to [0, 1]), on a square map of
    ``mesh.resolution`` texels, or (resolution 0) of the size that gives ``texels_per_unit`` on average, clamped to
    [MIN_RESOLUTION, max_resolution]. Otherwise xatlas unwraps the mesh with ``padding`` texels of gutter round
    each chart: at ``texels_per_unit`` (width ≠ height allowed), scaled down to fit ``max_resolution`` ×
    ``max_resolution`` when larger, or exactly ``mesh.resolution`` × ``mesh.resolution`` when that is set (it
    overrides max_resolution).

    Raises ValueError, naming the object, when user UVs have zero area or the charts cannot fit the size.
    """
    if mesh.lightmap_uv is not None:
        return _existing_uv(mesh, settings.texels_per_unit, settings.max_resolution)
    return _xatlas_unwrap(mesh, settings.texels_per_unit, settings.max_resolution, settings.padding)


def _existing_uv(mesh: MeshObject, texels_per_unit: float, max_resolution: int) -> Atlas:
    """The user's UV layer on a square map."""
    uv = np.clip(mesh.lightmap_uv, 0.0, 1.0).astype(np.float32)
    size = mesh.resolution
    if size == 0:
        uv_area = _uv_area(uv.astype(np.float64))
        if uv_area <= 0:
            raise ValueError(f"Object '{mesh.name}': its lightmap UVs have zero area (every face is collapsed to a "
                             "point or line); unwrap the UV map or let photon_bake unwrap the object.")
        density = math.sqrt(mesh.triangle_areas().sum() / uv_area) * texels_per_unit
        size = int(np.clip(math.ceil(density), MIN_RESOLUTION, max_resolution))
    return Atlas(size, size, uv)


def _xatlas_unwrap(mesh: MeshObject, texels_per_unit: float, max_resolution: int, padding: int) -> Atlas:
    """Charts packed at the texel density or fitted to a size (see ``unwrap``): xatlas's charts, or for a mesh of
    more than DENSE_FACES faces ``projection_charts``."""
    areas = mesh.triangle_areas()
    projected = projection_charts(mesh.positions, mesh.triangles) if len(mesh.triangles) > DENSE_FACES else None
    # The first pack aims at the final scale (chart layout does not depend on it) from the charts' area (and
    # border) and a typical packing fill, so that it often needs no re-pack.
    if projected is None:
        charts_m2, border_m, fill = areas.sum(), 0.0, PACK_FILL
    else:
        charts_m2, border_m, fill = _uv_area(projected.uv), projected.border, GUTTERED_FILL
    forced = mesh.resolution
    fitting = _packing_scale(_AIM * (forced or max_resolution), charts_m2, border_m, padding, fill)
    scale = fitting if forced else min(texels_per_unit, fitting)
    if projected is not None:
        faces_in, texel_uv, local = _uv_mesh(projected, mesh.triangles, len(mesh.positions), scale)
        packed = _run_xatlas(lambda atlas: atlas.add_uv_mesh(texel_uv, local), _pack_options(1.0, padding), local,
                             mesh.name)
        repack = texel_uv, local                             # re-packs start from the charts as they were given
    else:
        # xatlas drops faces below an absolute area (~1e-7 units²), so it gets the mesh in units of a typical
        # triangle.
        unit_m = math.sqrt(np.median(areas[areas > 0]))
        centred = (mesh.positions - mesh.positions.mean(axis=0, dtype=np.float64)) / unit_m
        faces_in, local = np.arange(len(mesh.triangles)), mesh.triangles.astype(np.uint32)
        packed = _run_xatlas(lambda atlas: atlas.add_mesh(centred.astype(np.float32), local),
                             _pack_options(scale * unit_m, padding), local, mesh.name)
        repack = packed[0] * (packed[3], packed[4]), packed[1]    # re-packs start from xatlas's charts in texels
    vertex_uv, faces, charted, width, height, chart_count = packed
    longest = max(width, height)
    target = forced or (max_resolution if scale < texels_per_unit or longest > max_resolution else 0)
    if target and not _FILLED_ENOUGH * target <= longest <= target:
        vertex_uv, faces, charted, width, height = _fit(*repack, longest, target, padding, mesh.name, chart_count)
    uv = np.zeros((len(mesh.triangles), 3, 2))
    uv[faces_in] = vertex_uv[faces]
    in_chart = np.zeros(len(mesh.triangles), bool)
    in_chart[faces_in] = charted
    uv = _place_uncharted(uv, in_chart, mesh.triangles, mesh.name)
    size = (forced, forced) if forced else (max(width, MIN_RESOLUTION), max(height, MIN_RESOLUTION))
    uv *= (width / size[0], height / size[1])                # same texel grid, in a larger map
    return Atlas(size[0], size[1], np.clip(uv, 0.0, 1.0).astype(np.float32))


def _packing_scale(side: float, area: float, border: float, padding: int, fill: float) -> float:
    """The scale (texels per mesh unit) at which charts of ``area`` (units²) and ``border`` (units) are expected
    to pack into side × side texels, when they and a gutter of ``padding`` texels along their borders cover
    ``fill`` of the map: the positive root of area·s² + padding·border·s = fill·side²."""
    gutter, room = padding * border, fill * side * side
    return 2.0 * room / (gutter + math.sqrt(gutter * gutter + 4.0 * area * room))


def _uv_area(uv: np.ndarray) -> float:
    """The summed area of the triangles with per-corner ``uv`` (T, 3, 2)."""
    e1, e2 = uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]
    return float(0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]).sum())


def _uv_mesh(charts: Charts, triangles: np.ndarray, vertices: int,
             texels_per_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``charts`` of the mesh with ``triangles`` and ``vertices`` as a UV mesh for xatlas to pack: (the faces in
    it, as indices of the mesh's triangles (all but those of zero area); its vertex UVs (V', 2) float32 in texels
    at ``texels_per_m``; its triangles (n, 3) uint32).

    xatlas takes charts that touch or overlap in UV for one (and packs them on top of each other), so each chart
    gets vertices of its own and is moved apart from the others first, onto shelves of about the square side."""
    faces_in = np.flatnonzero(charts.chart >= 0)
    chart = charts.chart[faces_in]
    uv = charts.uv[faces_in] * texels_per_m
    low, high = np.full((charts.count, 2), np.inf), np.full((charts.count, 2), -np.inf)
    np.minimum.at(low, chart, corner_min(uv))
    np.maximum.at(high, chart, corner_max(uv))
    size = high - low + _SHELF_GAP
    start = np.cumsum(size[:, 0]) - size[:, 0]
    shelf = (start // math.sqrt((size[:, 0] * size[:, 1]).sum())).astype(np.int64)
    opens = np.diff(shelf, prepend=-1) != 0                  # the first chart of each shelf
    rank = np.cumsum(opens) - 1                              # each chart's shelf, counted from 0
    first_on_shelf = np.flatnonzero(opens)
    shelf_height = np.maximum.reduceat(size[:, 1], first_on_shelf)
    x = start - start[first_on_shelf][rank]
    y = (np.cumsum(shelf_height) - shelf_height)[rank]
    uv += (np.stack([x, y], axis=1) - low)[chart, None, :]
    key = chart[:, None] * vertices + triangles[faces_in]
    unique, local = np.unique(key.ravel(), return_inverse=True)
    texel_uv = np.empty((len(unique), 2), np.float32)
    texel_uv[local] = uv.reshape(-1, 2)
    return faces_in, texel_uv, local.reshape(-1, 3).astype(np.uint32)


def _pack_options(texels_per_unit: float, padding: int) -> xatlas.PackOptions:
    """xatlas packing at ``texels_per_unit`` with at least ``padding`` texels between charts.

    xatlas dilates each chart's texels (with the bilinear ring) by its padding and places the dilated image where
    it overlaps no other chart's dilated image, so two charts end up more than twice its padding apart: half the
    gutter, rounded up, keeps every chart's texels grown by ``padding`` rings off the others."""
    options = xatlas.PackOptions()
    options.texels_per_unit = texels_per_unit
    options.resolution = 0                                   # one atlas, as large as the scale needs
    options.padding = -(-padding // 2)
    options.bilinear = True
    return options


def _run_xatlas(add_mesh: Callable[[xatlas.Atlas], None], options: xatlas.PackOptions, local: np.ndarray,
                name: str):
    """Run xatlas (its default chart options) on the mesh of triangles ``local`` that ``add_mesh(atlas)`` adds,
    and read the result (see ``_read``), then width, height and chart count.

    xatlas 0.0.11's task scheduler can deadlock when an atlas is destroyed: the destructor wakes each task
    thread without holding that thread's mutex, so a thread caught between checking its wake-up flag and
    falling asleep misses the call, and the destructor waits for it forever. A thread that is already asleep
    does get the call, so the atlas is released only once every thread it started sleeps."""
    threads_before = _thread_ids()
    atlas = xatlas.Atlas()  # starts the scheduler's task threads
    threads = _thread_ids() - threads_before
    try:
        add_mesh(atlas)
        atlas.generate(xatlas.ChartOptions(), options)
        return (*_read(atlas, local, name), atlas.width, atlas.height, atlas.chart_count)
    finally:
        wait_until_asleep(threads)
        del atlas


_TASKS = "/proc/self/task"  # Linux: one folder per thread of this process


def _thread_ids() -> set[str]:
    """Native ids of this process's threads (empty where the system does not list them)."""
    try:
        return set(os.listdir(_TASKS))
    except OSError:
        return set()


def wait_until_asleep(threads: set[str], timeout_s: float = 5.0) -> None:
    """Return once each of ``threads`` (native ids) sleeps or has ended, or after ``timeout_s``. Where threads
    cannot be inspected (no /proc: macOS, Windows), pause 5 ms instead, which lets a thread that was about to
    sleep get there."""
    if not os.path.isdir(_TASKS):
        time.sleep(0.005)
        return
    deadline = time.monotonic() + timeout_s
    while any(_thread_state(t) not in ("S", None) for t in threads) and time.monotonic() < deadline:
        time.sleep(0.0005)


def _thread_state(thread: str) -> str | None:
    """The kernel's state letter of a thread of this process (R running, S sleeping, ...), None once it ended."""
    try:
        with open(f"{_TASKS}/{thread}/stat") as stat:
            return stat.read().rpartition(")")[2].split()[0]  # the name in parentheses may hold spaces
    except (OSError, IndexError):
        return None


def _read(atlas: xatlas.Atlas, local: np.ndarray, name: str):
    """(vertex UVs (V', 2) float64 normalised, faces (T, 3) uint32 into them, charted (T,) bool) of the atlas's
    one mesh, whose triangles xatlas got as ``local``."""
    if atlas.atlas_count != 1:
        raise ValueError(f"Object '{name}': xatlas made {atlas.atlas_count} atlases of it instead of one; "
                         "check the mesh for degenerate faces or give it a lightmap UV layer.")
    vmapping, faces, uv = atlas[0]
    if not np.array_equal(vmapping[faces], local):
        raise RuntimeError(f"Object '{name}': xatlas reordered the faces.")
    charted = (atlas.get_mesh_vertex_assignment(0)[1][faces] != _NO_CHART).all(axis=1)
    return uv.astype(np.float64), faces, charted


def _fit(texel_uv: np.ndarray, faces: np.ndarray, longest: int, target: int, padding: int, name: str, charts: int):
    """Re-pack the charts (``texel_uv`` (V', 2) in texels, ``faces`` (T, 3)), which packed into ``longest`` texels
    at scale 1, to fit target × target texels.

    A pack of xatlas's own output comes out differently from the pack that made it (elongated, a 1342² pack of the
    dragon's projection charts re-packed at the same scale into 2102 × 905), so projection charts are re-packed
    from the UV mesh the first pack was given.

    Padding stays ``padding`` texels whatever the scale, so the scale is searched (see ``_next_scale``); the
    largest scale that fits wins. Returns (vertex UVs, faces, charted, width, height) like ``_read``."""
    tried = [(1.0, max(longest, 1))]                          # the charts as they packed: scale 1
    scale = target / tried[0][1]
    best, best_scale = None, 0.0
    uv_mesh = texel_uv.astype(np.float32)
    for _ in range(FIT_TRIES):
        *packed, _charts = _run_xatlas(lambda atlas: atlas.add_uv_mesh(uv_mesh, faces), _pack_options(scale, padding),
                                       faces, name)
        longest = max(packed[3], packed[4])
        if longest <= target and scale > best_scale:
            best, best_scale = packed, scale
            if longest >= _FILLED_ENOUGH * target:
                break
        tried.append((scale, longest))
        scale = _next_scale(tried, _AIM * target)
    if best is None:
        raise ValueError(f"Object '{name}': its {charts} charts do not fit a {target} × {target} lightmap with "
                         f"{padding} texels of padding; raise the resolution or lower the padding.")
    return best


def _next_scale(tried: list[tuple[float, float]], aim: float) -> float:
    """The scale expected to pack the charts into ``aim`` texels, from the (scale, longest side) of the packs
    ``tried``: on the line through the last two (the side grows linearly with the scale, plus the padding, which
    does not scale), or, where that line is not usable, the last scale times aim / its side."""
    (s0, l0), (s1, l1) = tried[-2:]
    step = s1 * aim / l1
    if s1 != s0 and (l1 - l0) / (s1 - s0) > 0:
        guess = s1 + (aim - l1) * (s1 - s0) / (l1 - l0)
        if 0.5 * step < guess < 2.0 * step:
            return guess
    return step


def _place_uncharted(uv: np.ndarray, charted: np.ndarray, triangles: np.ndarray, name: str) -> np.ndarray:
    """Collapse the UVs of triangles outside every chart onto the UV centroid of a charted neighbour."""
    if charted.all():
        return uv
    keep = np.flatnonzero(charted)
    if len(keep) == 0:
        raise ValueError(f"Object '{name}' has zero surface area: every face is degenerate.")
    owner = np.full(int(triangles.max()) + 1, -1)
    owner[triangles[keep].ravel()] = np.repeat(keep, 3)
    lost = np.flatnonzero(~charted)
    neighbour = owner[triangles[lost]].max(axis=1)
    neighbour[neighbour < 0] = keep[0]
    uv[lost] = uv[neighbour].mean(axis=1, keepdims=True)
    return uv
