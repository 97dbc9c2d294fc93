"""PHYSICAL lightmaps agree with Cycles, one small scene per light type and one lit by an emissive mesh.

The reference is ``bpy.ops.object.bake(type='DIFFUSE', pass_filter={'DIRECT', 'INDIRECT'})`` without ``COLOR``
(= E/π, the same quantity as a PHYSICAL map) into the same lightmap UV layer, with Cycles set to full global
illumination (64 max and diffuse bounces, no clamping, no denoising, CPU).

Tolerances come from both noise levels, measured rather than guessed: each side bakes twice with different
seeds. For two independent estimates X1, X2 of one texel, the variance of their mean is estimated by
(X1 − X2)² / 4. With P, C the photon and Cycles means and v = v_P + v_C per texel:

* per-object mean: |mean(P) − mean(C)| ≤ 4 · sqrt(Σ v) / n + the mean texel-footprint term. The 4 standard
  errors are the noise allowance; the footprint term (``footprint``) covers what is not noise: Cycles samples
  texel centres, photon_bake averages over each texel's surface;
* per texel: z = (P − C) / sqrt(v̄), with v̄ the 3×3 local mean of v (a single difference is a one-sample variance
  estimate, too noisy to divide by) and v including the texel-footprint term (``footprint``: Cycles bakes texel
  centres, photon_bake texel surface averages); unbiased noise gives mean(z²) ≈ 1, we require ≤ 3 (bias would
  show as growth with the sample count).

Each scene also bakes with ``gather='DIRECT'`` and ``'NONE'``, whose per-object means must agree with FULL's
(``compare_gather_modes``).

Only interior texels are compared: valid texels (baked, not dilated: buried texels under the cube are left out)
whose 8 neighbours are valid too (chart borders are partially covered and dilated). Maps are 32², 3 objects, ~250 k photons and 64 Cycles samples per bake.
"""

from __future__ import annotations

import math

import bpy
import numpy as np
import pytest

import pb_scenes as S
from photon_bake.blender.assign import assign
from photon_bake.blender.extract import extract

pytestmark = [pytest.mark.blender, pytest.mark.slow]

RES = 32
PHOTONS = 250_000
SAMPLES = 64


def room():
    """A floor, a back wall and a cube, each with its own material (Cycles bakes into the active image node)."""
    floor = S.plane("Floor", 2.0, mat=S.material("FloorMat", (0.7, 0.7, 0.7)), subdiv=2)
    wall = S.plane("Wall", 2.0, mat=S.material("WallMat", (0.3, 0.6, 0.3)), subdiv=2)
    wall.rotation_euler = (math.radians(90), 0, 0)
    wall.location = (0, 1.0, 1.0)
    cube = S.box("Cube", 0.5, mat=S.material("CubeMat", (0.8, 0.3, 0.2)), location=(-0.3, 0.2, 0.25))
    for ob in (floor, wall, cube):
        ob.photon_bake.resolution = RES
    return [floor, wall, cube]


def photon_maps(seed, gather="FULL"):
    """Bake with the engine (no material wiring): {object: (pixels, valid texels, fully open texels)}. The maps
    are not denoised: the comparisons judge the estimators per texel, with the two seeds' difference as each
    texel's noise (the denoiser keeps every chart's light, tests/test_post.py)."""
    from photon_bake.engine.bake import bake

    s = bpy.context.scene.photon_bake
    s.seed = seed
    s.gather = gather
    s.denoiser = 'NONE'
    extracted = extract(bpy.context)
    result = bake(extracted.scene, extracted.settings)
    if s.unwrap != 'EXISTING':  # the first bake writes the lightmap UV layer that the other bakes reuse
        s.apply_materials = False
        assign(bpy.context, extracted, result)
        s.unwrap = 'EXISTING'
    return {lm.name: (np.asarray(lm.pixels, np.float64), np.asarray(lm.valid), np.asarray(lm.open_fraction) == 1)
            for lm in result.lightmaps}


def cycles_maps(objects, seed):
    scene = bpy.context.scene
    scene.render.engine = 'CYCLES'
    c = scene.cycles
    c.device = 'CPU'
    c.samples = SAMPLES
    c.seed = seed
    c.use_denoising = False
    c.max_bounces = c.diffuse_bounces = 64
    c.glossy_bounces = c.transmission_bounces = c.volume_bounces = c.transparent_max_bounces = 0
    c.sample_clamp_direct = c.sample_clamp_indirect = 0.0
    if hasattr(c, "use_adaptive_sampling"):
        c.use_adaptive_sampling = False
    if hasattr(c, "light_sampling_threshold"):
        c.light_sampling_threshold = 0.0
    images = {}
    for ob in objects:
        img = bpy.data.images.new(f"ref_{ob.name}", RES, RES, alpha=True, float_buffer=True)
        nt = ob.material_slots[0].material.node_tree
        node = nt.nodes.new("ShaderNodeTexImage")
        node.image = img
        nt.nodes.active = node
        images[ob.name] = (img, nt, node)
        ob.select_set(True)
    bpy.context.view_layer.objects.active = objects[0]
    bpy.ops.object.bake(type='DIFFUSE', pass_filter={'DIRECT', 'INDIRECT'}, uv_layer="PhotonBake", margin=0,
                        use_clear=True, target='IMAGE_TEXTURES')
    out = {}
    for name, (img, nt, node) in images.items():
        px = np.empty(RES * RES * 4, np.float32)
        img.pixels.foreach_get(px)
        out[name] = px.reshape(RES, RES, 4)[..., :3].astype(np.float64)
        nt.nodes.remove(node)
        bpy.data.images.remove(img)
    return out


def interior(covered):
    m = covered.copy()
    h, w = covered.shape
    pad = np.pad(covered, 1)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            m &= pad[1 + dy:1 + dy + h, 1 + dx:1 + dx + w]
    return m


def box3(a):
    pad = np.pad(a, ((1, 1), (1, 1), (0, 0)), mode="edge")
    return sum(pad[1 + dy:1 + dy + a.shape[0], 1 + dx:1 + dx + a.shape[1]] for dy in (-1, 0, 1)
               for dx in (-1, 0, 1)) / 9.0


def footprint(P):
    """(H, W, 3) how far a texel's surface average may lie from its centre's value: half the largest change to
    a side neighbour (the field changes by about that much between the centre and the texel's edge). Cycles
    bakes the point at each texel centre, photon_bake the average over the texel's surface: where the light
    varies within a texel (shadow edges, near a light) the two differ by this much without either being wrong."""
    pad = np.pad(P, ((1, 1), (1, 1), (0, 0)), mode="edge")
    h, w = P.shape[:2]
    change = [np.abs(pad[1 + dy:1 + dy + h, 1 + dx:1 + dx + w] - P) for dy, dx in ((0, 1), (0, -1), (1, 0), (-1, 0))]
    return 0.5 * np.max(change, axis=0)


def compare(objects, gather_modes=True):
    p1, p2 = photon_maps(0), photon_maps(1)
    c1, c2 = cycles_maps(objects, 0), cycles_maps(objects, 1)
    report = []
    for ob in objects:
        name = ob.name
        mask = interior(p1[name][1] & p2[name][1])
        P, C = (p1[name][0] + p2[name][0]) / 2, (c1[name] + c2[name]) / 2
        v = (p1[name][0] - p2[name][0]) ** 2 / 4 + (c1[name] - c2[name]) ** 2 / 4 + footprint(P) ** 2
        vbar = box3(v)
        n = int(mask.sum())
        assert n > RES * RES // 8, f"{name}: only {n} interior texels"
        mp, mc = P[mask].mean(axis=0), C[mask].mean(axis=0)
        se = np.sqrt(v[mask].sum(axis=0)) / n
        tol = 4 * se + footprint(P)[mask].mean(axis=0)
        valid = mask[..., None] & (vbar > 1e-12 * max(mc.max(), 1e-9))
        z2 = float(((P - C) ** 2 / np.where(valid, vbar, 1.0))[np.broadcast_to(valid, P.shape)].mean())
        report.append(f"{name}: photon {mp.round(4)} cycles {mc.round(4)} tol {tol.round(4)} mean z² {z2:.2f}")
        assert np.all(np.abs(mp - mc) <= tol), "\n".join(report)
        assert z2 <= 3.0, "\n".join(report)
    print("\n".join(report))
    if gather_modes:
        compare_gather_modes(objects, p1, p2)


def compare_gather_modes(objects, f1, f2):
    """DIRECT and NONE estimate the same irradiance as FULL: per-object means over the interior texels that are
    wholly open (NONE divides a partly buried texel by its whole area, the gathered modes by its open part)
    agree within 4 combined standard errors (each from its two seeds, as above) plus 0.5 %, the float32 and
    texel-weighting slack (a 2 % bias of a mode fails on every object here)."""
    report = []
    for mode in ("DIRECT", "NONE"):
        m1, m2 = photon_maps(0, mode), photon_maps(1, mode)
        for ob in objects:
            name = ob.name
            mask = interior(f1[name][1] & f2[name][1] & f1[name][2] & f2[name][2])
            full, other = (f1[name][0] + f2[name][0]) / 2, (m1[name][0] + m2[name][0]) / 2
            v = (f1[name][0] - f2[name][0]) ** 2 / 4 + (m1[name][0] - m2[name][0]) ** 2 / 4
            n = int(mask.sum())
            a, b = full[mask].mean(axis=0), other[mask].mean(axis=0)
            tol = 4 * np.sqrt(v[mask].sum(axis=0)) / n + 5e-3 * a
            report.append(f"{mode} {name}: FULL {a.round(4)} {mode} {b.round(4)} tol {tol.round(4)} ({n} texels)")
            assert np.all(np.abs(a - b) <= tol), "\n".join(report)
    print("\n".join(report))


def test_point(empty):
    objects = room()
    S.light("POINT", 60.0, location=(0.4, -0.4, 1.4))
    compare(objects)


def test_spot(empty):
    objects = room()
    S.light("SPOT", 150.0, location=(0.0, -0.6, 1.6), rotation=(math.radians(25), 0, 0),
            spot_size=math.radians(80), spot_blend=0.3)
    compare(objects)


def test_area(empty):
    objects = room()
    S.light("AREA", 80.0, location=(0.2, -0.2, 1.5), shape='RECTANGLE', size=0.6, size_y=0.3)
    compare(objects)


def test_sun(empty):
    objects = room()
    S.light("SUN", 2.0, rotation=(math.radians(35), math.radians(20), 0), angle=math.radians(2))
    compare(objects)


def test_two_sided_emissive_mesh(empty):
    """A plain Emission material lights both sides in Cycles; the bake must too (the lamp faces down, the wall
    behind it is lit by its back face)."""
    objects = room()
    lamp = S.plane("Lamp", 0.4, z=1.0, flip=True, mat=S.material("LampMat", emission=(1.0, 0.9, 0.7),
                                                                  strength=25.0, shader="EMISSION"))
    lamp.rotation_euler = (math.radians(60), 0, 0)
    lamp.location = (0.0, 0.4, 0.0)
    lamp.photon_bake.include = False
    extracted = extract(bpy.context)
    assert extracted.scene.objects[-1].emission_two_sided.all()
    compare(objects)


def test_emissive_mesh(empty):
    objects = room()
    lamp = S.plane("Lamp", 0.4, z=1.4, flip=True, mat=S.one_sided_emitter("LampMat", (1.0, 0.9, 0.7), 25.0))
    lamp.photon_bake.include = False
    extracted = extract(bpy.context)
    lamp_obj = extracted.scene.objects[-1]
    assert not lamp_obj.emission_two_sided.any()  # the one-sided idiom is understood: front face only
    assert np.allclose(lamp_obj.emission, np.array([1.0, 0.9, 0.7]) * 25.0)
    compare(objects)


def test_shading_normals(empty):
    """Cycles shades about the interpolated shading normal, and so do the gathering passes. A plate 0.6 m above
    the floor whose custom normals all lean 35° towards a sun 45° from the zenith (the classroom's ChairWood_032
    leans 23°) reads cos 10° of the sun's irradiance in both; with face normals photon_bake read cos 45°, 0.72 of
    Cycles' mean. A smooth-shaded low-poly sphere (12 × 6 faces) checks the interpolation, and that the
    directions below a face's plane count as Cycles counts them, near the terminator. ``DIRECT`` and ``NONE``
    agree with ``FULL``: their photons deposit about the shading normal too (the plate read cos 45° in ``NONE``
    with face normals)."""
    objects = room()
    plate = S.plane("Plate", 0.6, z=0.6, mat=S.material("PlateMat", (0.8, 0.8, 0.8)), location=(0.45, -0.5, 0))
    S.lean_normals(plate, (-math.sin(math.radians(35)), 0.0, math.cos(math.radians(35))))
    ball = S.uv_sphere("Ball", 0.3, 12, 6, mat=S.material("BallMat", (0.8, 0.8, 0.8)), location=(0.5, 0.4, 0.3))
    for ob in (plate, ball):
        ob.photon_bake.resolution = RES
    S.light("SUN", 2.0, rotation=(0, math.radians(-45), 0), angle=math.radians(2))
    compare(objects + [plate, ball])


def test_light_from_a_back_face(empty):
    """Faces reflect on both sides in Cycles. A plate over the room, facing down, takes the sun on its back
    face and throws it onto the upper wall; the final gather's rays that meet that back face read the photons'
    back-face light (with back faces black the wall's texels were far from Cycles', mean z² 13.8, its mean 0.96
    of Cycles')."""
    objects = room()
    plate = S.plane("Plate", 1.0, z=1.3, flip=True, mat=S.material("PlateMat", (0.9, 0.9, 0.9)),
                    location=(0.0, 0.2, 0.0))
    plate.photon_bake.resolution = RES
    S.light("SUN", 2.0, rotation=(math.radians(35), math.radians(20), 0), angle=math.radians(2))
    compare(objects + [plate])
