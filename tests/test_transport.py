"""Physics of the photon tracer against closed-form answers: the inverse-square law, a sharp sun shadow, energy
balance in a closed sphere and box, survival rules that leave the mean unchanged, flux conserved into the tally,
and the PAPER estimator's normalisation and decay rule.

Every Monte Carlo tolerance here is derived from the photon or texel count, and sized so that each test fails
falsely with probability about 1e-6 (``analytic_scenes.FALSE_ALARM``):
* per-texel checks use Poisson statistics: a texel expected to receive λ photons of equal power has a relative
  standard deviation of 1/√λ, so z = (E − E_exact)·√λ / E_exact must look standard normal over the texels (see
  ``assert_poisson``);
* totals use the standard error of the mean measured from independent batches (each batch is an independent
  sample of the same estimator), with Student's t bound for that many batches.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from analytic_scenes import (black_plane, box_mesh, icosphere, normal_bound, planar_uv, point_light_texel_means,
                             poisson_z_bound, quad_mesh, t_bound, texel_centres, tilted_plane)
from photon_bake.engine.bake import bake
from photon_bake.engine.lights import scene_bounds
from photon_bake.engine.object_map import ObjectMap
from photon_bake.engine.plan import TracePlan, TraceRules, batch_sizes
from photon_bake.engine.rasterize import rasterize
from photon_bake.engine.scene import PointLight, Scene, SpotLight, SunLight
from photon_bake.engine.settings import BakeSettings, UnwrapSettings
from photon_bake.engine.tally import FluxTally
from photon_bake.engine.transport import PhotonTracer
from photon_bake.engine.unwrap import unwrap


def batch_totals(scene, rules, photons, maps):
    """Per-batch deposited flux per photon (B, 3) W for objects with a map: independent samples of the total."""
    plan = TracePlan.build(scene, maps, rules)
    tracer = PhotonTracer(plan)
    totals = []
    for batch, size in enumerate(batch_sizes(photons, rules.batch_photons)):
        tally = FluxTally(plan.texel_count)
        tracer.trace_batch(batch, size, tally)
        totals.append(tally.flux[:-1].sum(axis=0) / size)
    return np.array(totals)


def assert_mean_within(samples, expected):
    """The mean of independent ``samples`` (B, 3) equals ``expected`` per channel within Student's t bound for
    B − 1 degrees of freedom times the standard error estimated from them (1e-6 false alarms for the three
    channels together)."""
    mean = samples.mean(axis=0)
    stderr = samples.std(axis=0, ddof=1) / np.sqrt(len(samples))
    bound = t_bound(len(samples) - 1, tests=3)
    assert np.all(np.abs(mean - expected) <= bound * stderr + 1e-12), (mean, expected, stderr, bound)
    return mean, stderr


def assert_poisson(measured, exact, expected_counts):
    """Texel values agree with ``exact`` as Poisson photon counts ``expected_counts`` predict: z =
    (E − E_exact)·√λ/E_exact has mean 0 (σ = 1/√n over n texels), mean z² 1 (σ = √(2 + mean 1/λ)/√n, a Poisson
    count's fourth moment being 3λ² + λ) and every |z| within ``poisson_z_bound``; the three checks together fail
    falsely with probability 1e-6 (each gets a third)."""
    z = (measured - exact) * np.sqrt(expected_counts) / exact
    n, bound = z.size, normal_bound(3)
    assert abs(z.mean()) < bound / np.sqrt(n), z.mean()
    spread = np.sqrt((2 + np.mean(1 / expected_counts)) / n)
    assert abs(np.mean(z**2) - 1) < bound * spread, (np.mean(z**2), bound * spread)
    assert np.all(np.abs(z) < poisson_z_bound(3 * n, expected_counts)), np.abs(z).max()


def test_point_light_over_plane_matches_inverse_square_law(seed):
    half, res, height, power = 4.0, 64, 1.0, 1000.0
    plane = quad_mesh("plane", (0, 0, 0), half, half, albedo=0.0, emission=0.0, resolution=res)
    plane = replace(plane, lightmap_uv=planar_uv(plane, half))
    photons = 2_000_000
    scene = Scene([plane], [PointLight((0, 0, height), power)])
    result = bake(scene, BakeSettings(denoiser="NONE", photons=photons, seed=seed, workers=1, gather="NONE"))
    e_over_pi = result.lightmaps[0].pixels[..., 0].astype(np.float64)
    exact = point_light_texel_means(power, height, half, res)
    texel = 2 * half / res
    x, y = texel_centres(res, half)
    counts = photons * exact * texel**2 / power
    inside = np.hypot(x, y) < 3.0
    assert_poisson(np.pi * e_over_pi[inside], exact[inside], counts[inside])


def test_sun_casts_a_sharp_shadow_behind_a_blocker(seed):
    half, res, irradiance = 2.0, 128, 3.0
    floor = quad_mesh("floor", (0, 0, 0), half, half, albedo=0.0, emission=0.0, resolution=res)
    floor = replace(floor, lightmap_uv=planar_uv(floor, half))
    blocker = quad_mesh("blocker", (0, 0, 1.0), 0.515625, 0.515625, albedo=0.0, emission=0.0, bake=False)
    photons = 3_000_000
    scene = Scene([floor, blocker], [SunLight((0, 0, -1), irradiance)])
    result = bake(scene, BakeSettings(denoiser="NONE", photons=photons, seed=seed, workers=1, gather="NONE"))
    e = np.pi * result.lightmaps[0].pixels[..., 0].astype(np.float64)
    x, y = texel_centres(res, half)
    texel = 2 * half / res
    # lit fraction of each texel: the shadow is the square |x|, |y| < 0.515625, whose edges halve texels
    edge = 0.515625
    overlap_x = np.clip(np.minimum(x + texel / 2, edge) - np.maximum(x - texel / 2, -edge), 0, None) / texel
    overlap_y = np.clip(np.minimum(y + texel / 2, edge) - np.maximum(y - texel / 2, -edge), 0, None) / texel
    lit = 1.0 - overlap_x * overlap_y
    assert np.all(e[lit == 0.0] == 0.0), "light leaked into the umbra"
    # sun photons cross a rectangle covering the scene's bounding box seen from the sun (here its xy extent,
    # slightly enlarged): each carries E·A_rect / N watts, so a texel's photon count is N·lit·A_texel / A_rect
    (_, half_extent) = scene_bounds(scene.objects)
    rect = 4 * half_extent[0] * half_extent[1]
    counts = photons * lit * texel**2 / rect
    some = lit > 0
    assert_poisson(e[some], irradiance * lit[some], counts[some])
    half_lit = np.isclose(lit, 0.5)
    assert half_lit.sum() == 4 * 32, "test set-up: the shadow edge should halve one ring of texels"
    # the edge on its own: its 128 texels receive ~90 photons each, so their mean z bound (normal_bound/√128)
    # is a 5 % error in the lit fraction: an edge displaced by 1/40 texel (0.8 mm) fails; a penumbra wider
    # than half a texel already lit the umbra above
    assert_poisson(e[half_lit], irradiance * lit[half_lit], counts[half_lit])


def test_point_light_in_closed_sphere_gives_flux_over_one_minus_albedo(seed):
    radius, albedo, power = 1.0, 0.5, 100.0
    sphere = icosphere("sphere", radius, 3, albedo=albedo, emission=0.0)
    scene = Scene([sphere], [PointLight((0, 0, 0), power)])
    photons = 1_000_000
    result = bake(scene, BakeSettings(photons=photons, seed=seed, workers=1, texels_per_unit=12, gather="NONE"))
    lm = result.lightmaps[0]
    e = np.pi * lm.pixels[..., 0].astype(np.float64)[lm.covered]
    area = lm.texel_area_m2[lm.covered]
    # closed surface: every emitted and every surviving photon hits it, so Σ E·A = Φ / (1 − ρ);
    # the number of hits per photon is geometric with variance ρ/(1 − ρ)², so σ_rel = √ρ / √N (5σ: 6e-7)
    total = (e * area).sum()
    assert abs(total / (power / (1 - albedo)) - 1) < 5 * np.sqrt(albedo) / np.sqrt(photons)
    # each texel: E ≈ Φ/(4πr²)/(1 − ρ) up to the polyhedron's geometry: a point of a face whose plane is h from
    # the centre, at distance d ∈ [h, r], receives Φ·h/(4π d³) directly, between h/r and r²/h² of Φ/(4πr²);
    # the bounced light is as uniform or more, so the slack is that range over the faces, from the mesh
    c = sphere.corners
    normal = np.cross(c[:, 1] - c[:, 0], c[:, 2] - c[:, 0])
    h_min = np.min(np.abs((normal * c[:, 0]).sum(axis=1)) / np.linalg.norm(normal, axis=1))
    low, high = h_min / radius, (radius / h_min) ** 2
    expected = power / (4 * np.pi * radius**2) / (1 - albedo)
    # grey walls, survival ρ, reweighting ρ/ρ: every deposit carries Φ/N, so a texel's count is Poisson with
    # λ = N·E·A/Φ; texels expecting fewer than 25 photons (slivers at chart edges) are left out, the normal
    # bound needs more; each of the rest within poisson_z_bound over their number (1e-6 in all)
    counts = photons * expected * area / power
    full = counts >= 25
    assert full.mean() > 0.9, "test set-up: most texels are whole"
    z = poisson_z_bound(full.sum(), counts[full] * low) / np.sqrt(counts[full] * low)
    ratio = e[full] / expected
    assert np.all((ratio > low * (1 - z)) & (ratio < high * (1 + z))), (ratio.min(), ratio.max(), low, high)


@pytest.mark.parametrize("survival", ["MAX", "MEAN"])
def test_closed_box_energy_balance(seed, survival):
    albedo = np.array([0.7, 0.5, 0.3])
    box = box_mesh("box", 1.0, albedo=albedo, emission=0.0)
    power, colour = 50.0, np.array([1.0, 0.8, 0.6])
    scene = Scene([box], [PointLight((0.2, 0.1, -0.3), power, colour)])
    atlas = unwrap(box, UnwrapSettings(8, 256))
    maps = [ObjectMap(atlas, rasterize(box, atlas))]
    rules = TraceRules(survival=survival, seed=seed, batch_photons=16384)
    totals = batch_totals(scene, rules, 40 * 16384, maps)
    # every photon ends on a wall, each wall reflects ρ of what reaches it: Σ flux = Φ / (1 − ρ) per channel
    assert_mean_within(totals, power * colour / (1 - albedo))


def test_roulette_rule_does_not_change_physical_means(seed):
    albedo = np.array([0.9, 0.2, 0.5])
    box = box_mesh("box", 1.0, albedo=albedo, emission=0.0)
    scene = Scene([box], [PointLight((0, 0, 0.5), 10.0)])
    atlas = unwrap(box, UnwrapSettings(4, 64))
    maps = [ObjectMap(atlas, rasterize(box, atlas))]
    means = []
    for survival in ("MAX", "MEAN"):
        totals = batch_totals(scene, TraceRules(survival=survival, seed=seed, batch_photons=16384), 30 * 16384, maps)
        means.append((totals.mean(axis=0), totals.std(axis=0, ddof=1) / np.sqrt(len(totals))))
    (m1, s1), (m2, s2) = means
    # two means over 30 batches each: (m1 − m2)/√(s1² + s2²) is about Student's t with 58 degrees of freedom
    assert np.all(np.abs(m1 - m2) < t_bound(58, tests=3) * np.hypot(s1, s2)), (m1, m2)
    # and the paper's rule without reweighting would not: it loses energy at every bounce
    paper = batch_totals(scene, TraceRules(method="PAPER", seed=seed, batch_photons=16384), 4 * 16384, maps)
    assert paper.mean(axis=0)[0] < 0.5 * m1[0] / 10.0


def test_flux_is_conserved_from_deposit_to_tally(seed):
    """Black surfaces inside a closed box: every photon deposits its power (exactly Φ, a float32-exact 10 W)
    once, on a front face, so the tally must hold exactly photons · Φ; nothing may be lost at chart edges."""
    box = box_mesh("box", 1.0, albedo=0.0, emission=0.0)
    inside = quad_mesh("unbaked", (0, 0, -0.5), 0.3, 0.3, albedo=0.0, emission=0.0, bake=False)
    power, photons = 10.0, 100_000
    scene = Scene([box, inside], [PointLight((0, 0, 0.2), power)])
    atlas = unwrap(box, UnwrapSettings(16, 256))
    plan = TracePlan.build(scene, [ObjectMap(atlas, rasterize(box, atlas)), None], TraceRules(seed=seed))
    tally = FluxTally(plan.texel_count)
    PhotonTracer(plan).trace_batch(0, photons, tally)
    np.testing.assert_allclose(tally.flux.sum(axis=0), photons * power, rtol=1e-9)
    assert tally.flux[-1].sum() > 0  # the unbaked quad received flux too, in the dummy texel
    assert np.all(tally.flux[:-1][~plan.covered[:-1]] == 0), "flux landed in texels without surface"


def test_photons_deposit_about_the_shading_normal(seed):
    """A sun straight down on a plane whose shading normals lean 40°: every photon arrives along the face's
    normal, so with the same seed (the weighting draws no random numbers) the NONE map is exactly cos 40° times
    the flat plane's, up to float32. The paper's rules know only face normals: its map stays the flat one's."""
    tilt, sun = math.radians(40.0), [SunLight((0, 0, -1), 3.0)]
    maps = {}
    for method in ("PHYSICAL", "PAPER"):
        settings = BakeSettings(photons=100_000, seed=seed, workers=1, method=method, gather="NONE")
        maps[method] = [bake(Scene([plane], sun), settings).lightmaps[0].pixels
                        for plane in (black_plane(1.0, 16), tilted_plane(1.0, 16, tilt))]
    flat, tilted = maps["PHYSICAL"]
    assert flat.min() > 0
    np.testing.assert_allclose(tilted, flat * math.cos(tilt), rtol=1e-6)
    np.testing.assert_array_equal(*maps["PAPER"])


def test_photons_from_a_sky_deposit_the_shading_normals_irradiance(seed):
    """A uniform sky of radiance L over a grey plane whose shading normals lean 40°: the photon histogram
    (NONE) reads πL(1 + cos 40°)/2, as the gathering passes do (``test_gather``), where face normals would read
    πL. Its 256 texels are independent photon-count estimates of the same value: their mean is held to
    ``normal_bound`` standard errors measured from the texels themselves."""
    tilt, radiance = math.radians(40.0), 0.7
    result = bake(Scene([tilted_plane(1.0, 16, tilt, albedo=0.5)], world_radiance=np.full(3, radiance)),
                  BakeSettings(denoiser="NONE", photons=400_000, seed=seed, workers=1, gather="NONE"))
    e = np.pi * result.lightmaps[0].pixels[..., 0].astype(np.float64).ravel()
    expected = np.pi * radiance * (1 + math.cos(tilt)) / 2
    stderr = e.std(ddof=1) / math.sqrt(len(e))
    assert abs(e.mean() - expected) < normal_bound() * stderr, (e.mean(), expected, stderr)
    assert abs(np.pi * radiance - expected) > 20 * stderr


def test_paper_mode_brightest_texel_is_one_per_channel(seed):
    box = box_mesh("box", 1.0, albedo=(0.8, 0.4, 0.2), emission=0.0)
    floor = quad_mesh("floor", (0, 0, -0.9), 0.5, 0.5, albedo=(0.2, 0.9, 0.4), emission=0.0)
    scene = Scene([box, floor], [PointLight((0, 0, 0.5), 10.0, (1.0, 0.9, 0.7))])
    result = bake(scene, BakeSettings(photons=200_000, seed=seed, workers=1, method="PAPER", texels_per_unit=8))
    peak = np.max([lm.pixels[lm.covered].max(axis=0) for lm in result.lightmaps], axis=0)
    np.testing.assert_array_equal(peak, np.ones(3, np.float32))


def paper_two_plane_deposits(rho_floor, rho_ceiling, hits=40):
    """Expected paper-mode deposit per photon on floor and ceiling for a collimated beam hitting the floor at
    normal incidence between two infinite parallel planes.

    Hit k+1 deposits c_k·ρ_{k+1}, with c_k = ρ_1…ρ_k·cosθ_1…cosθ_{k−1} (θ_i: the cosine-distributed incidence
    angles after the first hit) and the photon reaches it with probability c_1·…·c_k. So cosθ_i appears
    k − i + 1 times, and with E[cos^m θ] = 2/(m + 2) for a cosine-distributed direction,
    E[deposit_{k+1}] = Π_{j≤k}(ρ_1…ρ_j)·(ρ_1…ρ_k)·ρ_{k+1}·Π_{i=1}^{k−1} 2/(k − i + 3)."""
    rho = [rho_floor if k % 2 == 0 else rho_ceiling for k in range(hits + 1)]  # rho[0]: first hit (floor)
    floor = ceiling = 0.0
    for k in range(hits):  # deposit at hit k+1, after k survivals
        prefix = np.cumprod(rho[:k])  # ρ_1…ρ_j for j = 1..k
        value = np.prod(prefix) * (prefix[-1] if k else 1.0) * rho[k]
        value *= np.prod([2.0 / (k - i + 3) for i in range(1, k)])
        if k % 2 == 0:
            floor += value
        else:
            ceiling += value
    return floor, ceiling


def test_paper_mode_follows_the_papers_decay_rule_between_two_planes(seed):
    rho_floor, rho_ceiling, gap = 0.8, 0.6, 0.1
    floor = quad_mesh("floor", (0, 0, 0), 20.0, 20.0, albedo=rho_floor, emission=0.0, resolution=64)
    ceiling = quad_mesh("ceiling", (0, 0, gap), 20.0, 20.0, facing_up=False, albedo=rho_ceiling, emission=0.0,
                        resolution=64)
    floor, ceiling = (replace(mesh, lightmap_uv=planar_uv(mesh, 20.0)) for mesh in (floor, ceiling))
    beam = SpotLight((0, 0, gap * 0.99), (0, 0, -1), 1.0, cone_angle_rad=np.radians(0.5), blend=0.0)
    maps = [ObjectMap(atlas, rasterize(mesh, atlas))
            for mesh in (floor, ceiling) for atlas in [unwrap(mesh, UnwrapSettings(1, 64))]]
    plan = TracePlan.build(Scene([floor, ceiling], [beam]), maps, TraceRules(method="PAPER", seed=seed))
    tracer, texels = PhotonTracer(plan), 64 * 64
    batches, size = 50, 8192
    deposits = np.empty((batches, 2))  # red deposit per photon on the floor and on the ceiling, per batch
    for batch in range(batches):
        tally = FluxTally(plan.texel_count)
        tracer.trace_batch(batch, size, tally)
        deposits[batch] = tally.flux[:texels, 0].sum() / size, tally.flux[texels:2 * texels, 0].sum() / size
    # each plane's mean deposit per photon against the closed form, within Student's t bound for 50 batches
    # times their standard error (1e-6 for both together); the planes are 40 m wide and 0.1 m apart, so a
    # photon escapes past an edge with probability < cos²(atan 200) = 2.5e-5 per bounce (far below σ ≈ 0.3 %)
    mean = deposits.mean(axis=0)
    stderr = deposits.std(axis=0, ddof=1) / np.sqrt(batches)
    expected = np.array(paper_two_plane_deposits(rho_floor, rho_ceiling))
    assert np.all(np.abs(mean - expected) < t_bound(batches - 1, tests=2) * stderr), (mean, expected, stderr)
