"""Chi-square goodness-of-fit tests of every direction and position sampler against its density, as Mitsuba 3's
``chi2`` tests do: the warps of ``sampling.py`` against their ``*_pdf``, and each light source's emitted
directions, positions and choices against the density its docstring promises.

Each test draws N = 10⁶ samples into a histogram whose cells follow the density's symmetry (cells of equal solid
angle in (cosθ, φ) about the sampler's axis, equal-area cells on shapes), integrates the density over every cell
(Gauss–Legendre, with the density's discontinuities on cell edges), pools the cells expecting fewer than 5
samples into one, and computes Pearson's χ². The module runs ``CHI2_TESTS`` such tests; each must reach the
p-value 1 − (1 − 1e-4)^(1/CHI2_TESTS) ≈ 4e-6 (Šidák), so the module fails falsely once in 10⁴ runs. With ~200
cells and 10⁶ samples a density off by a 3 % linear tilt adds ≈ 300 to χ² (non-centrality N·∫(δp)²/p) against a
threshold ≈ 100 above the mean: ``test_chi2_rejects_a_three_percent_tilt`` shows that such a bias fails (and
a cos^1.06 area-light lobe, disk radii ∝ u^0.48 or a spot blend 5 % too wide each gave p < 1e-60).

The random streams: the estimator's variance must fall as 1/N (a convergence-rate test catches random numbers
shared between photons) and batches, drawn from streams (seed, i), must be uncorrelated.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from analytic_scenes import box_mesh, f_cdf, normal_bound
from photon_bake.engine.lights import (AreaSource, EmissiveTriangles, PointSource, SpotSource, SunSource,
                                       WorldSource)
from photon_bake.engine.object_map import ObjectMap
from photon_bake.engine.plan import TracePlan, TraceRules
from photon_bake.engine.rasterize import rasterize
from photon_bake.engine.sampling import (cosine_hemisphere_pdf, orthonormal_basis, random_generator,
                                         spherical_triangle_pdf, spherical_triangle_solid_angle,
                                         square_to_cosine_hemisphere, square_to_spherical_triangle,
                                         square_to_uniform_cone, square_to_uniform_disk, square_to_uniform_sphere,
                                         square_to_uniform_triangle, uniform, uniform_cone_pdf, uniform_disk_pdf,
                                         uniform_sphere_pdf)
from photon_bake.engine.scene import AreaLight, PointLight, Scene, SpotLight, SunLight
from photon_bake.engine.settings import UnwrapSettings
from photon_bake.engine.tally import FluxTally
from photon_bake.engine.transport import PhotonTracer
from photon_bake.engine.unwrap import unwrap

N = 1_000_000
CHI2_TESTS = 27  # the chi2_test calls below, for the multiple-test correction
SIGNIFICANCE = 1.0 - (1.0 - 1e-4) ** (1.0 / CHI2_TESTS)
MIN_EXPECTED = 5.0  # cells expecting fewer samples are pooled (Pearson's χ² needs about 5 per cell)
ROUNDING = 1e-5  # float32 origins a few metres from the world origin: points this far past a shape's edge are on it


def onto_edge(value: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """``value`` with what lies within ``ROUNDING`` outside [lo, hi] moved onto the edge (float32 rounding)."""
    return np.where((value >= lo - ROUNDING) & (value <= hi + ROUNDING), np.clip(value, lo, hi), value)


def chi2_sf(x: float, dof: int) -> float:
    """P(χ²_dof > x): the regularized upper incomplete gamma function Q(dof/2, x/2), by its power series below
    a + 1 and by its continued fraction (modified Lentz) above."""
    a, y = 0.5 * dof, 0.5 * x
    if y <= 0.0:
        return 1.0
    log_front = -y + a * math.log(y) - math.lgamma(a)
    if y < a + 1.0:
        term = total = 1.0 / a
        k = a
        while abs(term) > 1e-16 * abs(total):
            k += 1.0
            term *= y / k
            total += term
        return max(0.0, 1.0 - total * math.exp(log_front))
    tiny = 1e-300
    b = y + 1.0 - a
    c, d = 1.0 / tiny, 1.0 / b
    h = d
    for i in range(1, 10_000):
        an = -i * (i - a)
        b += 2.0
        d = an * d + b
        d = tiny if abs(d) < tiny else d
        c = b + an / c
        c = tiny if abs(c) < tiny else c
        d = 1.0 / d
        h *= d * c
        if abs(d * c - 1.0) < 1e-15:
            break
    return h * math.exp(log_front)


def chi2_pvalue(observed: np.ndarray, expected: np.ndarray) -> float:
    """p-value of Pearson's χ² for histogram ``observed`` against ``expected`` counts (same shape, the same
    total when the density is right). Cells expecting fewer than ``MIN_EXPECTED`` are pooled into one; a sample
    where the density is 0 (pooled expectation 0) gives p = 0."""
    observed, expected = np.ravel(observed).astype(np.float64), np.ravel(expected).astype(np.float64)
    low = expected < MIN_EXPECTED
    obs, exp = list(observed[~low]), list(expected[~low])
    pooled_obs, pooled_exp = observed[low].sum(), expected[low].sum()
    if pooled_exp <= 0.0 and pooled_obs > 0:
        return 0.0
    if pooled_exp >= MIN_EXPECTED:
        obs.append(pooled_obs)
        exp.append(pooled_exp)
    elif pooled_exp > 0.0:  # too little to stand alone: into the smallest remaining cell
        k = int(np.argmin(exp))
        obs[k] += pooled_obs
        exp[k] += pooled_exp
    obs, exp = np.array(obs), np.array(exp)
    return chi2_sf(float(((obs - exp) ** 2 / exp).sum()), len(obs) - 1)


def chi2_test(observed: np.ndarray, expected: np.ndarray) -> None:
    p = chi2_pvalue(observed, expected)
    assert p > SIGNIFICANCE, f"χ² rejects the density: p = {p:.3g} < {SIGNIFICANCE:.3g}"


def cell_integrals(density, edges: np.ndarray, nodes: int = 16) -> np.ndarray:
    """∫ density(x) dx over each interval [edges[i], edges[i + 1]] (Gauss–Legendre, ``nodes`` points each)."""
    x, w = np.polynomial.legendre.leggauss(nodes)
    lo, hi = edges[:-1, None], edges[1:, None]
    points = 0.5 * (hi - lo) * x + 0.5 * (hi + lo)
    return (np.asarray(density(points), np.float64) * w).sum(axis=1) * 0.5 * (hi - lo)[:, 0]


def frame(axis) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A unit axis and two unit vectors perpendicular to it (Gram–Schmidt, independent of the engine's basis)."""
    axis = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    helper = np.eye(3)[np.argmin(np.abs(axis))]
    e1 = helper - (helper @ axis) * axis
    e1 /= np.linalg.norm(e1)
    return axis, e1, np.cross(axis, e1)


def check_directions(directions, axis, pdf_of_cos, cos_min: float = -1.0, z_cells: int = 10, phi_cells: int = 20):
    """χ² of directions (3, n), any length, against a density (sr⁻¹) that depends only on the cosine to ``axis``
    and is 0 below ``cos_min``: cells of equal width in cosθ ∈ [cos_min, 1] and φ about the axis (equal solid
    angle), one more cell for cosθ < cos_min, where the expectation is 1 − the density's integral."""
    d = np.asarray(directions, np.float64)
    d = d / np.linalg.norm(d, axis=0)
    axis, e1, e2 = frame(axis)
    z, phi = axis @ d, np.arctan2(e2 @ d, e1 @ d) % (2 * np.pi)
    z_edges = np.linspace(cos_min, 1.0, z_cells + 1)
    counts, _, _ = np.histogram2d(np.minimum(z, 1.0), phi, [z_edges, np.linspace(0, 2 * np.pi, phi_cells + 1)])
    ring = 2 * np.pi * cell_integrals(pdf_of_cos, z_edges)  # dω = dcosθ dφ
    expected = np.repeat(ring[:, None] / phi_cells, phi_cells, axis=1) * d.shape[1]
    outside = np.count_nonzero(z < cos_min)
    chi2_test(np.append(counts, outside), np.append(expected, d.shape[1] - expected.sum()))


def check_unit_square(x, y, cells: int = 20):
    """χ² of points (x, y) against the uniform density on [0, 1]² (anything outside fails)."""
    edges = np.linspace(0.0, 1.0, cells + 1)
    counts, _, _ = np.histogram2d(onto_edge(x, 0, 1), onto_edge(y, 0, 1), [edges, edges])
    outside = len(x) - counts.sum()
    chi2_test(np.append(counts, outside), np.append(np.full(counts.shape, len(x) / cells**2), 0.0))


def check_unit_disk(x, y, pdf: float = 1.0 / np.pi, r2_cells: int = 10, phi_cells: int = 20):
    """χ² of points (x, y) against the constant density ``pdf`` in the unit disk: cells of equal area in
    (r², φ), area Δ(r²)·Δφ/2 each, plus one cell outside the disk."""
    r2, phi = onto_edge(x * x + y * y, 0, 1), np.arctan2(y, x) % (2 * np.pi)
    counts, _, _ = np.histogram2d(r2, phi, [np.linspace(0, 1, r2_cells + 1), np.linspace(0, 2 * np.pi, phi_cells + 1)])
    cell_area = (1.0 / r2_cells) * (2 * np.pi / phi_cells) / 2
    expected = np.full(counts.shape, len(x) * pdf * cell_area)
    chi2_test(np.append(counts, len(x) - counts.sum()), np.append(expected, len(x) - expected.sum()))


def check_triangle(b1, b2, cells: int = 16):
    """χ² of barycentric (b1, b2) against density 2 on the triangle b1, b2 ≥ 0, b1 + b2 ≤ 1: square cells of
    side h hold 2h² inside, h² on the diagonal (which passes through their corners), 0 beyond."""
    edges = np.linspace(0.0, 1.0, cells + 1)
    counts, _, _ = np.histogram2d(b1, b2, [edges, edges])
    i, j = np.meshgrid(np.arange(cells), np.arange(cells), indexing="ij")
    h2 = 1.0 / cells**2
    mass = np.where(i + j < cells - 1, 2 * h2, np.where(i + j == cells - 1, h2, 0.0))
    chi2_test(np.append(counts, len(b1) - counts.sum()), np.append(mass * len(b1), 0.0))


# ---- the harness itself -------------------------------------------------------------------------------------


def test_chi2_survival_function_matches_tabulated_quantiles():
    # 5 %, 1 % and 0.1 % points of χ² for 1, 10 and 200 degrees of freedom (standard tables)
    for x, dof, p in ((3.841, 1, 0.05), (23.209, 10, 0.01), (29.588, 10, 0.001), (233.994, 200, 0.05),
                      (249.445, 200, 0.01), (267.541, 200, 0.001), (0.0158, 1, 0.9)):
        assert chi2_sf(x, dof) == pytest.approx(p, rel=2e-3), (x, dof)


def test_chi2_rejects_a_three_percent_tilt(rng):
    """Uniform sphere samples tested against (1 + 0.03 cosθ)/(4π), a density 3 % off at the poles: must fail."""
    u = rng.random((2, N))
    d = square_to_uniform_sphere(u[0], u[1])
    with pytest.raises(AssertionError, match="χ² rejects"):
        check_directions(d, (0, 0, 1), lambda z: (1 + 0.03 * z) / (4 * np.pi))


# ---- warps --------------------------------------------------------------------------------------------------

TILTED = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])


def test_uniform_sphere(rng):
    u = rng.random((2, N))
    check_directions(square_to_uniform_sphere(u[0], u[1]), (0, 0, 1), lambda z: np.full_like(z, uniform_sphere_pdf()))


def test_uniform_cone(rng):
    cos_max = np.cos(np.radians(40))
    u = rng.random((2, N)).astype(np.float32)
    d = square_to_uniform_cone(TILTED, cos_max, u[0], u[1])
    check_directions(d, TILTED, lambda z: np.full_like(z, uniform_cone_pdf(cos_max)), cos_min=cos_max)


def test_cosine_hemisphere(rng):
    u = rng.random((2, N))
    d = square_to_cosine_hemisphere(TILTED, u[0], u[1])
    check_directions(d, TILTED, cosine_hemisphere_pdf, cos_min=0.0)


def test_uniform_disk(rng):
    u = rng.random((2, N))
    check_unit_disk(*square_to_uniform_disk(u[0], u[1]), pdf=uniform_disk_pdf())


def test_uniform_triangle(rng):
    u = rng.random((2, N))
    check_triangle(*square_to_uniform_triangle(u[0], u[1]))


def subdivided_spherical_triangle(a, b, c, levels: int) -> list:
    """The 4^levels spherical triangles of repeated midpoint subdivision of (a, b, c), corners (3,) unit."""
    cells = [(a, b, c)]
    for _ in range(levels):
        finer = []
        for p, q, r in cells:
            pq, qr, rp = ((x + y) / np.linalg.norm(x + y) for x, y in ((p, q), (q, r), (r, p)))
            finer += [(p, pq, rp), (pq, q, qr), (rp, qr, r), (pq, qr, rp)]
        cells = finer
    return cells


@pytest.mark.parametrize("corners", [((0.3, 0.1, 1.0), (-0.2, 0.5, 1.0), (0.4, 0.7, 0.8)),  # about 9 sr %
                                     ((1.0, 0.0, 0.05), (-0.5, 0.9, 0.1), (-0.4, -0.8, 0.3))],  # nearly 1 sr
                         ids=["small", "wide"])
def test_spherical_triangle(rng, corners):
    """Directions uniform in solid angle: cells of a 3-level midpoint subdivision (64 spherical triangles)
    expect N · Ω_cell / Ω (each Ω from the Van Oosterom–Strackee formula, tested against the sum of cells)."""
    a, b, c = (np.array(x, np.float64) / np.linalg.norm(x) for x in corners)
    u = rng.random((2, N))
    d = square_to_spherical_triangle(*(np.repeat(x[:, None], N, axis=1) for x in (a, b, c)), u[0], u[1])
    cells = subdivided_spherical_triangle(a, b, c, 3)
    solid = np.array([spherical_triangle_solid_angle(*(x[:, None] for x in cell))[0] for cell in cells])
    total = spherical_triangle_solid_angle(a[:, None], b[:, None], c[:, None])[0]
    assert solid.sum() == pytest.approx(total, rel=1e-9)
    counts = []
    for p, q, r in cells:  # inside: on the same side of all three great circles
        sides = [np.cross(x, y) @ d for x, y in ((p, q), (q, r), (r, p))]
        counts.append(np.count_nonzero((sides[0] >= 0) & (sides[1] >= 0) & (sides[2] >= 0) |
                                       (sides[0] <= 0) & (sides[1] <= 0) & (sides[2] <= 0)))
    counts = np.array(counts)
    chi2_test(np.append(counts, N - counts.sum()), np.append(N * solid / total, 0.0))
    np.testing.assert_allclose(spherical_triangle_pdf(total), 1 / total)


# ---- light sources ------------------------------------------------------------------------------------------


def test_point_source_emits_uniformly_from_a_uniform_sphere(rng):
    """Directions uniform; origins uniform on the light's sphere, each on the hemisphere facing its photon's
    direction with density 2μ in μ = cos(position normal, direction) (a Lambertian sphere's emission)."""
    centre, radius = np.array([0.5, -1.0, 2.0]), 0.2
    photons = PointSource(PointLight(centre, 10.0, radius_m=radius)).sample_emission(N, rng)
    check_directions(photons.direction, (0, 0, 1), lambda z: np.full_like(z, 1 / (4 * np.pi)))
    normal = (photons.origin.astype(np.float64) - centre[:, None]) / radius
    assert np.allclose(np.linalg.norm(normal, axis=0), 1.0, atol=1e-5)
    check_directions(normal, TILTED, lambda z: np.full_like(z, 1 / (4 * np.pi)))
    d = photons.direction / np.linalg.norm(photons.direction, axis=0)
    mu = (normal * d).sum(axis=0)
    edges = np.linspace(0.0, 1.0, 51)
    counts, _ = np.histogram(np.clip(mu, 0, 1), edges)
    chi2_test(np.append(counts, np.count_nonzero(mu < -1e-5)), np.append(N * cell_integrals(lambda m: 2 * m, edges), 0))


def spot_mask(cos, cos_half, blend):
    """Blender's spot falloff: smoothstep((cosθ − cos_half) / ((1 − cos_half)·blend)) inside the cone."""
    if blend == 0:
        return np.where(cos > cos_half, 1.0, 0.0)
    t = np.clip((cos - cos_half) / ((1 - cos_half) * blend), 0, 1)
    return np.where(cos > cos_half, t * t * (3 - 2 * t), 0.0)


@pytest.mark.parametrize("blend", [0.4, 0.0])
def test_spot_directions_follow_its_smoothstep_mask(rng, blend):
    """Spot photon directions have density ∝ the mask in the cone; every photon carries the spot's flux."""
    cone = np.radians(70)
    cos_half = np.cos(cone / 2)
    light = SpotLight((0, 0, 1), -TILTED, 100.0, cone_angle_rad=cone, blend=blend)
    source = SpotSource(light)
    photons = source.sample_emission(N, rng)
    norm = 2 * np.pi * cell_integrals(lambda z: spot_mask(z, cos_half, blend), np.linspace(cos_half, 1, 65)).sum()
    check_directions(photons.direction, -TILTED, lambda z: spot_mask(z, cos_half, blend) / norm, cos_min=cos_half)
    np.testing.assert_array_equal(photons.power, np.repeat(source.flux_w.astype(np.float32)[:, None], N, 1))


@pytest.mark.parametrize("shape", ["SQUARE", "RECTANGLE", "DISK", "ELLIPSE"])
def test_area_source_is_uniform_over_its_shape_and_lambertian(rng, shape):
    axis_x = np.array([1.0, 1.0, 0.0]) / np.sqrt(2)
    axis_y = np.array([-1.0, 1.0, 1.0]) / np.sqrt(3)
    axis_y -= (axis_y @ axis_x) * axis_x
    light = AreaLight((1, 2, 3), axis_x, axis_y, 40.0, shape, 0.8, 0.3)
    photons = AreaSource(light).sample_emission(N, rng)
    check_directions(photons.direction, light.normal, cosine_hemisphere_pdf, cos_min=0.0)
    offset = photons.origin.astype(np.float64) - light.position[:, None]
    assert np.abs(light.normal @ offset).max() < 1e-5, "origins off the light's plane"
    x, y = light.axis_x @ offset / light.size_x_m, light.axis_y @ offset / light.size_y_m
    if shape in ("DISK", "ELLIPSE"):
        check_unit_disk(2 * x, 2 * y)
    else:
        check_unit_square(x + 0.5, y + 0.5)


def check_covering_rectangle(photons, centre, half_extent):
    """Origins uniform on the rectangle perpendicular to each photon's direction d that covers the box's shadow:
    in the basis (e1, e2) = ``orthonormal_basis(d)`` of the engine, the offsets from the centre along e1, e2 are
    uniform in ±w1, ±w2 with w = Σ|e|·half_extent; each photon's power is proportional to the area 4·w1·w2."""
    d = photons.direction.astype(np.float64)
    d /= np.linalg.norm(d, axis=0)
    e1, e2 = orthonormal_basis(d)
    w1, w2 = ((np.abs(e) * half_extent[:, None]).sum(axis=0) for e in (e1, e2))
    offset = photons.origin.astype(np.float64) - centre[:, None]
    check_unit_square(0.5 + 0.5 * (e1 * offset).sum(axis=0) / w1, 0.5 + 0.5 * (e2 * offset).sum(axis=0) / w2)
    assert np.all((d * offset).sum(axis=0) < -np.linalg.norm(half_extent)), "an origin is not upstream of the box"
    return photons.power.astype(np.float64) / (4 * w1 * w2)


CENTRE, HALF_EXTENT = np.array([0.5, 0.0, -1.0]), np.array([1.0, 0.5, 0.25])


def test_sun_source_fills_its_disc_and_covers_the_scene(rng):
    axis = -TILTED
    light = SunLight(axis, 3.0, (1.0, 0.5, 0.25), angle_rad=np.radians(10))
    photons = SunSource(light, CENTRE, HALF_EXTENT).sample_emission(N, rng)
    cos_half = np.cos(np.radians(5))
    check_directions(photons.direction, axis, lambda z: np.full_like(z, uniform_cone_pdf(cos_half)), cos_min=cos_half)
    irradiance = check_covering_rectangle(photons, CENTRE, HALF_EXTENT)
    np.testing.assert_allclose(irradiance, np.repeat([[3.0], [1.5], [0.75]], N, 1), rtol=1e-5)


def test_world_source_comes_from_every_direction_through_a_covering_rectangle(rng):
    radiance = np.array([0.5, 1.0, 2.0])
    photons = WorldSource(radiance, CENTRE, HALF_EXTENT).sample_emission(N, rng)
    check_directions(photons.direction, TILTED, lambda z: np.full_like(z, 1 / (4 * np.pi)))
    per_area = check_covering_rectangle(photons, CENTRE, HALF_EXTENT)  # L·4π per m² of rectangle
    np.testing.assert_allclose(per_area, np.repeat(4 * np.pi * radiance[:, None], N, 1), rtol=1e-5)


def test_emissive_triangles_by_area_times_radiance_uniform_and_lambertian(rng):
    """Triangle k lies in the plane z = k, legs a_k along x and b_k along y, facing +z: the photon's triangle is
    its origin's height, its barycentric coordinates x/a_k, y/b_k."""
    count = 12
    legs = 0.2 + rng.random((count, 2))
    radiance = 0.1 + rng.random((count, 3))
    corners = np.zeros((count, 3, 3))
    corners[:, :, 2] = np.arange(count)[:, None]
    corners[:, 1, 0], corners[:, 2, 1] = legs[:, 0], legs[:, 1]
    photons = EmissiveTriangles(corners, radiance, 0.0).sample_emission(N, rng)
    tri = np.rint(photons.origin[2]).astype(int)
    weight = 0.5 * legs.prod(axis=1) * radiance.mean(axis=1)
    chi2_test(np.bincount(tri, minlength=count), N * weight / weight.sum())
    check_triangle(photons.origin[0] / legs[tri, 0], photons.origin[1] / legs[tri, 1])
    check_directions(photons.direction, (0, 0, 1), cosine_hemisphere_pdf, cos_min=0.0)
    power = np.pi * weight.sum() * radiance / radiance.mean(axis=1, keepdims=True)  # π·ΣA·L̄ · L/L̄ per photon
    np.testing.assert_allclose(photons.power, power[tri].T, rtol=1e-5)


# ---- random streams and the estimator's convergence rate ----------------------------------------------------


def test_f_distribution_matches_tabulated_quantiles():
    for f, dof1, dof2, p in ((2.348, 10, 20, 0.95), (3.368, 10, 20, 0.99), (1.0, 30, 30, 0.5), (4.03, 1, 50, 0.95)):
        assert f_cdf(f, dof1, dof2) == pytest.approx(p, abs=2e-3), (f, dof1, dof2)


def box_tracer(seed):
    """A tracer over a closed grey box lit from inside (every photon bounces until roulette ends it), and its
    texel count."""
    box = box_mesh("box", 1.0, albedo=0.5, emission=0.0)
    atlas = unwrap(box, UnwrapSettings(8, 256))
    plan = TracePlan.build(Scene([box], [PointLight((0.2, 0.1, -0.3), 10.0)]), [ObjectMap(atlas, rasterize(box, atlas))],
                           TraceRules(seed=seed))
    return PhotonTracer(plan), plan.texel_count


def batch_flux(tracer, texels, first_batch, batches, photons):
    """(batches, texels) red flux per photon deposited by batches ``first_batch`` … of ``photons`` each."""
    out = np.empty((batches, texels))
    for k in range(batches):
        tally = FluxTally(texels)
        tracer.trace_batch(first_batch + k, photons, tally)
        out[k] = tally.flux[:-1, 0] / photons
    return out


def test_variance_of_the_estimate_falls_as_one_over_the_photon_count(seed):
    """The flux per photon onto a fixed quarter of the box's map (mostly direct light, so it depends on the
    emission's random numbers as much as on the bounces') from B₁ = 200 batches of n₁ = 512 photons and B₂ = 50
    batches of n₂ = 8192: the variance of a batch's mean must scale as 1/n, so n₁·s₁² / (n₂·s₂²) follows Fisher's
    F(B₁ − 1, B₂ − 1) (each batch mean sums hundreds of photons: normal) and must lie within its two-sided 1e-6
    quantiles, [0.37, 3.6]. Random numbers shared between photons of a batch make the variance fall more slowly:
    emission numbers repeating every 1024 photons gave 0.24 (p = 9e-13), and a 1/√n rate would give 4."""
    tracer, texels = box_tracer(seed)
    region = slice(0, texels // 4)
    small = batch_flux(tracer, texels, 0, 200, 512)[:, region].sum(axis=1)
    large = batch_flux(tracer, texels, 200, 50, 8192)[:, region].sum(axis=1)
    ratio = 512 * small.var(ddof=1) / (8192 * large.var(ddof=1))
    p = f_cdf(ratio, len(small) - 1, len(large) - 1)
    assert 0.5e-6 < p < 1 - 0.5e-6, (ratio, p)  # two-sided, 1e-6 false alarms
    assert f_cdf(4.0, len(small) - 1, len(large) - 1) > 1 - 0.5e-6, "test set-up: a 1/√n rate would pass"


def test_batches_are_uncorrelated(seed):
    """Texel maps of batches i and j (streams (seed, i) and (seed, j)) are independent: with two more batches
    k, l, a = f_i − f_k and b = f_j − f_l have mean 0 and, when independent, z = Σ a·b / √Σ(a·b)² is standard
    normal over the texels (self-normalised, whatever each texel's variance); a correlation ρ between batches i
    and j shifts z by about ρ·√texels/2 ≈ 20·ρ here. 4 pairs, each within normal_bound(4) (1e-6 in all)."""
    tracer, texels = box_tracer(seed)
    flux = batch_flux(tracer, texels, 0, 6, 16384)
    for i, j, k, l in ((0, 1, 2, 3), (1, 2, 4, 5), (0, 5, 2, 3), (3, 4, 0, 1)):
        ab = (flux[i] - flux[k]) * (flux[j] - flux[l])
        z = ab.sum() / np.sqrt((ab**2).sum())
        assert abs(z) < normal_bound(4), (i, j, z)


def test_random_streams_are_uncorrelated(seed):
    """Uniforms of streams (seed, i) and (seed, j), and of (seed, i) and (seed + 1, i − 1) (what adding seed and
    stream would confuse): Pearson's r·√n is standard normal for independent streams; 3 pairs within
    normal_bound(3)."""
    n = 1_000_000
    for a, b in (((seed, 0), (seed, 1)), ((seed, 1), (seed, 2)), ((seed, 1), (seed + 1, 0))):
        x, y = (uniform(random_generator(*key), n).astype(np.float64) for key in (a, b))
        r = np.corrcoef(x, y)[0, 1]
        assert abs(r) * np.sqrt(n) < normal_bound(3), (a, b, r)
