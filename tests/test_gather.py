"""The gathering passes (``gather='FULL'``, the PHYSICAL default): direct light per texel against closed forms,
the final gather's one bounce against a closed form, and the three gather modes against each other.

A gathered texel is the weighted mean of its sample points' estimates, so where each point's estimate is exact
(an unshadowed point light, the world over an open plane) the texel lies between the smallest and the largest
value of the exact irradiance over the texel's square: that range, computed from the geometry, is the band.
"""

from __future__ import annotations

import math
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from analytic_scenes import (black_plane, box_on_floor, grid_plane, icosphere, normal_bound, planar_uv, quad_mesh,
                             t_bound, texel_centres, tilted_plane, turned_blocker_scene)
from photon_bake.engine import gather, texel_light
from photon_bake.engine.bake import bake
from photon_bake.engine.gather import (LIGHT_SAMPLES_PER_POINT, MIN_POINTS_PER_TEXEL, WEIGHT,
                                       TexelGatherer, light_samples_per_point, points_per_texel,
                                       samples_per_point)
from photon_bake.engine.lights import SceneLights
from photon_bake.engine.object_map import ObjectMap, per_triangle_map
from photon_bake.engine.plan import TracePlan, TraceRules, shading_normals
from photon_bake.engine.rasterize import rasterize
from photon_bake.engine.scene import AreaLight, MeshObject, PointLight, Scene, SunLight
from photon_bake.engine.settings import BakeSettings, UnwrapSettings
from photon_bake.engine.tally import FluxTally
from photon_bake.engine.texel_samples import (SLIVER_COVERAGE, SLIVER_TERMS, TexelSampler, sample_bounds,
                                              square_terms)
from photon_bake.engine.transport import PhotonTracer
from photon_bake.engine.unwrap import unwrap

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
from cornell_box import cornell_box_scene  # noqa: E402


def test_point_light_over_a_plane_is_exact_up_to_the_texel_footprint(seed):
    half, res, height, power = 2.0, 32, 1.0, 1000.0
    result = bake(Scene([black_plane(half, res)], [PointLight((0, 0, height), power)]),
                  BakeSettings(photons=1000, seed=seed, workers=1))
    e = np.pi * result.lightmaps[0].pixels[..., 0].astype(np.float64)
    x, y = texel_centres(res, half)
    texel = 2 * half / res
    r_near = np.hypot(np.maximum(np.abs(x) - texel / 2, 0), np.maximum(np.abs(y) - texel / 2, 0))
    r_far = np.hypot(np.abs(x) + texel / 2, np.abs(y) + texel / 2)
    intensity = power / (4 * np.pi)
    high = intensity * height / (height**2 + r_near**2) ** 1.5  # E = I·h/(h² + r²)^{3/2} is monotone in r
    low = intensity * height / (height**2 + r_far**2) ** 1.5
    tol = 1e-5 * high  # float32 storage
    assert np.all((e >= low - tol) & (e <= high + tol))


def test_uniform_world_over_an_open_plane_is_pi_radiance(seed):
    radiance = np.array([0.5, 1.0, 2.0])
    result = bake(Scene([black_plane(1.0, 8)], world_radiance=radiance),
                  BakeSettings(photons=1000, seed=seed, workers=1))
    # every cosine ray escapes and brings exactly πL: E/π = L in every texel, up to float32
    lm = result.lightmaps[0]
    np.testing.assert_allclose(lm.pixels, np.broadcast_to(radiance, (8, 8, 3)), rtol=1e-5)
    # the sky is shown from the final gather's escaping rays: the passes hold it there, and nothing as direct
    assert lm.valid.all() and (lm.direct == 0).all()
    np.testing.assert_allclose(lm.indirect, lm.pixels, rtol=1e-6)


@pytest.mark.parametrize("workers", [1, 2])
def test_shading_normals_turn_the_sun_and_the_sky(seed, workers):
    """A plane whose shading normals lean 40° from its face (ChairWood_032 of the classroom leans 23°): a sun
    straight down gives E·cos 40° in every texel, exactly (one sample per point, all unblocked); a uniform sky of
    radiance L gives πL·(1 + cos 40°)/2 (a tilted surface sees the sky above the face's plane, the isotropic-sky
    formula: the directions below it enter the object and add nothing; the plane is grey, so a gather ray let
    through below would find the plane itself). The sky's texels are Monte Carlo means of 128 stratified rays
    each: their mean is held to ``normal_bound`` standard errors measured from the texels themselves. A sun 5°
    below the face's plane, 45° above the shading normal's, gives nothing (without the rule, shadow rays from
    the points along the far edge pass the plane's edge). With face normals the sun would read E and the sky
    πL. Two workers read the normals from the plan file."""
    tilt, irradiance, radiance = math.radians(40.0), 3.0, 0.7
    settings = BakeSettings(photons=1000, seed=seed, workers=workers)
    sun = bake(Scene([tilted_plane(1.0, 16, tilt)], [SunLight((0, 0, -1), irradiance)]), settings)
    np.testing.assert_allclose(np.pi * sun.lightmaps[0].pixels, irradiance * math.cos(tilt), rtol=1e-5)
    below = (-math.sin(math.radians(95)), 0, -math.cos(math.radians(95)))  # travelling towards −x, upwards
    grazing = bake(Scene([tilted_plane(1.0, 16, tilt)], [SunLight(below, irradiance)]), settings)
    assert (grazing.lightmaps[0].pixels == 0).all()
    sky = bake(Scene([tilted_plane(1.0, 16, tilt, albedo=0.5)], world_radiance=np.full(3, radiance)), settings)
    e = np.pi * sky.lightmaps[0].pixels[..., 0].astype(np.float64).ravel()
    expected = np.pi * radiance * (1 + math.cos(tilt)) / 2
    stderr = e.std(ddof=1) / math.sqrt(len(e))
    assert abs(e.mean() - expected) < normal_bound() * stderr + 1e-5 * expected, (e.mean(), expected, stderr)
    assert abs(e.mean() - np.pi * radiance) > 0.1 * expected


def test_smooth_normals_are_interpolated_over_each_face(seed):
    """Corner normals of a dome (n ∝ (x, y, 2) at each vertex of a 16 × 16-cell plane) under a sun straight
    down: each texel shows E·n_z of its own points' normals, between the least and the largest n_z over the
    texel's square (n_z falls with the distance from the centre; the interpolated normal between two corners
    stays within their range up to 1e-3 here). A per-face normal would read E everywhere."""
    half, res, irradiance = 1.0, 32, 2.0
    plane = grid_plane("dome", half, 16, albedo=0.0, emission=0.0, resolution=res)
    plane = replace(plane, lightmap_uv=planar_uv(plane, half))
    p = plane.positions.astype(np.float64)
    field = np.column_stack([p[:, 0], p[:, 1], np.full(len(p), 2.0)])
    plane = replace(plane, corner_normals=field[plane.triangles])
    result = bake(Scene([plane], [SunLight((0, 0, -1), irradiance)]), BakeSettings(photons=1000, seed=seed,
                                                                                     workers=1))
    e = np.pi * result.lightmaps[0].pixels[..., 0].astype(np.float64) / irradiance
    x, y = texel_centres(res, half)
    texel = 2 * half / res
    r_near = np.hypot(np.maximum(np.abs(x) - texel / 2, 0), np.maximum(np.abs(y) - texel / 2, 0))
    r_far = np.hypot(np.abs(x) + texel / 2, np.abs(y) + texel / 2)
    high, low = 2 / np.sqrt(4 + r_near**2), 2 / np.sqrt(4 + r_far**2)
    assert np.all((e >= low - 1e-3) & (e <= high + 1e-3))
    assert e.min() < 0.85


def test_shading_normals_are_unit_and_on_the_front_side():
    """A corner normal behind its face is mirrored through the face's plane; a missing or broken one (zero,
    not finite) is the face's normal."""
    face = np.array([[0.0, 0.0, 1.0]] * 2)
    corners = np.array([[[0.0, 0.6, -0.8], [0.0, 0.0, 0.0], [np.nan, 0.0, 1.0]],
                        [[3.0, 0.0, 4.0], [0.0, 0.0, -1.0], [0.0, 0.0, 2.0]]])
    n = shading_normals(corners, face)
    np.testing.assert_allclose(n, [[[0, 0.6, 0.8], [0, 0, 1], [0, 0, 1]], [[0.6, 0, 0.8], [0, 0, 1], [0, 0, 1]]],
                               atol=1e-7)
    np.testing.assert_array_equal(shading_normals(None, face), np.repeat(face[:, None], 3, axis=1))


@pytest.mark.parametrize("gather", ["FULL", "DIRECT", "NONE"])
def test_the_passes_add_up_to_the_map(seed, gather):
    """Under a point light, a black plane beside a white wall: the result's direct and indirect passes (E/π,
    valid texels, 0 elsewhere) add up to the map; the direct pass is the lamp's light alone, texel by texel what
    the plane bakes without the wall (same seed, same points; the wall shadows none of them), and the indirect
    one holds the wall's bounce. NONE has no passes."""
    plane = black_plane(1.0, 16)
    wall = quad_mesh("wall", (0, 0, 0), 1.0, 1.0, albedo=0.8, emission=0.0, bake=False)
    wall = replace(wall, positions=wall.positions[:, [2, 1, 0]] + (1.0, 0, 1.0))  # the plane x = 1, facing −x
    assert np.cross(*(wall.corners[0, 1:] - wall.corners[0, 0]))[0] < 0
    settings = BakeSettings(photons=20_000, seed=seed, workers=1, gather=gather)
    lamp = [PointLight((0, 0, 1.0), 500.0)]
    lm = bake(Scene([plane, wall], lamp), settings).lightmaps[0]
    if gather == "NONE":
        assert lm.direct is None and lm.indirect is None
        return
    ok = lm.valid
    np.testing.assert_allclose(lm.direct[ok] + lm.indirect[ok], lm.pixels[ok], rtol=1e-5, atol=1e-7)
    assert (lm.direct[~ok] == 0).all() and (lm.indirect[~ok] == 0).all()
    alone = bake(Scene([plane], lamp), settings).lightmaps[0]
    # rtol: the wall widens the scene, and the points' lift off the surface follows its size (~1e-5 relative)
    np.testing.assert_allclose(lm.direct[ok], alone.pixels[ok], rtol=1e-4)
    assert lm.indirect[ok].mean() > 1e-3 * lm.direct[ok].mean()


def test_disk_light_on_its_axis(seed):
    """A disk light 1 m above a black plane: texels within 3 cm of the axis show πL·R²/(R² + h²) (which varies
    by < 0.2 % over that distance); each point's estimate is a random area sample, so the band is the standard
    error of their mean, measured from the texels themselves."""
    radius, height, radiance, half, res = 0.5, 1.0, 10.0, 1.0, 64
    power = radiance * np.pi * (np.pi * radius**2)
    scene = Scene([black_plane(half, res)], [AreaLight((0, 0, height), (1, 0, 0), (0, 1, 0), power, "DISK",
                                                        2 * radius)])
    result = bake(scene, BakeSettings(denoiser="NONE", photons=1000, seed=seed, workers=1))
    x, y = texel_centres(res, half)
    near = np.hypot(x, y) < 0.03
    e = np.pi * result.lightmaps[0].pixels[..., 0][near].astype(np.float64)
    expected = np.pi * radiance * radius**2 / (radius**2 + height**2)
    stderr = e.std(ddof=1) / math.sqrt(len(e))
    assert abs(e.mean() - expected) < normal_bound() * stderr + 2e-3 * expected, (e.mean(), expected, stderr)


def test_sun_shadow_edge_is_sharp_and_in_place(seed):
    """A black blocker at 1 m, a sun straight down: texels wholly outside the shadow get E, wholly inside 0, and
    the one texel column the edge crosses (at 16.5 texels from the centre) lies in between: a 0 → E rise
    within one texel."""
    half, res, irradiance, edge = 2.0, 128, 3.0, 0.515625
    blocker = quad_mesh("blocker", (0, 0, 1.0), edge, edge, albedo=0.0, emission=0.0, bake=False)
    result = bake(Scene([black_plane(half, res), blocker], [SunLight((0, 0, -1), irradiance)]),
                  BakeSettings(denoiser="NONE", photons=1000, seed=seed, workers=1))
    e = np.pi * result.lightmaps[0].pixels[..., 0].astype(np.float64)
    x, y = texel_centres(res, half)
    texel = 2 * half / res
    inside = (np.abs(x) + texel / 2 < edge) & (np.abs(y) + texel / 2 < edge)
    outside = (np.abs(x) - texel / 2 > edge) | (np.abs(y) - texel / 2 > edge)
    np.testing.assert_allclose(e[outside], irradiance, rtol=1e-5)
    np.testing.assert_allclose(e[inside], 0.0, atol=1e-6)
    crossing = ~inside & ~outside & (np.abs(y) < edge - texel)  # the edge column along x, away from corners
    assert np.all((e[crossing] > 0.3 * irradiance) & (e[crossing] < 0.7 * irradiance))


def test_sun_shadow_edges_are_sampled_again_without_bias(seed, monkeypatch):
    """A black blocker turned 30° about z over a black plane, a sun straight down: the texels its shadow's edges
    cross are sampled again with ``RESAMPLE_POINTS`` times the points (``texel_light.direct_pass``). The map's
    mean is E times the lit share of the plane, 1 − (1.6 m)² / (4 m)²: the crossing texels' values are means of
    32 · 8 points of 0 or E each, a standard error below 0.5 E / √256 on each of about 120 of 4096 texels, and
    the mean's bound is ``normal_bound`` of that. Between two seeds the crossing texels differ by about 1/√8 of
    what a second look with no more points (``RESAMPLE_POINTS = 1``) leaves (measured: 0.25); 0.6 allows the
    RMS of about 120 differences its own error, and a pass that resampled nothing would read 1."""
    half, res, irradiance, side = 2.0, 64, 3.0, 0.8
    scene = turned_blocker_scene()

    def maps(seed_: int) -> np.ndarray:
        result = bake(scene, BakeSettings(denoiser="NONE", stitch_seams=False, photons=1000, seed=seed_,
                                          workers=1))
        return np.pi * result.lightmaps[0].pixels[..., 0].astype(np.float64)

    first, second = maps(seed), maps(seed + 1)
    lit = 1.0 - (2 * side) ** 2 / (2 * half) ** 2
    crossing = ((first > 0) & (first < irradiance * (1 - 1e-5))) | ((second > 0) & (second < irradiance * (1 - 1e-5)))
    assert 100 < crossing.sum() < 200, crossing.sum()
    stderr = 0.5 * irradiance / math.sqrt(32 * texel_light.RESAMPLE_POINTS) * math.sqrt(crossing.sum()) / res**2
    assert abs(first.mean() - lit * irradiance) < normal_bound() * stderr + 1e-5 * irradiance, (first.mean(), lit)
    noise = np.sqrt(np.mean((first - second)[crossing] ** 2))
    monkeypatch.setattr(texel_light, "RESAMPLE_POINTS", 1)
    plain = np.sqrt(np.mean((maps(seed) - maps(seed + 1))[crossing] ** 2))
    assert noise < 0.6 * plain, (noise, plain)


def test_a_soft_suns_penumbra_noise_falls_with_the_points(seed):
    """The turned blocker's shadow under a sun of 5° (a penumbra about 1.4 texels wide), whose texels the
    direct pass looks at again from their own squares: between two seeds the penumbra texels (5–95 % of E)
    differ by about 1/√16 as much at 512 direct samples as at 32 (measured 0.019 and 0.072 of E RMS: 0.26). Were
    each point's sample taken in the order of its position's sequence, the (position, direction) pairs of a
    texel would be one lattice and the noise would not fall (measured 0.27 of E at both counts); the bound is
    0.5."""
    scene = turned_blocker_scene(math.radians(5.0))

    def noise(samples: int) -> float:
        maps = [np.pi * bake(scene, BakeSettings(denoiser="NONE", stitch_seams=False, photons=1000, seed=s,
                                                 workers=2, direct_samples=samples)).lightmaps[0].pixels[..., 0]
                for s in (seed, seed + 1)]
        penumbra = (maps[0] > 0.05 * 3.0) & (maps[0] < 0.95 * 3.0)
        assert penumbra.sum() > 100, penumbra.sum()
        return float(np.sqrt(np.mean((maps[0] - maps[1]).astype(np.float64)[penumbra] ** 2)))

    few, many = noise(32), noise(512)
    assert many < 0.5 * few, (few, many)


def test_the_direct_pass_looks_again_at_disagreeing_and_partly_buried_texels():
    """``resampled_texels`` on a hand-made direct-pass tally of four points per texel (weight 1 m² each, grey
    light of luminance y): alike points, a dark texel and a wholly buried one are left; points that disagree
    by more than ``RESAMPLE_SPREAD`` of their mean, or a texel with one of its points buried, are taken."""
    def texel(values, buried=0):
        row = np.zeros(gather.CHANNELS["direct"])
        for y in values:
            row[gather.RGB] += y
            row[gather.WEIGHT] += 1.0
            row[gather.OPEN] += 1.0
            row[gather.SQUARES] += y * y
        row[gather.PROBED] = len(values) + buried
        return row

    spread = texel_light.RESAMPLE_SPREAD
    rows = [texel([1.0] * 4), texel([0.0] * 4), texel([], buried=4),
            texel([1 - 0.9 * spread, 1 + 0.9 * spread] * 2), texel([1 - 1.1 * spread, 1 + 1.1 * spread] * 2),
            texel([1.0, 1.0, 0.0, 1.0]), texel([1.0] * 3, buried=1)]
    np.testing.assert_array_equal(texel_light.resampled_texels(np.array(rows)), [4, 5, 6])


@pytest.mark.parametrize("floor_baked", [True, False], ids=["floor with lightmap", "floor without lightmap"])
def test_final_gather_one_bounce_from_a_sunlit_floor(seed, floor_baked):
    """A black plate facing down at 1 m over a 100 m floor of albedo ρ, a sun 60° from the zenith: the floor's
    radiance is ρ·E·cos 60°/π, so the plate's irradiance is ρ·E·cos 60° (closed form, an infinite floor).
    Bias bounds: the floor beyond 50 m sends 1/(1 + 50²) = 4e-4 of it; the plate's 2 cm² shadow, 1.7 m away,
    about 2e-4. The floor is seen through its own lightmap, or (not baked) through the one-texel-per-triangle map
    the final gather keeps for objects without one."""
    rho, irradiance, height = 0.6, 2.0, 1.0
    floor = quad_mesh("floor", (0, 0, 0), 50.0, 50.0, albedo=rho, emission=0.0, bake=floor_baked)
    plate = quad_mesh("plate", (0, 0, height), 0.05, 0.05, facing_up=False, albedo=0.0, emission=0.0,
                      resolution=8)
    plate = replace(plate, lightmap_uv=planar_uv(plate, 0.05))
    sun = SunLight((math.sin(math.radians(60)), 0, -math.cos(math.radians(60))), irradiance)
    result = bake(Scene([floor, plate], [sun]), BakeSettings(photons=200_000, seed=seed, workers=1,
                                                              texels_per_unit=0.2))
    e = np.pi * result.lightmaps[-1].pixels[..., 0].astype(np.float64)
    expected = rho * irradiance * 0.5
    # per ray the value is constant (ρ·E_floor) unless the ray leaves the floor, so the texels' spread is the
    # Monte Carlo part of the band
    stderr = e.std(ddof=1) / math.sqrt(e.size)
    assert abs(e.mean() - expected) < normal_bound() * stderr + 1e-3 * expected, (e.mean(), expected)


def object_means(result) -> np.ndarray:
    """Area-weighted mean E/π (RGB) per lightmap."""
    return np.array([(lm.pixels * lm.texel_area_m2[..., None]).sum(axis=(0, 1)) / lm.texel_area_m2.sum()
                     for lm in result.lightmaps])


def lifted_blocks(scene: Scene, lift_m: float) -> Scene:
    """The scene with the Cornell blocks raised off the floor (no buried floor texels, which the gathered modes
    leave out and the pure histogram counts dark)."""
    objects = [replace(o, positions=o.positions + (0, 0, lift_m)) if o.name.endswith("_block") else o
               for o in scene.objects]
    return replace(scene, objects=objects)


def open_to_the_sky(scene: Scene) -> Scene:
    """The Cornell box without its ceiling and light, under a uniform sky: the world's light enters from above."""
    objects = [o for o in scene.objects if o.name not in ("ceiling", "light")]
    return replace(scene, objects=objects, world_radiance=np.array([1.0, 0.9, 0.8]))


@pytest.mark.parametrize("lighting", ["ceiling light", "open to the sky"])
def test_the_three_gather_modes_agree_on_the_cornell_box(streams, lighting):
    """FULL, DIRECT and NONE estimate the same irradiance: their per-object means agree within their combined
    noise, measured from three independent seeds per mode (Student's t with 2 degrees of freedom would need
    ~1000σ at 1e-6, so the band is 5 combined standard errors plus 0.5 %: each mode's own seed-to-seed spread
    stays below 0.3 % here, and a 2 % bias of any mode fails). Under the sky, FULL shows the world's light from
    its final gather's escaping rays, DIRECT from its light samples and NONE from photons."""
    scene = lifted_blocks(cornell_box_scene(), 0.01)
    if lighting == "open to the sky":
        scene = open_to_the_sky(scene)
    seeds = [int(g.integers(1 << 30)) for g in streams(3)]
    means = {}
    for mode in ("FULL", "DIRECT", "NONE"):
        means[mode] = np.array([object_means(bake(scene, BakeSettings(photons=600_000, seed=s, gather=mode,
                                                                       texels_per_unit=30)))
                                for s in seeds])
    full = means["FULL"].mean(axis=0)
    for mode in ("DIRECT", "NONE"):
        other = means[mode].mean(axis=0)
        stderr = np.sqrt(means["FULL"].var(axis=0, ddof=1) / 3 + means[mode].var(axis=0, ddof=1) / 3)
        assert np.all(np.abs(full - other) < 5 * stderr + 5e-3 * full), (mode, full, other)


@pytest.mark.parametrize("rule", [True, False], ids=["buried points left out", "rule switched off"])
def test_floor_texels_a_box_half_covers_are_not_darkened(seed, monkeypatch, rule):
    """A black box standing on a white floor under a sun straight above: with the buried-area rule every floor
    texel outside the box's footprint, the half-covered ones included, holds E/π (their buried part is left
    out); with the rule off (PHOTON_BAKE_KEEP_BURIED=1, read by the workers) the half-covered texels are darker
    by about the share the box covers (40 %). The floor's reflection goes to the empty sky, so E is exactly the sun's."""
    if not rule:
        monkeypatch.setenv("PHOTON_BAKE_KEEP_BURIED", "1")
    half, res, irradiance = 1.0, 32, 2.0
    texel = 2 * half / res
    box_half = 3.4 * texel  # the box's sides cover 40 % of the texels they cross, whose centres lie outside
    floor, box = box_on_floor(half, res, box_half)
    result = bake(Scene([floor, box], [SunLight((0, 0, -1), irradiance)]),
                  BakeSettings(photons=20_000, seed=seed, workers=1))
    e = np.pi * result.lightmaps[0].pixels[..., 0].astype(np.float64)
    x, y = texel_centres(res, half)
    outside_centre = (np.abs(x) > box_half) | (np.abs(y) > box_half)  # the texel centre is off the footprint
    half_covered = outside_centre & (np.abs(x) - texel / 2 < box_half) & (np.abs(y) - texel / 2 < box_half)
    assert half_covered.sum() == 4 * 8 - 4  # 8 per side; the 4 corner texels belong to two sides
    if rule:
        np.testing.assert_allclose(e[outside_centre], irradiance, rtol=0.02)
    else:  # 40 % of each is buried, so about 0.6·E (a few texels' 16 points sample their covered part unevenly)
        assert e[half_covered].mean() < 0.7 * irradiance


def test_photons_deposit_nothing_at_their_first_hit_when_the_direct_light_is_gathered(seed):
    """An instrumented count: a sun on a black floor, where every photon dies at its first hit. Depositing from
    the first hit, the tally holds the sun's flux; from the second hit on, exactly nothing."""
    floor = quad_mesh("floor", (0, 0, 0), 1.0, 1.0, albedo=0.0, emission=0.0)
    scene = Scene([floor], [SunLight((0, 0, -1), 1.0)])
    totals = []
    for first in (0, 1):
        plan = TracePlan.build(scene, [per_triangle_map(floor.triangle_areas())],
                               TraceRules(seed=seed, deposit_from_bounce=first))
        tally = FluxTally(plan.texel_count)
        PhotonTracer(plan).trace_batch(0, 20_000, tally)
        totals.append(tally.flux[:-1].sum())
    assert totals[0] > 0 and totals[1] == 0.0


def test_photons_deposit_at_back_faces_per_triangle_where_the_final_gather_reads_them(seed):
    """An instrumented count: a sun shining up at a black floor's back face, where every photon dies at its first
    hit. With ``back_faces`` every photon's flux lands in the floor's triangles' rows after the texels (the sun's
    irradiance times the floor's area, per photon), and nothing in the texels."""
    floor = quad_mesh("floor", (0, 0, 0), 1.0, 1.0, albedo=0.0, emission=0.0)
    plan = TracePlan.build(Scene([floor], [SunLight((0, 0, 1), 1.5)]), [per_triangle_map(floor.triangle_areas())],
                           TraceRules(seed=seed, deposit_from_bounce=1, back_faces=True))
    assert plan.photon_rows == plan.texel_count + 2
    tally = FluxTally(plan.photon_rows)
    PhotonTracer(plan).trace_batch(0, 20_000, tally)
    flux = tally.flux / 20_000
    assert flux[:plan.texel_count + 1].sum() == 0.0
    # the sun's photons cross a rectangle a little wider than the floor, so the share that hits it is binomial:
    # 2 % is over 5 of its standard errors at 20 000 photons
    np.testing.assert_allclose(flux[plan.texel_count + 1:, 0].sum(), 1.5 * 4.0, rtol=0.02)


def test_a_back_face_reflects_into_the_final_gather(seed):
    """A grey plate 0.5 m up, facing down, takes a sun straight down on its back face; a plate beside and above
    it, facing down too, sees only that back face. Its light comes from the back face alone: the final gather
    (FULL) reads it from the photons' back-face rows and agrees with the pure histogram (NONE), each bake's
    object mean held to 4 standard errors of the two modes' seed-to-seed noise plus 1 % (per-triangle back-face
    light against per-texel deposits); with back faces black it read 0."""
    reflector = quad_mesh("reflector", (0, 0, 0.5), 0.5, 0.5, facing_up=False, albedo=0.8, emission=0.0, bake=False)
    receiver = quad_mesh("receiver", (1.6, 0, 1.5), 1.0, 1.0, facing_up=False, albedo=0.5, emission=0.0,
                         resolution=16)
    scene = Scene([receiver, reflector], [SunLight((0, 0, -1), 3.0)])
    means = {}
    for gather_mode in ("FULL", "NONE"):
        maps = [bake(scene, BakeSettings(photons=400_000, seed=s, workers=2, gather=gather_mode)).lightmaps[0]
                for s in (seed, seed + 1)]
        ok = maps[0].valid & maps[1].valid
        a, b = (m.pixels[ok, 0].astype(np.float64) for m in maps)
        means[gather_mode] = ((a + b).mean() / 2, np.sqrt(((a - b) ** 2 / 4).sum()) / ok.sum())
    (full, se_full), (none, se_none) = means["FULL"], means["NONE"]
    assert full > 0.3 * none
    assert abs(full - none) < 4 * np.hypot(se_full, se_none) + 0.01 * none, means


def test_an_object_lit_only_from_behind_is_named_in_one_warning(seed):
    """Two planes under a sun, one with its normals flipped (its front faces the floor): with Lit Side 'Front' the
    bake lights only the front, so the flipped one is black, and the result says so once, naming it."""
    lit = quad_mesh("Lit", (0, 0, 0), 1.0, 1.0, albedo=0.5, emission=0.0, resolution=8)
    flipped = quad_mesh("Flipped", (3, 0, 0), 1.0, 1.0, facing_up=False, albedo=0.5, emission=0.0, resolution=8)
    result = bake(Scene([lit, flipped], [SunLight((0, 0, -1), 3.0)]),
                  BakeSettings(photons=1000, seed=seed, workers=1, lit_side="FRONT"))
    assert len(result.warnings) == 1 and "'Flipped'" in result.warnings[0] and "'Lit'" not in result.warnings[0]
    assert result.lightmaps[1].pixels.max() == 0.0


@pytest.mark.parametrize("rule", [True, False], ids=["buried points left out", "rule switched off"])
def test_floor_texels_a_wall_splits_show_only_the_room_side(seed, monkeypatch, rule):
    """A black floor under a uniform sky, a roof over x > x0 and a single-sided wall at x0 facing into that room;
    the texels the wall crosses are 40 % outside, where the floor sees much more sky than inside. The final
    gather brings the sky's light: it probes the points of those texels and leaves the outside ones out, so they
    match a floor cut at the wall (same texel layout, no surface outside). Band: the 16 per-row differences of
    the two bakes (rows of the same y, away from the room's open ends) have a mean within t_bound(15) of their
    standard error, measured from them. With the rule off the outside points' sky makes them about 4 times
    brighter."""
    if not rule:
        monkeypatch.setenv("PHOTON_BAKE_KEEP_BURIED", "1")
    half, res, height = 1.0, 32, 0.5
    texel = 2 * half / res
    x0 = -0.5 + 0.4 * texel  # crosses the texels of x in [-0.5, -0.5 + texel] at 40 % of their width
    roof = quad_mesh("roof", ((x0 + half) / 2, 0, height), (half - x0) / 2, half, facing_up=False, albedo=0.0,
                     emission=0.0, bake=False)
    wall = MeshObject("wall", np.array([[x0, -half, 0], [x0, half, 0], [x0, half, height], [x0, -half, height]]),
                      np.array([[0, 1, 2], [0, 2, 3]]), albedo=0.0, emission=0.0, bake=False)  # faces +x
    column = int(round((-0.5 + half) / texel))  # the texels the wall crosses
    rows = slice(res // 4, 3 * res // 4)
    split = []
    for centre_x, half_x in ((0.0, half), ((x0 + half) / 2, (half - x0) / 2)):  # whole floor, floor cut at x0
        floor = quad_mesh("floor", (centre_x, 0, 0), half_x, half, albedo=0.0, emission=0.0, resolution=res)
        floor = replace(floor, lightmap_uv=planar_uv(floor, half))
        result = bake(Scene([floor, roof, wall], world_radiance=np.ones(3)),
                      BakeSettings(photons=20_000, seed=seed, workers=1, gather_samples=512))
        split.append(result.lightmaps[0].pixels[rows, column, 0].astype(np.float64))  # E/π in units of L
    difference = split[0] - split[1]
    stderr = difference.std(ddof=1) / np.sqrt(len(difference))
    if rule:
        assert abs(difference.mean()) < t_bound(len(difference) - 1) * stderr, (split, stderr)
    else:
        assert np.all(split[0] > 2 * split[1]), split


def shadowed_corner(res: int, texel: float) -> Scene:
    """A white floor x in [0, 4], |y| < 4 m (albedo 0.8) and a black wall on its edge x = 0, 4 m tall, facing +x,
    both with maps of ``texel`` m (``res``² texels over 8 m); a sun of 3 W/m² behind the wall, so high that its
    shadow on the floor is half a texel wide: the floor texels along the wall are half lit."""
    def mesh(name, corners, uv_axes, albedo):
        obj = MeshObject(name, np.array(corners, float), np.array([[0, 1, 2], [0, 2, 3]]), albedo=albedo,
                         emission=0.0, resolution=res)
        uv = np.stack([(obj.corners[..., axis] + offset) / (res * texel) for axis, offset in uv_axes], -1)
        return replace(obj, lightmap_uv=uv.astype(np.float32))
    floor = mesh("floor", [[0, -4, 0], [4, -4, 0], [4, 4, 0], [0, 4, 0]], ((0, 0), (1, 4)), 0.8)
    wall = mesh("wall", [[0, -4, 0], [0, 4, 0], [0, 4, 4], [0, -4, 4]], ((1, 4), (2, 0)), 0.0)
    elevation = math.atan2(4.0, texel / 2)
    return Scene([floor, wall], [SunLight((math.cos(elevation), 0.0, -math.sin(elevation)), 3.0)])


@pytest.mark.parametrize("rule", [True, False], ids=["close hits gathered at the hit", "rule switched off"])
def test_final_gather_rays_that_land_close_see_the_light_where_they_land(seed, monkeypatch, rule):
    """The wall's lowest texels (0.125 m) gather the floor's light. Their rays that hit the floor land mostly in
    the half-lit texels along the wall, and there mostly in the shadowed half, close to the wall: a lookup of
    the texel's mean reads about 15 % too much on the lowest row (and about 4 % too little on the next, whose
    rays land further out). Gathered at the hit, FULL agrees with DIRECT, whose light on the wall is the photon
    histogram of each texel, on the three lowest rows. Band per row: the two bakes' row means over the 48 texels
    away from the wall's ends, each with its standard error from the spread of its texels (independent samples
    of the same value), within ``normal_bound(3)`` (5.3) combined standard errors; with the rule off
    (PHOTON_BAKE_LOOK_UP_CLOSE_HITS=1, read by the workers) the lowest row reads above that band."""
    if not rule:
        monkeypatch.setenv("PHOTON_BAKE_LOOK_UP_CLOSE_HITS", "1")
    scene = shadowed_corner(64, 0.125)
    rows = {}
    for mode, photons in (("FULL", 200_000), ("DIRECT", 8_000_000)):
        result = bake(scene, BakeSettings(denoiser="NONE", photons=photons, seed=seed, gather=mode, workers=1))
        rows[mode] = np.pi * result.lightmaps[1].pixels[:3, 8:56, 0].astype(np.float64)  # E, W/m²
    mean = {mode: r.mean(axis=1) for mode, r in rows.items()}
    stderr = np.sqrt(sum(r.var(axis=1, ddof=1) / r.shape[1] for r in rows.values()))
    band = normal_bound(3) * stderr
    if rule:
        assert np.all(np.abs(mean["FULL"] - mean["DIRECT"]) < band), (mean, band)
    else:
        assert mean["FULL"][0] - mean["DIRECT"][0] > band[0], (mean, band)


def test_light_samples_per_point_only_where_every_light_has_extent():
    """Several light samples per direct-pass point where every light is extended; one in a scene with a sun or a
    point or spot light of no radius, whose sharp shadow edges need the points' positions instead."""
    plane = black_plane(1.0, 8)
    area = AreaLight((0, 0, 1), (1, 0, 0), (0, 1, 0), 10.0)

    def per_point(*lights):
        return light_samples_per_point(SceneLights.from_scene(Scene([plane], list(lights))))

    assert per_point(area) == per_point(PointLight((0, 0, 1), 10.0, radius_m=0.1)) == LIGHT_SAMPLES_PER_POINT > 1
    assert per_point(area, SunLight((0, 0, -1), 3.0, angle_rad=0.01)) == 1
    assert per_point(area, PointLight((0, 0, 1), 10.0)) == 1


@pytest.mark.parametrize("kind", gather.PASSES)
def test_several_samples_per_point_keep_four_points_per_texel(kind):
    """Few samples per texel are spread over at least ``MIN_POINTS_PER_TEXEL`` points (a chart edge's slivers
    need points), more of them taken several from each point."""
    lights = SceneLights.from_scene(Scene([black_plane(1.0, 8)], [AreaLight((0, 0, 1), (1, 0, 0), (0, 1, 0), 1.0)]))
    most = LIGHT_SAMPLES_PER_POINT if kind == "direct" else gather.FINAL_RAYS_PER_POINT
    for samples in (1, 3, 4, 8, 16, 32, 128, 1000):
        per_point = samples_per_point(kind, samples, lights)
        assert 1 <= per_point <= most
        assert points_per_texel(kind, samples, lights) >= min(samples, MIN_POINTS_PER_TEXEL)
        assert per_point == most or points_per_texel(kind, samples, lights) <= 2 * MIN_POINTS_PER_TEXEL
    assert samples_per_point(kind, 128, lights) == most


def test_a_chart_border_sliver_gets_half_a_texels_points_over_its_own_surface(seed):
    """A geodesic sphere that xatlas cuts into charts has hundreds of texels the chart borders cut to slivers
    (under ``SLIVER_COVERAGE`` of the square covered). Each of its pieces takes ``sliver_terms`` terms over its
    square and keeps those on its triangle, so its points are a sum of Binomial(terms, piece's coverage): at least
    ``SLIVER_COVERAGE`` · ``per_texel`` on average, and over all slivers their count is Σ terms · coverage
    within 5 standard deviations (√ of it, the binomials' bound; a triangle's own points left in the slivers as
    well would add about a third). The points' weights stand for the surface: summed per sliver they are its
    world area on average, to 5 standard deviations of the accepted points' count. No texel gets points from
    both kinds."""
    sphere = icosphere("sphere", 1.0, 3, inward=False, albedo=0.5, emission=0.0)
    atlas = unwrap(sphere, UnwrapSettings())
    grid = rasterize(sphere, atlas)
    plan = TracePlan.build(Scene([sphere], [PointLight((0, 0, 3), 10.0)]), [ObjectMap(atlas, grid)],
                           TraceRules(seed=seed))
    per_texel = 16
    sampler = TexelSampler(plan, per_texel)
    assert np.array_equal(sample_bounds(plan, per_texel), sampler.bounds)
    count, weight = np.zeros(plan.texel_count + 1), np.zeros(plan.texel_count + 1)
    for chunk in range(sampler.chunks):
        points = sampler.points(chunk)
        np.add.at(count, points.texel, 1)
        np.add.at(weight, points.texel, points.weight)
    coverage, covered = grid.coverage.ravel(), grid.covered.ravel()
    sliver = covered & (coverage < SLIVER_COVERAGE)
    assert sliver.sum() > 200, "test set-up: the sphere's map has slivers"
    texels = np.flatnonzero(sliver)
    terms = square_terms(plan, texels, per_texel)  # each of a sliver's pieces takes this many
    thick = coverage[texels] >= 1.0 / SLIVER_TERMS
    assert np.all(terms[thick] * coverage[texels][thick] >= SLIVER_COVERAGE * per_texel - 1e-6)
    expected = float((terms * coverage[texels]).sum())
    assert abs(count[:-1][sliver].sum() - expected) <= 5 * np.sqrt(expected), (count[:-1][sliver].sum(), expected)
    area = grid.area_m2.ravel()[sliver].sum()
    assert abs(weight[:-1][sliver].sum() / area - 1) <= 5 / np.sqrt(expected)
    assert set(sampler.piece_texel.tolist()) <= set(np.flatnonzero(sliver).tolist())
    assert np.all(count[:-1][covered & ~sliver] >= 1)


def gathered_here(plan: TracePlan, kind: str, per_texel: int, *lookups) -> np.ndarray:
    """Red texel values (texels,) W/m² of the gathering pass ``kind`` run in this process (a bake's worker
    processes would not see a patched constant), ``lookups``: the final gather's irradiance and open fractions."""
    gatherer = TexelGatherer(plan, kind, per_texel, *lookups)
    tally = FluxTally(plan.texel_count, gatherer.channels)
    for chunk in range(gatherer.sampler.chunks):
        gatherer.run_chunk(chunk, tally)
    sums = tally.flux[:-1]
    return sums[:, 0] / sums[:, WEIGHT]


def penumbra_direct(seed: int, per_point: int, monkeypatch) -> np.ndarray:
    """Direct-pass texel values (texels,) W/m² of a black plane in the half shadow of a 0.6 m square light that a
    strip 0.4 m above the plane covers in part, 16 light samples per texel taken ``per_point`` at a time."""
    monkeypatch.setattr(gather, "LIGHT_SAMPLES_PER_POINT", per_point)
    plane = black_plane(1.0, 64)
    strip = quad_mesh("strip", (0.5, 0, 0.4), 0.5, 1.5, facing_up=False, albedo=0.0, emission=0.0, bake=False)
    scene = Scene([plane, strip], [AreaLight((0, 0, 1.0), (1, 0, 0), (0, 1, 0), 100.0, "SQUARE", 0.6)])
    atlas = unwrap(plane, UnwrapSettings())
    plan = TracePlan.build(scene, [ObjectMap(atlas, rasterize(plane, atlas)), None], TraceRules(seed=seed))
    return gathered_here(plan, "direct", 16)


def test_several_light_samples_per_point_in_a_penumbra(seed, monkeypatch):
    """Four light samples per point (a quarter of the points) estimate the same penumbra as one per point, no
    noisier. Over its N ≈ 2,200 texels: the mean difference of the two within normal_bound() of its standard
    error; the noise (RMS difference of two seeds) of four per point below 1.2× that of one (measured 0.97×;
    each RMS over N texels is known to about 1/√(2N) = 1.5 %, so 1.2 is far above chance and far below the 2×
    of a bug that repeated a point's first sample)."""
    one = [penumbra_direct(seed + k, 1, monkeypatch) for k in (0, 1)]
    four = [penumbra_direct(seed + k, LIGHT_SAMPLES_PER_POINT, monkeypatch) for k in (0, 1)]
    mean = (one[0] + one[1]) / 2
    penumbra = (mean > 0.1 * mean.max()) & (mean < 0.9 * mean.max())
    assert penumbra.sum() > 1000
    difference = (four[0] - one[0])[penumbra]
    assert abs(difference.mean()) < normal_bound() * difference.std(ddof=1) / math.sqrt(len(difference))
    noise_one, noise_four = (np.sqrt(np.mean((a - b)[penumbra] ** 2)) for a, b in (one, four))
    assert noise_four < 1.2 * noise_one, (noise_four, noise_one)


def wall_side_final_gather(seed: int, rays_per_point: int, monkeypatch) -> np.ndarray:
    """Final-gather texel values (texels,) W/m² of a black floor beside a 1 m white wall under a uniform sky (π·L
    for the escaping rays, ρ·E = 0.5 π W/m² for the wall's), 64 rays per texel cast ``rays_per_point`` from each
    point."""
    monkeypatch.setattr(gather, "FINAL_RAYS_PER_POINT", rays_per_point)
    floor = black_plane(1.0, 48)
    wall = replace(quad_mesh("wall", (0, 0, 0), 1.0, 0.5, False, albedo=1.0, emission=0.0, bake=False),
                   positions=np.array([[-1, -1, 0], [1, -1, 0], [1, -1, 1], [-1, -1, 1]]))
    scene = Scene([floor, wall], world_radiance=np.ones(3))
    atlas = unwrap(floor, UnwrapSettings())
    maps = [ObjectMap(atlas, rasterize(floor, atlas)), per_triangle_map(wall.triangle_areas())]
    plan = TracePlan.build(scene, maps, TraceRules(seed=seed))
    lookups = np.full((plan.texel_count + 1, 3), 0.5 * np.pi)
    return gathered_here(plan, "final", 64, lookups, np.ones(plan.texel_count + 1))[:48 * 48]


def test_eight_gather_rays_per_point_match_four(seed, monkeypatch):
    """Eight gather rays per point (half the points) estimate what four do, no noisier, over the floor texels
    within 0.5 m of the wall (N = 576, where the sky's share varies): the mean difference within normal_bound()
    of its standard error, and the noise (RMS difference of two seeds) below 1.2× four's (each RMS known to about
    1/√(2N) = 3 %; measured 1.00×, and 1.26× for a version that repeats a point's first ray)."""
    four = [wall_side_final_gather(seed + k, 4, monkeypatch) for k in (0, 1)]
    eight = [wall_side_final_gather(seed + k, 8, monkeypatch) for k in (0, 1)]
    near = texel_centres(48, 1.0)[1].ravel() < -0.5
    difference = (eight[0] - four[0])[near]
    assert abs(difference.mean()) < normal_bound() * difference.std(ddof=1) / math.sqrt(len(difference))
    noise_four, noise_eight = (np.sqrt(np.mean((a - b)[near] ** 2)) for a, b in (four, eight))
    assert noise_eight < 1.2 * noise_four, (noise_eight, noise_four)


def test_the_final_gather_leaves_out_the_points_of_masked_texels(seed):
    """Texels less than ``MIN_OPEN_FRACTION`` open are filled from their neighbours, so the final gather casts
    no ray from their points: with every other texel's open fraction just under it, exactly those texels have
    no final-gather weight, and the rays cast are those of the others' points."""
    plane = black_plane(1.0, 16)
    atlas = unwrap(plane, UnwrapSettings())
    plan = TracePlan.build(Scene([plane], world_radiance=np.ones(3)), [ObjectMap(atlas, rasterize(plane, atlas))],
                           TraceRules(seed=seed))
    open_fraction = np.ones(plan.texel_count + 1)
    masked = np.zeros(plan.texel_count + 1, bool)
    masked[:-1:2] = plan.covered[:-1:2]
    open_fraction[masked] = 0.99 * gather.MIN_OPEN_FRACTION
    gatherer = TexelGatherer(plan, "final", 64, np.zeros((plan.texel_count + 1, 3)), open_fraction)
    tally = FluxTally(plan.texel_count, gatherer.channels)
    rays = sum(gatherer.run_chunk(chunk, tally) for chunk in range(gatherer.sampler.chunks))
    probed = tally.flux[:, gather.PROBED]  # (texels + 1,): the last row is the dummy texel
    others = plan.covered & ~masked
    others[-1] = False
    assert masked.any() and np.all(probed[masked] == 0)
    assert np.all(probed[others] > 0)
    points = sum(int((open_fraction[gatherer.sampler.points(c).texel] >= gather.MIN_OPEN_FRACTION).sum())
                 for c in range(gatherer.sampler.chunks))
    assert rays == points * gatherer.sampler.samples_per_point
