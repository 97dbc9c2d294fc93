"""The classroom benchmark compares photon_bake with Cycles only on texels both define alike
(``benchmarks/cycles_classroom.compared_texels``).

Cycles' bake jitters each sample within the texel, so it averages the whole texel, a part buried in other
geometry dark; photon_bake averages the texel's open part (the buried-area rule: a contact shows no dark rim). A
black box stands on a white floor under a sun straight above (``box_on_floor``): the floor's irradiance is the
sun's E on the open floor and 0 under the box, so a texel's whole-texel mean is E times its open share, the part
of the texel outside the box's footprint (exact from the geometry), while photon_bake holds E on every texel with
an open part. The compared texels must hold every interior texel of share 1, none of the half-covered ones
around the box (share 0.6, 0.84 at the corners; interior in the map), and on them the two must agree. (Texels in the middle of the
footprint, further from the box's sides than the buried-point probes reach, count as open and read 0, as their
whole-texel mean does: comparing them is harmless.) No
tolerance is statistical: the sun has no angle, so the direct light is exact, and the floor's reflection reaches
only the black box and the empty sky, so the gathered indirect light is exactly 0; what is left is float32
rounding.
"""

from __future__ import annotations

import numpy as np

from analytic_scenes import box_on_floor, texel_centres
from benchmarks.cycles_classroom import DARK_SHARE, MIN_TEXELS, compared_texels, interior, photon_bake_texels, report
from photon_bake.engine.bake import bake
from photon_bake.engine.scene import Scene, SunLight
from photon_bake.engine.settings import BakeSettings

FLOAT_RTOL = 1e-5
"""Relative slack of float32 map values (and E/π · π)."""


def test_only_wholly_open_texels_are_compared(seed):
    half, res, irradiance = 1.0, 32, 2.0
    texel = 2 * half / res
    box_half = 3.4 * texel  # the box's sides cover 40 % of the texels they cross
    floor, box = box_on_floor(half, res, box_half)
    scene = Scene([floor, box], [SunLight((0, 0, -1), irradiance)])
    first, second = (photon_bake_texels(bake(scene, BakeSettings(photons=20_000, seed=s, workers=1)))["floor"]
                     for s in (seed, seed + 1))
    x, y = texel_centres(res, half)
    overlap = [np.clip(np.minimum(c + texel / 2, box_half) - np.maximum(c - texel / 2, -box_half), 0, texel)
               for c in (x, y)]
    share = 1.0 - overlap[0] * overlap[1] / texel**2  # of each texel, the part outside the box's footprint
    whole_texel_mean = irradiance * share
    e = np.pi * first[0][..., 0]

    inside = interior(first[1])
    half_covered = inside & (share > 0) & (share < 1)
    assert half_covered.sum() == 4 * 8 - 4 and np.isclose(share[half_covered].min(), 0.6)  # corners: 0.84
    np.testing.assert_allclose(e[half_covered], irradiance, rtol=FLOAT_RTOL)  # no dark rim: E, not 0.6·E

    compared = compared_texels(first, second)
    assert compared[inside & (share == 1.0)].all()
    assert not compared[half_covered].any()
    np.testing.assert_allclose(e[compared], whole_texel_mean[compared], rtol=FLOAT_RTOL)


def test_dark_objects_are_listed_but_not_judged(rng, capsys):
    """Two objects of 32² texels, one lit and one in the dark (its reference mean 0.9 of ``DARK_SHARE`` of the
    room's): photon_bake reads the lit one right and the dark one at half. The means check judges the lit one
    only, and passes; with the dark one at 1.5 of that share, it judges both, and one of the two fails."""
    size = 32
    assert size * size > MIN_TEXELS
    open_maps = np.ones((size, size), bool)

    def run(dark_level, factor):
        levels = {"lit": (1.0, 1.0), "dark": (dark_level, factor)}

        def maps(scale):  # photon_bake_texels' (pixels, covered, open) per object, 1 % texel noise
            return {name: (np.full((size, size, 3), level * (scale if name == "dark" else 1.0))
                           * rng.uniform(0.99, 1.01, (size, size, 3)), open_maps, open_maps)
                    for name, (level, _) in levels.items()}
        photon = [(maps(factor), 1.0, 1.0) for _ in range(2)]
        cycles = [({name: m[0] for name, m in maps(1.0).items()}, 1.0, 1.0) for _ in range(2)]
        return report(photon, cycles, cycles, 10.0, 16, 128)

    # equal texel counts: the room's mean is (1 + d) / 2 for a dark level d, so d is dark below this
    threshold = (DARK_SHARE / 2) / (1 - DARK_SHARE / 2)
    result = run(0.9 * threshold, 0.5)
    assert result["objects_checked"] == 1 and result["objects_within"] == 1
    assert "(dark)" in capsys.readouterr().out
    result = run(1.5 * threshold, 0.5)
    assert result["objects_checked"] == 2 and result["objects_within"] == 1
