"""Odd geometry where the engine decides: every triangle of a mesh with slivers, zero-area triangles, unshared
(duplicate) vertices or doubled coplanar faces gets lightmap UVs that land on covered texels; the surface offset
follows the scene's size (1 km and 1 cm across) and ignores vertices that no triangle uses."""

from __future__ import annotations

import numpy as np
import pytest

from analytic_scenes import MATERIAL, grid_plane
from photon_bake.engine.plan import TracePlan, TraceRules
from photon_bake.engine.rasterize import rasterize
from photon_bake.engine.scene import MeshObject, PointLight, Scene
from photon_bake.engine.settings import UnwrapSettings
from photon_bake.engine.unwrap import unwrap


def odd_meshes() -> dict[str, MeshObject]:
    """A 1 m square of 4 × 4 quads, made odd in one way each."""
    clean = grid_plane("clean", 0.5, 4, **MATERIAL)
    p, t = clean.positions.astype(np.float64), clean.triangles
    # slivers: the first triangle fanned from two points 1e-5 m inside its first edge; one fan triangle has
    # its three corners on that edge (zero area)
    a, b, c = t[0]
    q1 = p[a] + 1e-5 * (p[b] - p[a])
    q2 = p[a] + 2e-5 * (p[b] - p[a])
    i, j = len(p), len(p) + 1
    sliver_t = np.vstack([[[a, i, c], [i, j, c], [j, b, c], [a, i, j]], t[1:]])
    split = p[t].reshape(-1, 3)
    return {
        "slivers": MeshObject("slivers", np.vstack([p, q1, q2]), sliver_t, **MATERIAL),
        "duplicate vertices": MeshObject("duplicate vertices", split, np.arange(len(split)).reshape(-1, 3),
                                         **MATERIAL),
        "doubled faces": MeshObject("doubled faces", p, np.vstack([t, t]), **MATERIAL),
        "loose vertices": MeshObject("loose vertices", np.vstack([p, [[0, 0, 0.5], [300.0, 0, 0]]]), t,
                                     **MATERIAL),
    }


@pytest.mark.parametrize("name", list(odd_meshes()))
def test_every_triangle_keeps_a_uv_on_a_covered_texel(name):
    """Each triangle's UV centroid (where any lookup of a thin triangle lands) lies in a covered texel, and the
    map holds the whole surface area (nothing lost to the odd triangles)."""
    mesh = odd_meshes()[name]
    layout = unwrap(mesh, UnwrapSettings(32, 256))
    grid = rasterize(mesh, layout)
    assert grid.area_m2.sum() == pytest.approx(mesh.triangle_areas().sum(), rel=1e-9)
    centroid = layout.uv.astype(np.float64).mean(axis=1) * (layout.width, layout.height)
    x = np.minimum(centroid[:, 0].astype(int), layout.width - 1)
    y = np.minimum(centroid[:, 1].astype(int), layout.height - 1)
    assert grid.covered[y, x].all(), np.flatnonzero(~grid.covered[y, x])
    fallback = grid.fallback_texel[mesh.triangle_areas() > 0]
    assert grid.covered.ravel()[fallback].all()


def room(scale: float, extra=None) -> Scene:
    """A 4 m room (inward box) times ``scale`` with a point light of 100 W × scale²; ``extra``: (n, 3) vertices
    added to the room's mesh that no triangle uses."""
    h = 2.0 * scale
    corners = np.array([[x, y, z] for x in (-h, h) for y in (-h, h) for z in (0.0, 2 * h)])
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    triangles = np.array([tri for a, b, c, d in quads for tri in ((a, c, b), (a, d, c))])  # inward
    positions = corners if extra is None else np.vstack([corners, extra])
    mesh = MeshObject("room", positions, triangles, **MATERIAL)
    return Scene([mesh], [PointLight((0.0, 0.0, 3.0 * scale), 100.0 * scale**2)])


def offset(scene: Scene) -> float:
    return TracePlan.build(scene, [None] * len(scene.objects), TraceRules()).surface_offset_m


@pytest.mark.parametrize("scale", [250.0, 0.0025], ids=["1km", "1cm"])
def test_surface_offset_follows_the_scene_size(scale):
    """The offset is a fixed fraction of the scene's size, so shadows and corners look the same at any scale
    (the bounding box's 1 mm minimum padding makes it 20 % larger at 1 cm, still 2e-7 m)."""
    unit = offset(room(1.0))
    assert 1e-6 < unit < 1e-3
    assert offset(room(scale)) / scale == pytest.approx(unit, rel=0.25)


def test_vertices_no_triangle_uses_do_not_widen_the_surface_offset():
    """A stray loose vertex 10 km away (common in imported meshes) would make the offset 0.1 m: light would leak
    through a room's corners and shadows would come off the objects that cast them."""
    assert offset(room(1.0, extra=[[1e4, 0.0, 0.0]])) == pytest.approx(offset(room(1.0)), rel=1e-9)
