"""The classroom benchmark's Cycles reference (``benchmarks/cycles_classroom.py``) bakes the light transport
photon_bake models: Lambertian surfaces of base colour × (1 − metallic), so a metal adds no light.

A 2 m floor lit by a sun at 45° faces a rough metal wall that reflects the sun back down onto it. photon_bake
reads the wall as black, so the floor's E/π is the sun's alone, 3 W/m² · cos 45° / π everywhere; the reference
must bake that too. Cycles' direct light of a sun without angle is exact and nothing else reaches the floor, so
the tolerance is float slack. Were the metal's glossy reflection of the sun let through (Cycles samples the lights
at a glossy closure even with no glossy bounces), the floor would be brighter near the wall.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import pb_scenes as S
from benchmarks.cycles_classroom import cycles_maps, prepare_cycles

pytestmark = [pytest.mark.blender]

SUN_W_M2 = 3.0
SIDE = 16
"""Texels along each side of the floor's map."""


def test_metal_adds_no_light(empty):
    floor = S.plane("Floor", 2.0, mat=S.material("FloorMat", (0.8, 0.8, 0.8)))
    layer = floor.data.uv_layers.new(name="PhotonBake")
    for loop, uv in zip(floor.data.loops, layer.uv):  # the floor's x, y in metres → the whole UV square
        x, y, _ = floor.data.vertices[loop.vertex_index].co
        uv.vector = ((x + 1.0) / 2.0, (y + 1.0) / 2.0)
    metal = S.material("Metal", (0.9, 0.9, 0.9))
    bsdf = metal.node_tree.nodes["Principled BSDF"]
    bsdf.inputs["Metallic"].default_value = 1.0
    bsdf.inputs["Roughness"].default_value = 0.3
    wall = S.plane("Wall", 2.0, mat=metal, location=(1.0, 0.0, 1.0))
    wall.rotation_euler = (0.0, math.radians(-90), 0.0)  # standing at x = 1 m, facing −x, towards the floor
    S.light("SUN", SUN_W_M2, rotation=(0.0, math.radians(-45), 0.0))  # travelling along +x and down

    images = prepare_cycles({"Floor": (SIDE, SIDE)}, samples=16)
    baked = cycles_maps(images, 1, "PhotonBake")[0]["Floor"]

    expected = SUN_W_M2 * math.cos(math.radians(45)) / math.pi
    assert np.allclose(baked, expected, rtol=1e-3), (f"floor E/π {baked.mean():.4f} (max {baked.max():.4f}), "
                                                     f"photon_bake's model {expected:.4f}")
