"""Light sources: each light's photons carry its flux on average, start where they should (upstream of the scene,
on the emitter's front), and bake to the irradiance closed forms give (disk on its axis, uniform world); the
alias table, the orthonormal basis and the PAPER colours. The densities of directions and positions are the
chi-square tests of test_sampling.py.

Tolerances follow from the photon count, each with its false-alarm rate beside it (about 1e-6 per test): the
mean of N photon powers has standard error std/√N (measured from the same sample), shares are binomial, and
texel irradiances follow Poisson statistics (relative σ = 1/√(photons in the texel)).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from analytic_scenes import SEED, normal_bound, planar_uv, poisson_z_bound, quad_mesh, texel_centres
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
    """The mean of N = 400 k photon powers (3, N) is ``expected`` within normal_bound(3) (≈ 5.3) standard errors
    per channel (1e-6 false alarms in all), plus the float32 rounding of a power (2⁻²³ relative: a constant
    power has no spread)."""
    mean = samples.mean(axis=1)
    stderr = samples.std(axis=1) / np.sqrt(samples.shape[1])
    bound = normal_bound(3) * stderr + 2.0**-23 * np.abs(expected)
    assert np.all(np.abs(mean - expected) <= bound), (mean, expected, stderr)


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
    """Tilted sun with a 10° disc over a unit cube: every photon starts upstream of the cube and the photons
    cover the cube's shadow (the share crossing its central cross-section is the ratio of areas), and the
    directions fill the disc (none outside; the inner half-angle holds its share of the solid angle; the full
    density is the chi-square test in test_sampling.py)."""
    cube_half = 0.5
    box = MeshObject("box", np.array([[x, y, z] for x in (-cube_half, cube_half) for y in (-cube_half, cube_half)
                                      for z in (-cube_half, cube_half)]), [[0, 1, 2], [7, 6, 5]], albedo=0.0,
                     emission=0.0)  # two opposite corners' triangles span the cube's bounds
    axis = np.array([0.3, -0.2, -0.9]) / np.linalg.norm([0.3, -0.2, -0.9])
    photons, sources = emitted(Scene([box], [SunLight(axis, 2.0, angle_rad=np.radians(10))]), rng)
    d = photons.direction.astype(np.float64)
    cos = axis @ d
    assert cos.min() >= np.cos(np.radians(5)) - 1e-6 and cos.max() > 0.99999
    inner = (1 - np.cos(np.radians(2.5))) / (1 - np.cos(np.radians(5)))  # uniform in solid angle: ≈ 1/4
    assert abs(np.mean(cos > np.cos(np.radians(2.5))) - inner) < 5 * np.sqrt(inner * (1 - inner) / N)  # 5σ: 6e-7
    # photons start upstream of the box and cover its shadow: the share hitting the cube's bounding sphere's
    # central cross-section must be the ratio of areas (πr² / A_rect on average)
    o = photons.origin.astype(np.float64)
    t = -(o * d).sum(axis=0)  # closest approach to the box centre (the origin)
    assert np.all(t > np.linalg.norm(sources.half_extent))
    miss = np.linalg.norm(o + t * d, axis=0)
    area = photons.power[0].astype(np.float64) / 2.0
    inside = miss < cube_half
    expected = np.mean(np.pi * cube_half**2 / area)
    # binomial share (5σ: 6e-7 false alarms; a 1 % shortfall of the rectangle is ~10σ)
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


def polygon_irradiance(vertices: np.ndarray, points: np.ndarray, radiance: float) -> np.ndarray:
    """Irradiance W/m² at ``points`` (P, 3) on an upward-facing surface from a uniformly emitting polygon
    ``vertices`` (V, 3) facing it: Lambert's formula E = L/2·|Σ_edges Θ_i (n · Γ_i)|, Θ_i the angle the edge
    subtends, Γ_i the unit normal of the plane through the edge and the point."""
    a = vertices[None, :, :] - points[:, None, :]
    b = np.roll(a, -1, axis=1)
    cross = np.cross(a, b)
    theta = np.arctan2(np.linalg.norm(cross, axis=2), (a * b).sum(axis=2))
    return 0.5 * radiance * np.abs((theta * cross[..., 2] / np.linalg.norm(cross, axis=2)).sum(axis=1))


def test_polygon_irradiance_matches_the_disk_on_its_axis():
    radius, height, radiance = 0.5, 1.0, 10.0
    angles = np.linspace(0, 2 * np.pi, 4096, endpoint=False)
    rim = np.stack([radius * np.cos(angles), radius * np.sin(angles), np.full(4096, height)], axis=1)
    exact = np.pi * radiance * radius**2 / (radius**2 + height**2)  # πL·R²/(R² + h²)
    assert polygon_irradiance(rim, np.zeros((1, 3)), radiance)[0] == pytest.approx(exact, rel=1e-6)


@pytest.mark.parametrize("kind", ["area disk", "emissive mesh"])
def test_disk_emitter_irradiance_near_its_axis(seed, kind):
    """A disk (area light, or a fine emissive polygon) 1 m above a black plane: the texels within 20 cm of the
    axis together must hold the irradiance Lambert's formula gives, averaged over their squares (2 × 2 points
    each: E varies by 1e-5 within a texel), for the 256-gon itself or, for the disk, a 1024-gon of the same
    area (whose irradiance differs from the disk's by ~1e-6)."""
    radius, height, radiance, half, res = 0.5, 1.0, 10.0, 2.0, 200
    plane = quad_mesh("plane", (0, 0, 0), half, half, albedo=0.0, emission=0.0, resolution=res)
    plane = replace(plane, lightmap_uv=planar_uv(plane, half))
    if kind == "area disk":
        power = radiance * np.pi * (np.pi * radius**2)  # Φ = L·π·A
        scene = Scene([plane], [AreaLight((0, 0, height), (1, 0, 0), (0, 1, 0), power, "DISK", 2 * radius)])
        sides = 1024
        angles = np.linspace(0, 2 * np.pi, sides, endpoint=False)
        rim_radius = radius * np.sqrt(2 * np.pi / (sides * np.sin(2 * np.pi / sides)))  # the polygon's area is πR²
        rim = np.stack([rim_radius * np.cos(angles), rim_radius * np.sin(angles), np.full(sides, height)], axis=1)
    else:
        lamp = disk_mesh("lamp", radius, height, 256, albedo=0.0, emission=radiance, bake=False)
        scene = Scene([plane, lamp])
        power = radiance * np.pi * lamp.triangle_areas().sum()
        rim = lamp.positions[1:]
    photons = 4_000_000
    lm = bake(scene, BakeSettings(photons=photons, seed=seed, workers=1, gather="NONE")).lightmaps[0]
    x, y = texel_centres(res, half)
    near = np.hypot(x, y) < 0.2
    texel, sub = 2 * half / res, (np.arange(2) + 0.5) / 2 - 0.5
    dx, dy = (d.ravel() * texel for d in np.meshgrid(sub, sub))
    points = np.stack([(x[near][:, None] + dx).ravel(), (y[near][:, None] + dy).ravel(), np.zeros(near.sum() * 4)], 1)
    area = lm.texel_area_m2[near]
    exact = (polygon_irradiance(rim, points, radiance).reshape(-1, 4).mean(axis=1) * area).sum() / area.sum()
    measured = (np.pi * lm.pixels[..., 0][near].astype(np.float64) * area).sum() / area.sum()
    # every photon carries Φ/N: the texels' photon count is Poisson with λ = N·E·A/Φ ≈ 1.2e5, relative σ 1/√λ
    # (0.29 %): 1e-6 false alarms at normal_bound() σ = 1.4 %, so a 2 % bias fails
    counts = photons * exact * area.sum() / power
    assert abs(measured / exact - 1) < normal_bound() / np.sqrt(counts), (measured, exact, counts)


def test_uniform_world_gives_pi_radiance_on_an_open_plane(seed, rng):
    """Every texel of an open plane sees the whole upper hemisphere: E = πL, stored E/π = L. A world photon
    from direction ω carries L·4π·A(ω) (A: its covering rectangle's area) and hits a texel of area a with
    probability a·|cosω|/A(ω), so a texel's relative variance is 16·E_ω[A·|cosω|; downwards]/(N·a), measured
    here from the emitter's own photons. z = (E − πL)/σ over the 256 texels: mean within normal_bound(3)/16,
    mean z² within normal_bound(3)·√(2.1/256) of 1, each |z| within normal_bound(3·256) (1e-6 in all)."""
    half, res = 1.0, 16
    plane = quad_mesh("plane", (0, 0, 0), half, half, albedo=0.0, emission=0.0, resolution=res)
    plane = replace(plane, lightmap_uv=planar_uv(plane, half))
    radiance = np.array([0.5, 1.0, 2.0])
    photons = 2_000_000
    scene = Scene([plane], world_radiance=radiance)
    lm = bake(scene, BakeSettings(denoiser="NONE", photons=photons, seed=seed, workers=1, gather="NONE")).lightmaps[0]
    sample = SceneLights.from_scene(scene).light_set(1e-6).sources[0].sample_emission(1_000_000, rng)
    rectangle = sample.power[0].astype(np.float64) / (4 * np.pi * radiance[0])
    cos_down = np.maximum(-sample.direction[2] / np.linalg.norm(sample.direction, axis=0), 0.0)
    relative_variance = 16 * np.mean(rectangle * cos_down) / (photons * lm.texel_area_m2)
    value = lm.pixels.astype(np.float64) / radiance
    np.testing.assert_allclose(value, np.repeat(value[..., :1], 3, axis=2), rtol=1e-5)  # one photon set, 3 colours
    z = (value[..., 0] - 1) / np.sqrt(relative_variance)
    bound = normal_bound(3)
    # mean z² of n normal z has σ √(2/n); each texel sums ~2400 photons, whose excess kurtosis adds < 0.01
    assert abs(z.mean()) < bound / np.sqrt(z.size), z.mean()
    assert abs(np.mean(z**2) - 1) < bound * np.sqrt(2.1 / z.size), np.mean(z**2)
    assert np.abs(z).max() < normal_bound(3 * z.size), np.abs(z).max()


def test_emissive_emitter_picks_triangles_by_area_times_radiance(rng):
    corners = np.array([[[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 0, 1], [2, 0, 1], [0, 2, 1]]], float)
    radiance = np.array([[1.0, 1.0, 1.0], [0.5, 0.5, 0.5]])
    emitter = EmissiveTriangles(corners, radiance, 0.0)
    photons = emitter.sample_emission(N, rng)
    share_top = np.mean(photons.origin[2] > 0.5)
    expected = (2.0 * 0.5) / (0.5 * 1.0 + 2.0 * 0.5)  # A·L: 0.5·1 and 2·0.5
    assert abs(share_top - expected) < 5 * np.sqrt(expected * (1 - expected) / N)  # binomial, 5σ: 6e-7


def test_two_sided_emission_leaves_both_faces(rng):
    lamp = disk_mesh("lamp", 0.3, 1.0, 16, albedo=0.0, emission=(1.0, 1.0, 1.0), emission_two_sided=True)
    photons, _ = emitted(Scene([floor, lamp]), rng)
    assert_mean(photons.power.astype(np.float64), 2 * np.pi * lamp.triangle_areas().sum() * np.ones(3))
    up = np.mean(photons.direction[2] > 0)
    assert abs(up - 0.5) < 5 * np.sqrt(0.25 / N)  # binomial, 5σ: 6e-7


@pytest.mark.parametrize("weights", [np.array([1.0, 2.0, 3.0, 0.0, 10.0]),
                                     np.random.default_rng(SEED).random(1000) ** 4,
                                     np.full(7, 0.25)],  # equal weights take the table's shortcut
                         ids=["five", "thousand", "equal"])
def test_alias_table_draws_in_proportion_to_the_weights(rng, weights):
    """Index frequencies over N draws are binomial: each within poisson_z_bound(count) standard deviations
    sqrt(N p (1 − p)) of N p (1e-6 false alarms over all indices); a zero weight is never drawn."""
    draws = 1_000_000
    counts = np.bincount(AliasTable(weights).sample(rng, draws), minlength=len(weights))
    p = weights / weights.sum()
    bound = poisson_z_bound(len(weights), np.maximum(draws * p, 1e-12))
    assert np.all(np.abs(counts - draws * p) <= bound * np.sqrt(draws * p * (1 - p)) + 1e-9)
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
    still picked in proportion to its flux (binomial, 5σ: 6e-7 false alarms)."""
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


def test_incident_samples_take_every_distant_source_at_every_point(rng):
    # A sun and the world: one sample of each at every point, so the sun's part carries no pick noise: at an
    # upward point it is E·cos θ exactly, sample by sample.
    sun = SunLight((0.6, 0.0, -0.8), 3.0, (1.0, 0.8, 0.5))
    scene = Scene([floor], [sun], world_radiance=(0.2, 0.3, 0.4))
    lights = SceneLights.from_scene(scene).light_set(1e-6)
    n = 10_000
    points = np.zeros((3, n))
    normals = np.tile(np.array([[0.0], [0.0], [1.0]]), n)
    samples = lights.sample_incident(points, normals, rng.random((2, n), dtype=np.float32))
    assert len(samples) == 2
    on_surface = [(s.value * np.maximum((s.direction * normals).sum(axis=0), 0.0)) for s in samples]
    np.testing.assert_allclose(on_surface[0], (3.0 * 0.8 * np.array([1.0, 0.8, 0.5]))[:, None] * np.ones(n),
                               rtol=1e-5)
    np.testing.assert_allclose(on_surface[1], (np.pi * np.array([0.2, 0.3, 0.4]))[:, None] * np.ones(n), rtol=1e-4)


def test_one_picked_local_source_per_point_is_unbiased(rng):
    # Two point lights of different power and a disk light above a point: the picked sample, divided by its pick
    # probability, averages to the sum of their irradiances (closed forms: I·cos θ/r² for the points, and the
    # disk's on-axis form L·π·R²/(R² + h²) at 1 m). Bound: normal_bound(3) ≈ 5.3 standard errors per channel.
    lamps = [PointLight((0.5, 0.0, 1.0), 100.0, (1.0, 1.0, 1.0)), PointLight((-1.0, 1.0, 2.0), 400.0, (1.0, 0.5, 0.2)),
             AreaLight((0, 0, 1), (1, 0, 0), (0, 1, 0), 50.0, "DISK", 0.4, 0.4)]
    lights = SceneLights.from_scene(Scene([floor], lamps)).light_set(1e-6)
    n = N
    points = np.zeros((3, n))
    normals = np.tile(np.array([[0.0], [0.0], [1.0]]), n)
    (sample,) = lights.sample_incident(points, normals, rng.random((2, n), dtype=np.float32))
    e = sample.value * np.maximum((sample.direction * normals).sum(axis=0), 0.0)
    expected = np.zeros(3)
    for lamp in lamps[:2]:
        offset = np.asarray(lamp.position, float)
        r2 = offset @ offset
        expected += lamp.power_w * np.asarray(lamp.color) / (4 * np.pi) * (offset[2] / np.sqrt(r2)) / r2
    radius, height = 0.2, 1.0  # the disk: 0.4 m across, at 1 m
    expected += 50.0 / (np.pi * np.pi * radius**2) * np.pi * radius**2 / (radius**2 + height**2)
    assert_mean(e, expected)


@pytest.mark.parametrize("emitter", ["emissive quad", "rectangle light"])
@pytest.mark.parametrize("where", ["close under it", "off to the side", "far away", "behind it"])
def test_quad_emitter_incident_light_is_lamberts_irradiance(rng, where, emitter):
    # A quad facing down (an emissive mesh of two triangles, or a rectangle area light) and upward surface
    # points: the mean of value · cos θ is the irradiance Lambert's polygon formula gives (0 behind the quad's
    # front). Close by, each sample is a direction uniform in a triangle's solid angle; far away (Ω < 1e-5 sr) a
    # point uniform on its area. Bound: normal_bound(3) ≈ 5.3 standard errors per channel, from the samples.
    half, height, radiance = 0.5, 1.0, 4.0
    lamp = quad_mesh("lamp", (0, 0, height), half, half, facing_up=False, albedo=0.0, emission=radiance,
                     bake=False)
    point = {"close under it": (0.0, 0.0, height - 0.3), "off to the side": (1.5, 0.3, 0.2),
             "far away": (0.0, 0.0, height - 400.0), "behind it": (0.1, 0.0, height + 0.3)}[where]
    if emitter == "emissive quad":
        scene = Scene([floor, lamp])
    else:  # Φ = L·π·A, emitting towards its local −Z: axes x, y give +Z up, so it faces down
        scene = Scene([floor], [AreaLight((0, 0, height), (1, 0, 0), (0, 1, 0), radiance * np.pi * (2 * half)**2,
                                          "RECTANGLE", 2 * half, 2 * half)])
    lights = SceneLights.from_scene(scene).light_set(1e-6)
    n = N
    points = np.tile(np.array(point, np.float64)[:, None], n)
    normals = np.tile(np.array([[0.0], [0.0], [1.0]]), n)
    (sample,) = lights.sample_incident(points, normals, rng.random((2, n), dtype=np.float32))
    e = sample.value * np.maximum((sample.direction * normals).sum(axis=0), 0.0)
    exact = 0.0 if where == "behind it" else polygon_irradiance(lamp.positions, np.array([point]), radiance)[0]
    assert_mean(e.astype(np.float64), np.full(3, exact))
    if where == "close under it":  # solid-angle sampling: only the receiver's cosine varies (area sampling's
        assert e[0].std() < 0.5 * exact  # spread here is about its mean: 9.4 W/m² for 9.7)
