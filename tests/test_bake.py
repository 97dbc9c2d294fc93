"""The bake passes end to end: instances share one unwrap but get their own maps, and an ``unwrap_like`` that
names no baked object with the same triangles is refused."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from analytic_scenes import box_mesh, quad_mesh
from photon_bake.engine.bake import bake
from photon_bake.engine.errors import BakeError
from photon_bake.engine.scene import MeshObject, PointLight, Scene
from photon_bake.engine.settings import BakeSettings


def rotated_scaled(mesh: MeshObject, name: str, scale: float, offset) -> MeshObject:
    c, s = np.cos(0.7), np.sin(0.7)
    rotation = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    positions = mesh.positions @ rotation.T * scale + np.asarray(offset)
    return MeshObject(name, positions, mesh.triangles, mesh.albedo, mesh.emission)


def test_instances_share_one_unwrap_but_get_their_own_maps():
    first = box_mesh("first", 0.3, inward=False, albedo=0.5, emission=0.0)
    second = replace(rotated_scaled(first, "second", 2.0, (1.5, 0, 0)), unwrap_like=1)
    floor = quad_mesh("floor", (0, 0, -1), 3, 3, albedo=0.5, emission=0.0, bake=False)
    scene = Scene([floor, first, second], [PointLight((0, 0, 2), 100.0)])
    result = bake(scene, BakeSettings(photons=100_000, workers=2, texels_per_unit=40))
    a, b = result.lightmaps
    np.testing.assert_array_equal(a.uv, b.uv)
    assert (a.width, a.height) == (b.width, b.height)
    # each map measures its own instance: twice the size, four times the area per texel
    np.testing.assert_allclose(b.texel_area_m2.sum(), second.triangle_areas().sum(), rtol=1e-5)
    np.testing.assert_allclose(b.texel_area_m2[b.covered] / a.texel_area_m2[b.covered], 4.0, rtol=1e-4)
    assert not np.allclose(a.pixels, b.pixels)


def test_unwrap_like_must_name_a_baked_object_with_the_same_triangles():
    box = box_mesh("box", 0.5, inward=False, albedo=0.5, emission=0.0)
    quad = quad_mesh("quad", (0, 0, -1), 2, 2, albedo=0.5, emission=0.0, unwrap_like=0)
    with pytest.raises(BakeError, match="'quad' is to reuse the unwrap of object 0"):
        bake(Scene([box, quad], [PointLight((0, 0, 2), 10.0)]), BakeSettings(photons=1000, workers=1))
