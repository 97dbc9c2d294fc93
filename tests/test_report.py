"""What a bake tells the user about its maps (``report``): maps that Max Resolution capped."""

from __future__ import annotations

from dataclasses import replace

from analytic_scenes import quad_mesh
from photon_bake.engine.bake import bake
from photon_bake.engine.scene import Scene, SunLight
from photon_bake.engine.settings import BakeSettings

GREY = {"albedo": 0.5, "emission": 0.0}


def test_a_map_capped_by_max_resolution_is_named_with_its_density(seed):
    """A 100 m quad at 20 texels/m would need 4000 texels a side; Max Resolution 256 caps it to about 2.5
    texels/m, and the warning says so; a 1 m quad beside it is not named, and without the cap no warning."""
    huge = quad_mesh("Huge", (0, 0, 0), 50.0, 50.0, **GREY)
    small = quad_mesh("Small", (60, 0, 0), 0.5, 0.5, **GREY)
    scene = Scene([huge, small], [SunLight((0, 0, -1), 3.0)])
    settings = BakeSettings(photons=2000, seed=seed, workers=1, max_resolution=256, texels_per_unit=20.0,
                            gather="NONE")
    result = bake(scene, settings)
    capped = [w for w in result.warnings if "Max Resolution" in w]
    assert len(capped) == 1 and "'Huge'" in capped[0] and "'Small'" not in capped[0], result.warnings
    (name, density), = result.stats.capped
    assert name == "Huge" and 2.0 < density < 2.6 and f"{density:.1f} texels/m" in capped[0]
    loose = bake(scene, replace(settings, texels_per_unit=2.0))
    assert not loose.stats.capped and not any("Max Resolution" in w for w in loose.warnings)
