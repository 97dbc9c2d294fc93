"""The one validation layer: bad settings and unusable objects are refused before any work, with a message that
names the object and says what to do."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from analytic_scenes import MATERIAL, quad_mesh
from photon_bake.engine.errors import BakeError
from photon_bake.engine.scene import MeshObject, PointLight, Scene
from photon_bake.engine.settings import BakeSettings
from photon_bake.engine.unwrap import unwrap
from photon_bake.engine.validation import UV_TOLERANCE, validate

LAMP = PointLight((0, 0, 2), 10.0)


def check(*objects, settings=BakeSettings()):
    validate(Scene(list(objects), [LAMP]), settings)


def test_a_misspelt_setting_is_an_error():
    with pytest.raises(TypeError):
        BakeSettings(texels_per_metre=10)
    with pytest.raises(AttributeError):
        BakeSettings().photons = 5  # frozen: change a copy with dataclasses.replace


@pytest.mark.parametrize("change, message", [
    (dict(method="PATH"), "Unknown method 'PATH'"), (dict(survival="MIN"), "Unknown survival rule"),
    (dict(photons=0), "photon count"), (dict(max_resolution=2), "Maximum resolution 2"),
    (dict(texels_per_unit=0.0), "Texels per metre"), (dict(padding=-1), "Padding"),
])
def test_settings_out_of_range_are_refused(change, message):
    with pytest.raises(BakeError, match=message):
        check(quad_mesh("Floor", (0, 0, 0), 0.5, 0.5, **MATERIAL), settings=replace(BakeSettings(), **change))


def test_existing_uvs_outside_the_unit_square_are_an_error():
    uv = np.array([[[0, 0], [1.25, 0], [1, 1]], [[0, 0], [1, 1], [0, 1]]], np.float32)
    with pytest.raises(BakeError, match=r"Crate\.002.*outside \[0, 1\].*Pack Islands"):
        check(quad_mesh("Crate.002", (0, 0, 0), 0.5, 0.5, lightmap_uv=uv, **MATERIAL))
    nearly = uv.copy()
    nearly[0, 1, 0] = 1.0 + 0.5 * UV_TOLERANCE  # float rounding of another tool's export is tolerated
    quad = quad_mesh("Crate.002", (0, 0, 0), 0.5, 0.5, lightmap_uv=nearly, **MATERIAL)
    check(quad)
    assert unwrap(quad, BakeSettings().unwrap).uv.max() == 1.0  # and clamped


def test_nan_existing_uvs_name_the_object():
    uv = np.full((2, 3, 2), 0.5, np.float32)
    uv[0, 0, 0] = np.nan
    with pytest.raises(BakeError, match="Floor.*NaN or infinite"):
        check(quad_mesh("Floor", (0, 0, 0), 0.5, 0.5, lightmap_uv=uv, **MATERIAL))


def test_existing_uvs_of_zero_area_name_the_object():
    uv = np.full((2, 3, 2), 0.5, np.float32)
    with pytest.raises(ValueError, match="Floor.*zero area"):
        unwrap(quad_mesh("Floor", (0, 0, 0), 0.5, 0.5, lightmap_uv=uv, **MATERIAL), BakeSettings().unwrap)


def test_unusable_meshes_name_the_object():
    quad = quad_mesh("Lamp", (0, 0, 0), 0.5, 0.5, **MATERIAL)
    nan = MeshObject("Lamp", np.where([[1], [0], [0], [0]], np.nan, quad.positions), quad.triangles, **MATERIAL)
    flat = MeshObject("Lamp", [[0, 0, 0], [1, 0, 0], [2, 0, 0]], [[0, 1, 2]], **MATERIAL)
    empty = MeshObject("Lamp", quad.positions, np.zeros((0, 3)), **MATERIAL)
    missing = MeshObject("Lamp", quad.positions, [[0, 1, 7]], **MATERIAL)
    for mesh, message in ((nan, "NaN"), (flat, "zero surface area"), (empty, "no faces"),
                          (missing, "missing vertices")):
        with pytest.raises(BakeError, match=f"Lamp.*{message}"):
            check(mesh)
    with pytest.raises(BakeError, match="Lamp.*resolution 2"):
        check(quad_mesh("Lamp", (0, 0, 0), 0.5, 0.5, resolution=2, **MATERIAL))


def test_a_scene_without_light_is_refused():
    with pytest.raises(BakeError, match="emits no light"):
        validate(Scene([quad_mesh("Floor", (0, 0, 0), 0.5, 0.5, **MATERIAL)], [PointLight((0, 0, 1), 0.0)]),
                 BakeSettings())
