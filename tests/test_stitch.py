"""Seam stitching: which edges are seams, the seam metric, and least-squares stitching of an exact smooth map of an
xatlas-unwrapped UV sphere (no bpy)."""

from __future__ import annotations

import numpy as np
import pytest

from photon_bake.engine.dilate import dilate
from photon_bake.engine.photon_density import chart_labels
from photon_bake.engine.post.flux import chart_flux, restore_flux
from photon_bake.engine.post.stitch import Seams, find_seams, seam_mismatch, stitch
from photon_bake.engine.rasterize import rasterize
from photon_bake.engine.scene import MeshObject
from photon_bake.engine.settings import UnwrapSettings
from photon_bake.engine.unwrap import unwrap

LIGHT_M = np.array([2.5, 1.0, 1.5])
"""A point light outside the unit sphere."""


def uv_sphere(segments: int = 48, rings: int = 24) -> MeshObject:
    """A unit sphere of ``segments`` × ``rings`` with per-corner smooth normals (the positions). The grid keeps a
    duplicate column of vertices where it wraps round and one pole vertex per segment, so edges there are shared
    by position only, as in meshes Blender's glTF importer makes."""
    theta = np.linspace(0.0, np.pi, rings + 1)                   # from the north pole
    phi = np.linspace(0.0, 2 * np.pi, segments + 1)
    t, p = np.meshgrid(theta, phi, indexing="ij")
    positions = np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], axis=-1).reshape(-1, 3)
    index = np.arange((rings + 1) * (segments + 1)).reshape(rings + 1, segments + 1)
    a, b = index[:-1, :-1], index[:-1, 1:]                       # counter-clockwise seen from outside
    c, d = index[1:, :-1], index[1:, 1:]
    upper = np.stack([a, c, d], axis=-1)[:-1]                    # no zero-area triangles at the poles
    lower = np.stack([a, d, b], axis=-1)[1:]
    triangles = np.concatenate([upper.reshape(-1, 3), lower.reshape(-1, 3)])
    normals = positions[triangles]
    return MeshObject("sphere", positions, triangles, albedo=0.8, emission=0.0, corner_normals=normals)


def irradiance(point_m: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """(N, 3) irradiance W/m² of a 100 W point light at ``LIGHT_M`` at points (N, 3) with unit normals (N, 3):
    smooth across every edge of the sphere, zero beyond its terminator (the sphere shadows itself there)."""
    to_light = LIGHT_M - point_m
    distance2 = np.sum(to_light ** 2, axis=1)
    cosine = np.maximum(np.sum(normal * to_light, axis=1) / np.sqrt(distance2), 0.0)
    return (100.0 / (4 * np.pi) * cosine / distance2)[:, None] * np.array([1.0, 0.8, 0.6])


def texel_surface(mesh: MeshObject, uv: np.ndarray, width: int, height: int, covered: np.ndarray):
    """The surface point (N, 3) and unit shading normal (N, 3) of every covered texel (N of them, row-major): on
    the triangle that contains its centre, else on the triangle near the texel whose point at the clamped
    barycentrics of the centre lies nearest to it in UV (a texel a triangle covers only in part). From the
    barycentrics of all (triangle, texel) pairs within one texel of each triangle's UV box."""
    tex = uv.astype(np.float64) * (width, height)
    lo = np.clip(np.floor(tex.min(axis=1) - 1).astype(int), 0, (width - 1, height - 1))
    hi = np.clip(np.ceil(tex.max(axis=1) + 1).astype(int), 0, (width - 1, height - 1))
    box = hi - lo + 1
    count = box[:, 0] * box[:, 1]
    tri = np.repeat(np.arange(len(tex)), count)
    k = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)
    x, y = lo[tri, 0] + k % box[tri, 0], lo[tri, 1] + k // box[tri, 0]
    centre = np.stack([x + 0.5, y + 0.5], axis=1)
    p0, e1, e2 = tex[tri, 0], tex[tri, 1] - tex[tri, 0], tex[tri, 2] - tex[tri, 0]
    det = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    rel = centre - p0
    b1 = (rel[:, 0] * e2[:, 1] - rel[:, 1] * e2[:, 0]) / det
    b2 = (e1[:, 0] * rel[:, 1] - e1[:, 1] * rel[:, 0]) / det
    bary = np.clip(np.stack([1 - b1 - b2, b1, b2], axis=1), 0.0, None)
    bary /= bary.sum(axis=1, keepdims=True)
    miss = np.linalg.norm(np.einsum("nk,nkd->nd", bary, tex[tri]) - centre, axis=1)  # 0 inside the triangle
    flat = y * width + x
    order = np.lexsort((miss, flat))
    first = order[np.r_[True, flat[order][1:] != flat[order][:-1]]]  # the nearest triangle of each texel
    chosen = first[covered.ravel()[flat[first]]]
    assert len(chosen) == covered.sum()
    point = np.einsum("nk,nkd->nd", bary[chosen], mesh.corners[tri[chosen]])
    normal = np.einsum("nk,nkd->nd", bary[chosen], mesh.corner_normals[tri[chosen]].astype(np.float64))
    return point, normal / np.linalg.norm(normal, axis=1, keepdims=True)


@pytest.fixture(scope="module")
def sphere_map():
    """The sphere unwrapped by xatlas onto a map of at most 256² (217 × 254), its seams, and the exact irradiance
    at every covered texel, dilated by the padding."""
    mesh = uv_sphere()
    atlas = unwrap(mesh, UnwrapSettings(texels_per_unit=64.0, max_resolution=256, padding=2))
    grid = rasterize(mesh, atlas)
    point, normal = texel_surface(mesh, atlas.uv, atlas.width, atlas.height, grid.covered)
    values = np.zeros((atlas.height, atlas.width, 3), np.float32)
    values[grid.covered] = irradiance(point, normal)
    pixels = dilate(values, grid.covered, 2)
    seams = find_seams(atlas.uv, mesh.corners, mesh.corner_normals, atlas.width, atlas.height)
    return pixels, seams, grid


def test_an_exact_smooth_sphere_map_is_stitched_below_one_percent(sphere_map):
    pixels, seams, grid = sphere_map
    assert seams.count > 50                                      # xatlas cuts the sphere into several charts
    before = seam_mismatch(pixels, seams)
    out = stitch(pixels, seams, grid.covered, grid.area_m2, chart_labels(grid.covered))
    after = seam_mismatch(out, seams)
    # unstitched the sides differ as their texel grids do not line up: 3.0 % measured, 2.5 % in the notes for
    # another such map; stitched 0.20 % measured at the defaults, and the goal is 1 %
    assert before > 0.01
    assert after <= 0.01 and after < 0.5 * before
    assert out.dtype == np.float32 and out.shape == pixels.shape


def texels_near(seams: Seams, shape: tuple[int, int]) -> np.ndarray:
    """(H, W) the texels a bilinear lookup on a seam can read with a weight above 0: those whose centre is less
    than one texel away, in x and in y, from a point of an edge (each edge clipped to the square of side 2 round
    every texel centre near it, Liang–Barsky; the square taken closed, so this errs on the side of more)."""
    ends = np.concatenate([seams.a_texel, seams.b_texel])
    lo = np.clip(np.floor(ends.min(axis=1) - 1.5).astype(int), 0, (shape[1] - 1, shape[0] - 1))
    hi = np.clip(np.ceil(ends.max(axis=1) + 0.5).astype(int), 0, (shape[1] - 1, shape[0] - 1))
    box = hi - lo + 1
    count = box[:, 0] * box[:, 1]
    edge = np.repeat(np.arange(len(ends)), count)
    k = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)
    texel = np.stack([lo[edge, 0] + k % box[edge, 0], lo[edge, 1] + k // box[edge, 0]], axis=1)
    start, step = ends[edge, 0], ends[edge, 1] - ends[edge, 0]
    low, high = np.zeros(len(edge)), np.ones(len(edge))        # the part t ∈ [low, high] of the edge in the square
    for axis in (0, 1):
        near, far = texel[:, axis] + 0.5 - 1 - start[:, axis], texel[:, axis] + 0.5 + 1 - start[:, axis]
        moving = step[:, axis] != 0
        ratio = np.where(moving, step[:, axis], 1.0)
        t0, t1 = np.minimum(near / ratio, far / ratio), np.maximum(near / ratio, far / ratio)
        inside = (near <= 0) & (far >= 0)                        # a still edge: inside or outside throughout
        low = np.maximum(low, np.where(moving, t0, np.where(inside, 0.0, np.inf)))
        high = np.minimum(high, np.where(moving, t1, np.where(inside, 1.0, -np.inf)))
    hit = texel[low <= high]
    near_seam = np.zeros(shape, bool)
    near_seam[hit[:, 1], hit[:, 0]] = True
    return near_seam


def test_stitching_changes_only_the_seam_footprints_and_keeps_each_charts_flux(sphere_map, rng):
    pixels, seams, grid = sphere_map
    noisy = (pixels * rng.uniform(0.9, 1.1, pixels.shape)).astype(np.float32)  # like a Monte Carlo bake
    chart = chart_labels(grid.covered)
    out = stitch(noisy, seams, grid.covered, grid.area_m2, chart)
    changed = (out != noisy).any(axis=-1)
    assert changed.sum() > 1000                                 # it did stitch
    assert not (changed & ~texels_near(seams, changed.shape)).any()
    want = chart_flux(noisy, grid.area_m2, chart, grid.covered)
    have = chart_flux(out, grid.area_m2, chart, grid.covered)
    # restore_flux scales in float64 and rounds each texel to float32 (2^-24 relative), so sums agree to ~1e-7
    np.testing.assert_allclose(have, want, rtol=1e-6)


def test_no_seams_leave_the_map_as_it_was(sphere_map):
    pixels, seams, grid = sphere_map
    empty = Seams(np.zeros((0, 2, 2)), np.zeros((0, 2, 2)), seams.width, seams.height)
    out = stitch(pixels, empty, grid.covered, grid.area_m2, chart_labels(grid.covered))
    np.testing.assert_array_equal(out, pixels)
    assert out is not pixels
    assert seam_mismatch(pixels, empty) == 0.0


def test_a_side_read_flipped_in_v_mismatches_badly(sphere_map):
    pixels, seams, _ = sphere_map
    flipped = seams.b_texel.copy()
    flipped[..., 1] = seams.height - flipped[..., 1]
    # side B then reads the light of another place on the sphere: 330 % measured (158 % in the notes for another
    # map), against 3 % for the true seams
    assert seam_mismatch(pixels, Seams(seams.a_texel, flipped, seams.width, seams.height)) > 0.5


def cube(corner_normals: bool) -> MeshObject:
    """A 2 m cube of 8 shared vertices, two triangles per face, with flat-shaded corner normals or none."""
    positions = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    triangles = np.array([t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))])
    mesh = MeshObject("cube", positions, triangles, albedo=0.8, emission=0.0)
    if not corner_normals:
        return mesh
    c = mesh.corners
    normal = np.cross(c[:, 1] - c[:, 0], c[:, 2] - c[:, 0])
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    return MeshObject("cube", positions, triangles, albedo=0.8, emission=0.0,
                      corner_normals=np.repeat(normal[:, None], 3, axis=1))


@pytest.mark.parametrize("corner_normals", [False, True])
def test_a_flat_cubes_creases_are_no_seams(corner_normals):
    mesh = cube(corner_normals)
    # every triangle its own UV island: each of the 12 creases and 6 face diagonals joins two islands
    island = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]) * 0.2
    offset = np.stack([np.arange(12) % 4, np.arange(12) // 4], axis=1) * 0.25 + 0.02
    uv = (island[None] + offset[:, None]).astype(np.float32)
    seams = find_seams(uv, mesh.corners, mesh.corner_normals, 64, 64)
    assert seams.count == 6                                      # the diagonals only: those faces are coplanar


def two_island_plane() -> tuple[MeshObject, np.ndarray]:
    """A 2 m × 1 m plane of two unit quads, the right one on its own copies of the middle vertices (as glTF
    stores a UV seam), and its lightmap UVs in two islands: u = 0.05 + 0.4·x on the left, 0.55 + 0.4·(x − 1) on
    the right, v = 0.1 + 0.8·y."""
    positions = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0],      # left quad
                          [1, 0, 0], [2, 0, 0], [2, 1, 0], [1, 1, 0]], float)  # right quad
    triangles = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]])
    mesh = MeshObject("plane", positions, triangles, albedo=0.8, emission=0.0)
    c = mesh.corners
    u = np.where(np.arange(4)[:, None] < 2, 0.05 + 0.4 * c[..., 0], 0.55 + 0.4 * (c[..., 0] - 1))
    uv = np.stack([u, 0.1 + 0.8 * c[..., 1]], axis=-1).astype(np.float32)
    return mesh, uv


def test_the_middle_edge_of_a_plane_in_two_islands_is_a_seam():
    mesh, uv = two_island_plane()
    seams = find_seams(uv, mesh.corners, None, 100, 50)
    assert seams.count == 1
    a, b = seams.a_texel[0], seams.b_texel[0]
    # both sides' ends are at the same world points, so at the same v (0.1, 0.9 → rows 5, 45), in the same order;
    # float32 UVs times 50 or 100 texels round to ~1e-5
    np.testing.assert_allclose(a[:, 1], b[:, 1], atol=1e-5)
    np.testing.assert_allclose(np.sort(a[:, 1]), [5.0, 45.0], atol=1e-5)
    np.testing.assert_allclose(sorted([a[0, 0], b[0, 0]]), [45.0, 55.0], atol=1e-5)  # u = 0.45 and 0.55


def test_the_metric_of_a_linear_ramp_is_its_step_across_the_seam():
    mesh, uv = two_island_plane()
    seams = find_seams(uv, mesh.corners, None, 100, 50)
    # a ramp 1 + x/100 in texels, which bilinear lookups reproduce exactly: the sides read 1.45 and 1.55, so the
    # difference is 0.1 everywhere and the mean of the lookups 1.5
    ramp = 1.0 + (np.arange(100) + 0.5) / 100
    pixels = np.broadcast_to(ramp[None, :, None], (50, 100, 3)).astype(np.float32)
    assert seam_mismatch(pixels, seams) == pytest.approx(0.1 / 1.5, rel=1e-5)  # float32 ramp: ~1e-7
    assert seam_mismatch(np.ones((50, 100, 3), np.float32), seams) == 0.0


def test_a_map_without_counted_texels_keeps_its_values():
    # an object whose every texel is masked (buried, or a sliver): nothing to restore, and no error
    values = np.full((4, 4, 3), 0.5, np.float32)
    chart = np.zeros((4, 4), np.int64)
    none = np.zeros((4, 4), bool)
    np.testing.assert_array_equal(restore_flux(values, values, np.ones((4, 4)), chart, none), values)
