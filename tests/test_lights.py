"""Emitters: each light type's photons carry its flux, and leave it with the right spatial and angular spread.

Tolerances follow from the photon count: the mean of N photon powers has standard error std/√N (measured from
the same sample), and texel irradiances follow Poisson statistics (relative σ = 1/√(photons in the texel)).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from analytic_scenes import SEED, planar_uv, quad_mesh
from photon_bake.engine.bake import bake
from photon_bake.engine.estimators import PaperEstimator
from photon_bake.engine.lights import EmissiveTriangles, SceneLights, SpotSource
from photon_bake.engine.sampling import AliasTable, orthonormal_basis, square_to_uniform_sphere
from photon_bake.engine.scene import AreaLight, MeshObject, PointLight, Scene, SpotLight, SunLight
from photon_bake.engine.settings import BakeSettings

N = 400_000


def disk_mesh(name, radius, z, segments, **kwargs):
    """A downward-facing regular polygon (triangle fan) of circumradius ``radius`` at height z."""
    angles = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    rim = np.stack([radius * np.cos(angles), radius * np.sin(angles), np.full(segments, z)], axis=1)
    positions = np.vstack([[0, 0, z], rim])
    i = np.arange(segments)
    triangles = np.stack([np.zeros(segments, int), (i + 1) % segments + 1, i + 1], axis=1)  # clockwise: faces −z
    return MeshObject(name, positions, triangles, **kwargs)


def emitted(scene, rng, n=N):
    sources = SceneLights.from_scene(scene)
    return sources.light_set(1e-6).sample_emission(n, rng), sources


def assert_mean(samples, expected):
    mean = samples.mean(axis=1)
    stderr = samples.std(axis=1) / np.sqrt(samples.shape[1])
    assert np.all(np.abs(mean - expected) <= 5 * stderr + 1e-6 * np.abs(expected)), (mean, expected, stderr)


floor = quad_mesh("floor", (0, 0, 0), 1.0, 1.0, albedo=0.5, emission=0.0)


@pytest.mark.parametrize("light, flux", [
    (PointLight((0, 0, 1), 100.0, (1.0, 0.5, 0.25), radius_m=0.1), 100.0 * np.array([1.0, 0.5, 0.25])),
    (AreaLight((0, 0, 1), (1, 0, 0), (0, 1, 0), 40.0, "ELLIPSE", 0.5, 0.2), np.full(3, 40.0)),
    (SunLight((0, 0, -1), 3.0, (1.0, 1.0, 0.5)), None),
])
def test_photon_powers_average_to_the_lights_flux(rng, light, flux):
    photons, sources = emitted(Scene([floor], [light]), rng)
    if flux is None:  # straight down, the sun's photons cross the bounding box's xy rectangle
        flux = 3.0 * np.array([1.0, 1.0, 0.5]) * 4 * sources.half_extent[0] * sources.half_extent[1]
    assert_mean(photons.power.astype(np.float64), flux)


def test_soft_sun_photons_cover_the_scene_from_every_direction_of_its_disc(rng):
    """Tilted sun with a 10° disc over a unit cube: every photon's line must cross the rectangle that covers
    the cube seen along that photon's direction, and the directions must fill the disc."""
    cube_half = 0.5
    box = MeshObject("box", np.array([[x, y, z] for x in (-cube_half, cube_half) for y in (-cube_half, cube_half)
                                      for z in (-cube_half, cube_half)]), [[0, 1, 2]], albedo=0.0, emission=0.0)
    axis = np.array([0.3, -0.2, -0.9]) / np.linalg.norm([0.3, -0.2, -0.9])
    photons, sources = emitted(Scene([box], [SunLight(axis, 2.0, angle_rad=np.radians(10))]), rng)
    d = photons.direction.astype(np.float64)
    cos = axis @ d
    assert cos.min() >= np.cos(np.radians(5)) - 1e-6 and cos.max() > 0.99999
    # photons start upstream of the box and cover its shadow: the share hitting the cube's bounding sphere's
    # central cross-section must be the ratio of areas (πr² / A_rect on average)
    o = photons.origin.astype(np.float64)
    t = -(o * d).sum(axis=0)  # closest approach to the box centre (the origin)
    assert np.all(t > np.linalg.norm(sources.half_extent))
    miss = np.linalg.norm(o + t * d, axis=0)
    area = photons.power[0].astype(np.float64) / 2.0
    inside = miss < cube_half
    expected = np.mean(np.pi * cube_half**2 / area)
    assert abs(inside.mean() - expected) < 5 * np.sqrt(expected * (1 - expected) / inside.size)


def test_spot_flux_is_the_point_intensity_integrated_over_its_blended_cone(rng):
    light = SpotLight((0, 0, 1), (0, 0, -1), 100.0, cone_angle_rad=np.radians(70), blend=0.4)
    emitter = SpotSource(light)
    # closed form used by the emitter vs. a direct numerical integral of the mask over the sphere
    cos = np.linspace(-1, 1, 2_000_001)
    mask = emitter.mask(cos).astype(np.float64)
    numeric = 100.0 / (4 * np.pi) * 2 * np.pi * np.sum((mask[1:] + mask[:-1]) / 2 * np.diff(cos))  # trapezoids
    assert emitter.flux_w[0] == pytest.approx(numeric, rel=1e-5)
    photons, _ = emitted(Scene([floor], [light]), rng)
    assert_mean(photons.power.astype(np.float64), emitter.flux_w)
    # no photon outside the cone, none with power where the mask is 0
    d = photons.direction / np.linalg.norm(photons.direction, axis=0)
    assert np.all(d[2] <= -np.cos(np.radians(35)) + 1e-6)


def test_emissive_triangles_emit_pi_area_radiance_from_their_front(rng):
    lamp = disk_mesh("lamp", 0.3, 1.0, 16, albedo=0.0, emission=(2.0, 1.0, 0.5))
    photons, _ = emitted(Scene([floor, lamp]), rng)
    flux = np.pi * lamp.triangle_areas().sum() * np.array([2.0, 1.0, 0.5])
    assert_mean(photons.power.astype(np.float64), flux)
    assert np.all(photons.direction[2] < 0), "an emitter facing down sent photons up"
    assert np.all(np.abs(photons.origin[2] - 1.0) < 1e-4)


def on_axis_disk_irradiance(radiance, radius, height):
    """E on the axis of a Lambertian disk of ``radius`` at ``height``: πL·R²/(R² + h²) W/m²."""
    return np.pi * radiance * radius**2 / (radius**2 + height**2)


def centre_texels(result, res, half, within):
    lm = result.lightmaps[0]
    c = (np.arange(res) + 0.5) / res * 2 * half - half
    x, y = np.meshgrid(c, c)
    near = np.hypot(x, y) < within
    return np.pi * lm.pixels[..., 0][near].astype(np.float64), lm.texel_area_m2[near]


@pytest.mark.parametrize("kind", ["area disk", "emissive mesh"])
def test_disk_emitter_irradiance_on_its_axis(seed, kind):
    """A disk (area light, or a fine emissive polygon) 1 m above a black plane; texels within 2 cm of the axis
    must show πL·R²/(R² + h²) (which varies by < 0.1 % over that distance)."""
    radius, height, radiance, half, res = 0.5, 1.0, 10.0, 2.0, 200
    plane = quad_mesh("plane", (0, 0, 0), half, half, albedo=0.0, emission=0.0, resolution=res)
    plane = replace(plane, lightmap_uv=planar_uv(plane, half))
    if kind == "area disk":
        power = radiance * np.pi * (np.pi * radius**2)  # Φ = L·π·A
        scene = Scene([plane], [AreaLight((0, 0, height), (1, 0, 0), (0, 1, 0), power, "DISK", 2 * radius)])
        expected_radius = radius
    else:
        lamp = disk_mesh("lamp", radius, height, 256, albedo=0.0, emission=radiance, bake=False)
        scene = Scene([plane, lamp])
        expected_radius = np.sqrt(lamp.triangle_areas().sum() / np.pi)  # same-area disk (the 256-gon is 0.01 % smaller)
        power = radiance * np.pi * lamp.triangle_areas().sum()
    photons = 4_000_000
    result = bake(scene, BakeSettings(photons=photons, seed=seed, workers=1, gather="NONE"))
    e, area = centre_texels(result, res, half, 0.02)
    expected = on_axis_disk_irradiance(radiance, expected_radius, height)
    counts = photons * expected * area.sum() / power  # photons landing in these texels together
    assert abs(e.mean() / expected - 1) < 5 / np.sqrt(counts) + 1e-3, (e.mean(), expected, counts)


def test_uniform_world_gives_pi_radiance_on_an_open_plane(seed):
    half, res = 1.0, 16
    plane = quad_mesh("plane", (0, 0, 0), half, half, albedo=0.0, emission=0.0, resolution=res)
    plane = replace(plane, lightmap_uv=planar_uv(plane, half))
    radiance = np.array([0.5, 1.0, 2.0])
    photons = 2_000_000
    result = bake(Scene([plane], world_radiance=radiance), BakeSettings(photons=photons, seed=seed, workers=1, gather="NONE"))
    lm = result.lightmaps[0]
    # every texel sees the full upper hemisphere: E = πL, stored E/π = L; a photon carries about Φ/N of the
    # world's flux Φ (the emitter's estimate), so a texel collects N·πL·A_texel/Φ photons
    world = SceneLights.from_scene(Scene([plane], world_radiance=radiance)).light_set(1e-6).sources[0]
    counts = photons * (np.pi * radiance[0] * lm.texel_area_m2) / world.flux_w[0]
    for c in range(3):
        z = (lm.pixels[..., c] / radiance[c] - 1) * np.sqrt(counts)
        assert abs(z.mean()) < 5 / np.sqrt(z.size) and np.abs(z).max() < 6, (c, z.mean(), np.abs(z).max())


def test_emissive_emitter_picks_triangles_by_area_times_radiance(rng):
    corners = np.array([[[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 0, 1], [2, 0, 1], [0, 2, 1]]], float)
    radiance = np.array([[1.0, 1.0, 1.0], [0.5, 0.5, 0.5]])
    emitter = EmissiveTriangles(corners, radiance, 0.0)
    photons = emitter.sample_emission(N, rng)
    share_top = np.mean(photons.origin[2] > 0.5)
    expected = (2.0 * 0.5) / (0.5 * 1.0 + 2.0 * 0.5)  # A·L: 0.5·1 and 2·0.5
    assert abs(share_top - expected) < 5 * np.sqrt(expected * (1 - expected) / N)


def test_two_sided_emission_leaves_both_faces(rng):
    lamp = disk_mesh("lamp", 0.3, 1.0, 16, albedo=0.0, emission=(1.0, 1.0, 1.0), emission_two_sided=True)
    photons, _ = emitted(Scene([floor, lamp]), rng)
    assert_mean(photons.power.astype(np.float64), 2 * np.pi * lamp.triangle_areas().sum() * np.ones(3))
    up = np.mean(photons.direction[2] > 0)
    assert abs(up - 0.5) < 5 * np.sqrt(0.25 / N)


@pytest.mark.parametrize("weights", [np.array([1.0, 2.0, 3.0, 0.0, 10.0]),
                                     np.random.default_rng(SEED).random(1000) ** 4,
                                     np.full(7, 0.25)],  # equal weights take the table's shortcut
                         ids=["five", "thousand", "equal"])
def test_alias_table_draws_in_proportion_to_the_weights(rng, weights):
    """Index frequencies over N draws are binomial: each within 5 standard deviations sqrt(N p (1 − p)) of N p;
    a zero weight is never drawn."""
    draws = 1_000_000
    counts = np.bincount(AliasTable(weights).sample(rng, draws), minlength=len(weights))
    p = weights / weights.sum()
    assert np.all(np.abs(counts - draws * p) <= 5 * np.sqrt(draws * p * (1 - p)) + 1e-9)
    assert counts[weights == 0].sum() == 0


def test_orthonormal_basis_is_unit_orthogonal_and_right_handed(rng):
    u = rng.random((2, 10000))
    axes = np.concatenate([np.eye(3), -np.eye(3)]).T
    directions = np.concatenate([square_to_uniform_sphere(u[0], u[1]), axes, [[0.0], [1e-9], [-1.0]]], axis=1)
    directions /= np.linalg.norm(directions, axis=0)
    e1, e2 = orthonormal_basis(directions)
    for a, b in ((e1, e1), (e2, e2)):
        np.testing.assert_allclose((a * b).sum(axis=0), 1.0, atol=1e-12)
    for a, b in ((e1, e2), (e1, directions), (e2, directions)):
        np.testing.assert_allclose((a * b).sum(axis=0), 0.0, atol=1e-12)
    np.testing.assert_allclose(np.cross(e1, e2, axis=0), directions, atol=1e-12)
    single = orthonormal_basis(directions[:, 7])
    np.testing.assert_allclose(np.stack(single), np.stack([e1[:, 7], e2[:, 7]]))


def test_paper_photons_carry_their_lights_colour_without_reweighting(rng):
    """With two lights, physical photons are reweighted by 1/(probability of their light), so their mean is the
    total flux; the paper's photons carry exactly their light's colour (brightest channel 1), and each light is
    still picked in proportion to its flux (binomial, 5 σ)."""
    red = PointLight((0, 0, 1), 30.0, (1.0, 0.2, 0.0))
    blue = PointLight((0, 0, 2), 10.0, (0.0, 0.5, 1.0))
    scene = Scene([floor], [red, blue])
    physical, _ = emitted(scene, rng)
    assert_mean(physical.power.astype(np.float64), 30.0 * red.color + 10.0 * blue.color)
    paper = PaperEstimator().carried(physical.power)
    is_red = np.all(np.abs(paper - red.color[:, None]) < 1e-6, axis=0)  # float32 rounding of the division
    assert np.all(is_red | np.all(np.abs(paper - blue.color[:, None]) < 1e-6, axis=0))
    p_red = 30.0 * red.color.mean() / (30.0 * red.color.mean() + 10.0 * blue.color.mean())
    assert abs(is_red.sum() - N * p_red) < 5 * np.sqrt(N * p_red * (1 - p_red))
