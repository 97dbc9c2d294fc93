"""Exact per-texel world areas: hand-computed cases, an independent polygon-clipping reference, the area sum
invariant on varied meshes, fallback texels, and the batched paths for big inputs."""

from __future__ import annotations

import numpy as np
import pytest

from analytic_scenes import MATERIAL, box_mesh, quad_mesh
from photon_bake.engine import rasterize as rasterize_module
from photon_bake.engine.rasterize import rasterize
from photon_bake.engine.scene import MeshObject
from photon_bake.engine.unwrap import Atlas

def soup(corners: np.ndarray, name: str = "soup") -> MeshObject:
    """Unshared triangles from (T, 3, 3) corner positions."""
    return MeshObject(name, corners.reshape(-1, 3), np.arange(corners.size // 3).reshape(-1, 3), **MATERIAL)


def atlas(uv, width: int, height: int) -> Atlas:
    return Atlas(width, height, np.asarray(uv, dtype=np.float32))


def texel_uv(corners_in_texels, width: int, height: int) -> np.ndarray:
    """UVs from corners given in texel units."""
    return np.asarray(corners_in_texels, dtype=np.float64) / (width, height)


def uv_sphere(rings: int, segments: int) -> tuple[MeshObject, np.ndarray]:
    """A latitude-longitude sphere (degenerate triangles at the poles) and its (T, 3, 2) equirectangular UVs."""
    theta = np.linspace(0.0, np.pi, rings + 1)
    phi = np.linspace(0.0, 2.0 * np.pi, segments + 1)
    t, p = np.meshgrid(theta, phi, indexing="ij")
    positions = np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], axis=-1).reshape(-1, 3)
    uv = np.stack([p / (2.0 * np.pi), 1.0 - t / np.pi], axis=-1).reshape(-1, 2)
    i, j = np.meshgrid(np.arange(rings), np.arange(segments), indexing="ij")
    a = (i * (segments + 1) + j).ravel()
    b, c, d = a + 1, a + segments + 2, a + segments + 1
    triangles = np.concatenate([np.stack([a, d, c], 1), np.stack([a, c, b], 1)])
    return MeshObject("sphere", positions, triangles, **MATERIAL), uv[triangles]


def reference_areas(mesh: MeshObject, uv: np.ndarray, width: int, height: int) -> np.ndarray:
    """(H, W) world areas by plain Sutherland–Hodgman clipping, one triangle and one texel at a time."""
    out = np.zeros((height, width))
    world = mesh.triangle_areas()
    for t, tri in enumerate(np.asarray(uv, np.float64) * (width, height)):
        (ax, ay), (bx, by) = tri[1] - tri[0], tri[2] - tri[0]
        tri_area = 0.5 * abs(ax * by - ay * bx)
        for y in range(height):
            for x in range(width):
                poly = list(tri)
                for axis, bound, keep_above in ((0, x, True), (0, x + 1, False), (1, y, True), (1, y + 1, False)):
                    poly = clip(poly, axis, bound, keep_above)
                if len(poly) >= 3:
                    p = np.array(poly)
                    piece = 0.5 * abs(np.dot(p[:, 0], np.roll(p[:, 1], -1)) - np.dot(p[:, 1], np.roll(p[:, 0], -1)))
                    out[y, x] += piece / tri_area * world[t]
    return out


def clip(poly, axis, bound, keep_above):
    def inside(p):
        return p[axis] >= bound if keep_above else p[axis] <= bound

    result = []
    for k, cur in enumerate(poly):
        prev = poly[k - 1]
        if inside(cur) != inside(prev):
            s = (bound - prev[axis]) / (cur[axis] - prev[axis])
            result.append(prev + s * (cur - prev))
        if inside(cur):
            result.append(cur)
    return result


def test_square_over_two_by_two_texels_splits_evenly():
    mesh = quad_mesh("quad", (0, 0, 0), 1.0, 1.0, **MATERIAL)                # 4 m²
    uv = texel_uv([[[1, 1], [3, 1], [3, 3]], [[1, 1], [3, 3], [1, 3]]], 4, 4)
    grid = rasterize(mesh, atlas(uv, 4, 4))
    expected = np.zeros((4, 4))
    expected[1:3, 1:3] = 1.0
    np.testing.assert_allclose(grid.area_m2, expected, atol=1e-12)
    np.testing.assert_array_equal(grid.covered, expected > 0)


def test_triangle_cut_along_texel_diagonals():
    # corners (0,0), (2,0), (0,2) in texels: texel (0,0) whole, (1,0) and (0,1) half, (1,1) untouched
    mesh = soup(np.array([[[0, 0, 0], [1, 0, 0], [0, 1, 0]]], float))            # 0.5 m²
    grid = rasterize(mesh, atlas(texel_uv([[[0, 0], [2, 0], [0, 2]]], 4, 4), 4, 4))
    expected = np.zeros((4, 4))
    expected[0, 0], expected[0, 1], expected[1, 0] = 0.25, 0.125, 0.125
    np.testing.assert_allclose(grid.area_m2, expected, atol=1e-12)
    assert grid.fallback_texel[0] == 0                                         # the texel of its largest piece


def test_half_texel_triangle():
    mesh = soup(np.array([[[0, 0, 0], [2, 0, 0], [0, 3, 0]]], float))            # 3 m²
    grid = rasterize(mesh, atlas(texel_uv([[[2, 1], [3, 1], [3, 2]]], 8, 4), 8, 4))
    assert grid.area_m2[1, 2] == pytest.approx(3.0, rel=1e-12)
    assert grid.covered.sum() == 1
    assert grid.fallback_texel[0] == 1 * 8 + 2


def test_pixel_convention_rows_are_v_columns_are_u():
    mesh = soup(np.array([[[0, 0, 0], [1e-3, 0, 0], [0, 1e-3, 0]]], float))
    uv = np.array([[[0.31, 0.81], [0.32, 0.81], [0.31, 0.82]]])                    # u → x = 3, v → y = 4
    grid = rasterize(mesh, atlas(uv, 10, 5))
    assert grid.area_m2.shape == (5, 10)
    assert grid.area_m2[4, 3] == pytest.approx(5e-7, rel=1e-6)
    assert grid.fallback_texel[0] == 4 * 10 + 3


@pytest.mark.parametrize("resolution", [1, 3, 8, 37, 256])
def test_unit_quad_area_sum(resolution):
    mesh = quad_mesh("quad", (0, 0, 0), 0.5, 0.5, **MATERIAL)
    uv = [[[0.125, 0.125], [0.875, 0.125], [0.875, 0.875]], [[0.125, 0.125], [0.875, 0.875], [0.125, 0.875]]]
    grid = rasterize(mesh, atlas(uv, resolution, resolution))
    assert grid.area_m2.sum() == pytest.approx(1.0, rel=1e-10)
    if resolution == 8:                                                      # texels 1..6 whole, 1/36 m² each
        np.testing.assert_allclose(grid.area_m2[1:7, 1:7], 1 / 36, rtol=1e-12)
        assert grid.covered.sum() == 36


def test_matches_polygon_clipping_reference(rng):
    mesh = soup(rng.random((12, 3, 3)))
    uv = rng.random((12, 3, 2))
    uv[:3] = texel_uv([[[0, 0], [3, 1], [1, 4]], [[5, 0], [8, 4], [2, 2]], [[1, 3], [7, 3], [4, 1]]], 8, 4)
    grid = rasterize(mesh, atlas(uv, 8, 4))                                   # 3 with corners on texel lines
    np.testing.assert_allclose(grid.area_m2, reference_areas(mesh, uv.astype(np.float32), 8, 4), rtol=1e-6,
                               atol=1e-12)


def test_random_soup_invariant_and_fallbacks(rng):
    mesh = soup(rng.random((3000, 3, 3)) * 2.0)
    centre = rng.random((3000, 1, 2)) * 0.9 + 0.05
    uv = np.clip(centre + rng.normal(0.0, 0.02, (3000, 3, 2)), 0.0, 1.0)
    grid = rasterize(mesh, atlas(uv, 97, 61))
    assert grid.area_m2.sum() == pytest.approx(mesh.triangle_areas().sum(), rel=1e-10)
    assert grid.fallback_texel.dtype == np.int32
    assert grid.covered.ravel()[grid.fallback_texel].all()
    for t in rng.choice(3000, 20, replace=False):                             # a texel the triangle itself covers
        alone = rasterize(soup(mesh.corners[t:t + 1]), atlas(uv[t:t + 1], 97, 61))
        assert alone.area_m2.ravel()[grid.fallback_texel[t]] > 0


def test_uv_sphere_invariant_with_degenerate_pole_triangles():
    mesh, uv = uv_sphere(24, 48)
    for size in (16, 333):
        grid = rasterize(mesh, atlas(uv, size, size // 2))
        assert grid.area_m2.sum() == pytest.approx(mesh.triangle_areas().sum(), rel=1e-10)
        assert (grid.area_m2 >= 0).all()


def test_box_with_face_per_cell_layout():
    mesh = box_mesh("box", 0.5, **MATERIAL)
    cell = np.array([[[0, 0], [1, 0], [1, 1]], [[0, 0], [1, 1], [0, 1]]], float) * 0.9 + 0.05
    uv = np.concatenate([(cell + (f % 3, f // 3)) / (3, 2) for f in range(6)])
    grid = rasterize(mesh, atlas(uv, 60, 40))
    assert grid.area_m2.sum() == pytest.approx(6.0, rel=1e-10)
    per_face = [grid.area_m2[(f // 3) * 20:(f // 3 + 1) * 20, (f % 3) * 20:(f % 3 + 1) * 20].sum() for f in range(6)]
    np.testing.assert_allclose(per_face, 1.0, rtol=1e-10)


def test_zero_uv_area_triangle_puts_its_area_in_one_covered_texel():
    corners = np.array([[[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 0, 1], [2, 0, 1], [0, 2, 1]]], float)
    uv = np.array([[[0.1, 0.1], [0.2, 0.1], [0.1, 0.2]],
                   [[0.55, 0.55], [0.75, 0.55], [0.95, 0.55]]])                  # collinear: zero UV area
    grid = rasterize(soup(corners), atlas(uv, 10, 10))
    assert grid.area_m2.sum() == pytest.approx(2.5, rel=1e-12)
    assert grid.fallback_texel[1] == 5 * 10 + 7                                # the UV centroid (0.75, 0.55)
    assert grid.area_m2[5, 7] == pytest.approx(2.0, rel=1e-12)


def test_zero_world_area_triangle_deposits_nothing():
    corners = np.array([[[0, 0, 0], [1, 0, 0], [2, 0, 0]]], float)                # collinear in space
    grid = rasterize(soup(corners), atlas([[[0.1, 0.1], [0.9, 0.1], [0.5, 0.9]]], 8, 8))
    assert not grid.covered.any()


def test_big_triangles_use_interior_runs():
    mesh = quad_mesh("plane", (0, 0, 0), 2.0, 2.0, **MATERIAL)                  # 16 m² over 512² texels
    uv = [[[0, 0], [1, 0], [1, 1]], [[0, 0], [1, 1], [0, 1]]]
    grid = rasterize(mesh, atlas(uv, 512, 512))
    np.testing.assert_allclose(grid.area_m2, 16.0 / 512**2, rtol=1e-9)


def test_small_batches_give_the_same_areas(monkeypatch, rng):
    corners = rng.random((200, 3, 3))
    uv = np.clip(rng.random((200, 1, 2)) + rng.normal(0, 0.05, (200, 3, 2)), 0, 1)
    uv[0] = [[0.0, 0.0], [1.0, 0.02], [0.3, 1.0]]                             # one triangle spanning the map
    mesh = soup(corners)
    expected = rasterize(mesh, atlas(uv, 150, 120))
    for name, value in (("ROWS_PER_CHUNK", 7), ("BORDER_PER_BATCH", 13), ("FILL_PER_BATCH", 11)):
        monkeypatch.setattr(rasterize_module, name, value)
    small = rasterize(mesh, atlas(uv, 150, 120))
    np.testing.assert_allclose(small.area_m2, expected.area_m2, rtol=1e-9, atol=1e-15)
    assert small.covered.ravel()[small.fallback_texel].all()


def test_rejects_uvs_outside_the_unit_square():
    mesh = quad_mesh("Wall.001", (0, 0, 0), 0.5, 0.5, **MATERIAL)
    with pytest.raises(ValueError, match="Wall.001"):
        rasterize(mesh, atlas([[[0, 0], [1.5, 0], [1, 1]], [[0, 0], [1, 1], [0, 1]]], 8, 8))
    with pytest.raises(ValueError, match="Wall.001"):
        rasterize(mesh, atlas([[[0, 0], [np.nan, 0], [1, 1]], [[0, 0], [1, 1], [0, 1]]], 8, 8))
