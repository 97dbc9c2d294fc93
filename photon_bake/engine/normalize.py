"""The normalize pass: each texel's measured light (``texel_light.TexelLight``) → each object's raw map
(``raw_map.RawMap``): the gathered irradiance E as E/π, or the estimator's map values from the photon histogram
(``estimators``), with the variance of every value, each texel's chart and the denoiser's guides."""

from __future__ import annotations

import numpy as np

from .estimators import estimator
from .gather import is_open
from .object_map import ObjectMap
from .photon_density import chart_labels
from .plan import TraceRules
from .raw_map import RawMap
from .scene import Scene
from .settings import BakeSettings
from .texel_light import TexelLight, halves_variance


def normalize(scene: Scene, settings: BakeSettings, maps: dict[int, ObjectMap], light: TexelLight,
              texel_count: int) -> list[RawMap]:
    """One ``RawMap`` per baked object (``scene.objects[i].bake``, in order) from the light passes' ``light``
    over the maps ``maps`` (every object with a map, flat in index order, ``texel_count`` texels in all):
    gathered irradiance E → E/π, or the estimator's map values from the photon histogram."""
    baked = [i for i, o in enumerate(scene.objects) if o.bake]
    starts, first = {}, 0
    for i in sorted(maps):
        starts[i] = first
        first += maps[i].grid.width * maps[i].grid.height
    rules = TraceRules.from_settings(settings)
    rules_flux = light.photons.flux[:texel_count + 1]
    if not light.gathered:
        rgb = rules.summed_rgb(rules_flux)
        part = {i: slice(starts[i], starts[i] + maps[i].grid.width * maps[i].grid.height) for i in baked}
        values = estimator(settings.method, settings.survival).lightmaps(
            [rgb[part[i]] for i in baked], [maps[i].grid.area_m2 for i in baked], light.photons.photons)
        values = dict(zip(baked, values))
    out = []
    for i in baked:
        grid, obj = maps[i].grid, scene.objects[i]
        shape = (grid.height, grid.width)
        part = slice(starts[i], starts[i] + grid.width * grid.height)

        def image(flat: np.ndarray, scale: float = 1.0) -> np.ndarray:
            """This object's part of a flat per-texel array, times ``scale``, as an (H, W, …) float32 image."""
            return (flat[part] * scale).reshape(*shape, *flat.shape[1:]).astype(np.float32)

        if light.gathered:
            usable = (light.weight[part] > 0) & is_open(light.open_fraction[part])
            valid = grid.covered & usable.reshape(shape)
            shading = light.shading[part].reshape(*shape, 3)
            length = np.linalg.norm(shading, axis=-1, keepdims=True)
            normal = np.divide(shading, length, out=np.zeros_like(shading), where=length > 0).astype(np.float32)
            direct, indirect = image(light.direct, 1 / np.pi), image(light.indirect, 1 / np.pi)  # E → E/π
            direct_variance = image(light.direct_variance, np.pi ** -2)
            indirect_variance = image(light.indirect_variance, np.pi ** -2)
            open_fraction = image(light.open_fraction)
            position = image(light.position_m)
            for array in (direct, indirect):
                array[~valid] = 0.0
        else:
            valid = grid.covered.copy()
            direct = direct_variance = None
            indirect = values[i]
            indirect_variance = halves_variance(rules, rules_flux[part], light.halves,
                                                indirect.reshape(-1, 3)).reshape(shape).astype(np.float32)
            open_fraction = np.ones(shape, np.float32)
            position = np.zeros((*shape, 3), np.float32)
            normal = np.zeros((*shape, 3), np.float32)
        out.append(RawMap(obj.name, grid.width, grid.height, maps[i].atlas.uv, obj.corners.astype(np.float32),
                          obj.corner_normals, grid.covered, valid, grid.area_m2, open_fraction,
                          chart_labels(grid.covered), position, normal, direct, direct_variance, indirect,
                          indirect_variance, filterable=settings.method == "PHYSICAL",
                          padding=max(settings.padding, 1)))
    return out
