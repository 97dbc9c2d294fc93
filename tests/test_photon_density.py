"""The photon density windows the final gather reads (``photon_density``): the window sums against a direct sum,
each half's window against the other half's deposits, what the estimate keeps of a uniform field, and that it
is unbiased on random ones (seeded)."""

from __future__ import annotations

import numpy as np
import pytest

from analytic_scenes import t_bound
from photon_bake.engine.photon_density import (DEPOSITS_PER_WINDOW, MAX_RADIUS, SummedArea, chart_labels,
                                            smoothed_irradiance, triangle_irradiance)


def direct_window_sum(values: np.ndarray, y: int, x: int, r: int) -> np.ndarray:
    return values[max(0, y - r):y + r + 1, max(0, x - r):x + r + 1].sum(axis=(0, 1))


@pytest.mark.parametrize("r", [0, 1, 3, 8])
def test_window_sums_match_a_direct_sum(rng, r):
    values = rng.random((13, 21, 2))
    y, x = np.meshgrid(np.arange(13), np.arange(21), indexing="ij")
    sums = SummedArea(values).window(y.ravel(), x.ravel(), r)
    expected = np.array([direct_window_sum(values, a, b, r) for a, b in zip(y.ravel(), x.ravel())])
    np.testing.assert_allclose(sums, expected, rtol=1e-12)


def test_a_window_of_zeros_sums_to_zero_beside_bright_texels(rng):
    # A summed-area table's differences round to ~1e-16 of the map's total: unclamped, windows of zeros beside
    # texels of 1e3 W come out slightly negative, and a final gather that reads them writes negative texels.
    values = np.zeros((64, 64, 1))
    values[:, :20, 0] = rng.random((64, 20)) * 1e3
    y, x = np.meshgrid(np.arange(64), np.arange(64), indexing="ij")
    sums = SummedArea(values).window(y.ravel(), x.ravel(), 2)[:, 0].reshape(64, 64)
    assert (sums >= 0).all()
    assert sums[:, 30:].max() <= 1e-12 * values.sum()  # only rounding where the window holds zeros


def window_estimate(flux, count, area, photons, y, x):
    """The estimate at (y, x) as the module defines it, by direct sums: each half over the smallest window that
    holds DEPOSITS_PER_WINDOW of the other half's deposits (else the widest), weighted by its photons."""
    total = 0.0
    for half in (0, 1):
        for r in range(MAX_RADIUS + 1):
            if direct_window_sum(count[1 - half], y, x, r) >= DEPOSITS_PER_WINDOW or r == MAX_RADIUS:
                break
        estimate = direct_window_sum(flux[half], y, x, r) / (photons[half] * direct_window_sum(area, y, x, r))
        total = total + photons[half] / sum(photons) * estimate
    return total


def test_each_half_takes_the_window_the_other_half_chooses(rng):
    h, w, photons = 20, 30, (1000, 700)
    rates = rng.choice([0.1, 1.5, 20.0], size=(h, w))  # sparse, medium, dense
    count = rng.poisson(np.stack([rates, rates])).astype(np.float64)
    flux = count[..., None] * rng.random((2, h, w, 3))
    area = rng.uniform(0.2, 1.0, (h, w)) * 1e-4
    area[3, 4] = 0.0  # a texel without open surface
    out = smoothed_irradiance(flux, count, area, photons)
    for y in range(h):
        for x in range(w):
            expected = 0.0 if area[y, x] == 0 else window_estimate(flux, count, area, photons, y, x)
            np.testing.assert_allclose(out[y, x], expected, rtol=1e-10)


@pytest.mark.parametrize("rate", [0.3, 16.0])
def test_the_estimate_is_unbiased_on_a_uniform_field_of_deposits(rate):
    """Deposits of unit flux scattered as a Poisson field of ``rate`` per texel (half in each half) over open
    texels of unit area: the estimate's mean over the inner texels is ``rate`` (per photon of each half) whatever
    the windows do. The band: ``t_bound`` standard errors of the mean over 40 independent fields (fixed seed).
    A window chosen from the deposits it sums reads high: the smallest holding 16 of all deposits 5 % at 0.3
    deposits per texel and 9 % at 16, each half's own 8 deposits 10 % and 12 %."""
    fields, side, inner = 40, 96, slice(8, -8)
    rng = np.random.default_rng(20261217)
    means = []
    for _ in range(fields):
        count = rng.poisson(rate / 2, (2, side, side)).astype(np.float64)
        flux = np.repeat(count[..., None], 3, axis=-1)
        out = smoothed_irradiance(flux, count, np.ones((side, side)), (1, 1))
        means.append(out[inner, inner, 0].mean() / (rate / 2))
    means = np.array(means)
    stderr = means.std(ddof=1) / np.sqrt(fields)
    assert abs(means.mean() - 1.0) < t_bound(fields - 1) * stderr, (means.mean(), stderr)


def test_a_half_without_photons_leaves_the_other_over_its_widest_window():
    # one batch of photons makes one half only (photons = 1 has two batches of 1 and 0): the other half's
    # empty counts choose the widest window, and the estimate is the full half's over it
    h, w = 20, 20
    count = np.zeros((2, h, w))
    count[0, 10, 10] = 3.0
    flux = count[..., None] * np.ones(3)
    out = smoothed_irradiance(flux, count, np.ones((h, w)), (5, 0))
    window = (2 * MAX_RADIUS + 1) ** 2
    np.testing.assert_allclose(out[10, 10], 3.0 / (5 * window), rtol=1e-12)


def test_a_sliver_texel_that_caught_one_photon_is_no_firefly():
    # Densely hit texels (20 deposits each, 10 per half: their own window suffices) around one with 1e-3 of
    # their open area that caught one photon of the same power: alone it would read 50 times their irradiance; its
    # own window holds 8 deposits of each half and reads theirs.
    h, w, photons = 9, 9, (100, 100)
    area = np.full((h, w), 1e-4)
    count = np.full((2, h, w), 10.0)
    area[4, 4], count[:, 4, 4] = 1e-7, (1.0, 0.0)
    flux = np.repeat(count[..., None], 3, axis=-1) * 0.5
    out = smoothed_irradiance(flux, count, area, photons)
    neighbour = 20 * 0.5 / (sum(photons) * 1e-4)
    np.testing.assert_allclose(out[3, 3], neighbour, rtol=1e-12)
    assert out[4, 4, 0] < 1.02 * neighbour


def test_a_uniform_field_stays_uniform_and_closed_texels_stay_zero():
    h, w, photons, irradiance = 16, 24, (1000, 600), 2.5  # W/m²
    open_area = np.full((h, w), 0.01)
    open_area[:, 10] = 0.0  # a closed column (no open surface)
    open_area[3, 3] = 0.004  # a partly open texel gets flux in proportion
    flux = np.stack([(irradiance * n * open_area)[..., None] * np.ones(3) for n in photons])
    count = np.full((2, h, w), 0.2)  # sparse: wide windows
    out = smoothed_irradiance(flux, count, open_area, photons)
    np.testing.assert_allclose(out[open_area > 0], irradiance, rtol=1e-12)
    assert (out[:, 10] == 0).all()


def flood_fill_labels(covered: np.ndarray) -> np.ndarray:
    """8-connected components by a breadth-first flood fill, numbered in row-major order of their first texel."""
    h, w = covered.shape
    labels = np.full((h, w), -1)
    count = 0
    for y0, x0 in zip(*np.nonzero(covered)):
        if labels[y0, x0] >= 0:
            continue
        labels[y0, x0], queue = count, [(y0, x0)]
        while queue:
            y, x = queue.pop()
            for dy in (-1, 0, 1):
                for dx in (-1, 0, 1):
                    v, u = y + dy, x + dx
                    if 0 <= v < h and 0 <= u < w and covered[v, u] and labels[v, u] < 0:
                        labels[v, u] = count
                        queue.append((v, u))
        count += 1
    return labels


@pytest.mark.parametrize("density", [0.3, 0.55, 0.8])
def test_chart_labels_are_the_8_connected_components(rng, density):
    covered = rng.random((60, 80)) < density
    labels, expected = chart_labels(covered), flood_fill_labels(covered)
    assert (labels[~covered] == -1).all()
    # the same partition: a one-to-one map between the two numberings
    pairs = np.unique(np.stack([labels[covered], expected[covered]]), axis=1)
    assert pairs.shape[1] == expected.max() + 1 == labels.max() + 1
    assert len(np.unique(pairs[0])) == len(np.unique(pairs[1])) == pairs.shape[1]


def test_a_window_does_not_reach_into_a_neighbouring_chart():
    # a sparsely hit chart (an inside wall: 0.2 deposits per texel, as an even field) two texels from a densely
    # hit one (an outside wall in the sun, 40 per texel, ten times the power each) in one map: without the charts
    # the sparse texels' windows reach the bright chart and read its light; with them they read their own field
    h, w, photons = 24, 40, (1000, 1000)
    covered = np.zeros((h, w), bool)
    covered[2:22, 2:18], covered[2:22, 20:38] = True, True
    count = np.zeros((2, h, w))
    count[:, 2:22, 2:18] = 0.1  # in each half
    count[:, 2:22, 20:38] = 20.0
    power = np.where(np.arange(w) >= 20, 10.0, 1.0)[None, None, :, None]
    flux = count[..., None] * power * np.ones(3)
    area = covered * 1e-2
    sparse = 0.1 * 1.0 / (1000 * 1e-2)  # deposits per texel × power / (photons × area)
    alone = smoothed_irradiance(flux, count, area, photons, chart_labels(covered))
    mixed = smoothed_irradiance(flux, count, area, photons)
    near = (slice(2, 22), slice(14, 18))  # the sparse chart's texels within four texels of the bright one
    assert mixed[near].mean() > 3 * sparse
    np.testing.assert_allclose(alone[2:22, 2:18], sparse, rtol=1e-12)


def test_charts_on_shelves_read_as_each_chart_alone(rng):
    # the shelves copy each chart onto a canvas apart from the others: the same as estimating every chart on its
    # own map, the others' texels emptied
    h, w, photons = 30, 50, (800, 900)
    covered = rng.random((h, w)) < 0.6
    covered[:, 24:26] = False  # at least two charts
    charts = chart_labels(covered)
    count = rng.poisson(rng.choice([0.2, 4.0], size=(2, h, w))).astype(np.float64) * covered
    flux = count[..., None] * rng.random((2, h, w, 3))
    area = rng.uniform(0.2, 1.0, (h, w)) * 1e-4 * covered
    out = smoothed_irradiance(flux, count, area, photons, charts)
    for chart in range(charts.max() + 1):
        inside = charts == chart
        own = smoothed_irradiance(flux * inside[..., None], count * inside, area * inside, photons)
        np.testing.assert_allclose(out[inside], own[inside], rtol=1e-10)


def test_sparse_triangles_share_their_object_s_back_face_light():
    # two objects of three triangles: a big one well hit (own estimate), and slivers with a deposit or none that
    # share one value over their object, their summed flux over their summed area (no firefly of 1 / tiny area)
    area = np.array([1.0, 1e-6, 2e-6, 0.5, 0.5, 1e-6])
    group = np.array([0, 0, 0, 1, 1, 1])
    count = np.array([[40, 1, 0, 0, 0, 1], [40, 0, 1, 0, 0, 0]], np.float64)
    flux = count[..., None] * np.ones(3) * 0.1
    photons = (100, 100)
    out = triangle_irradiance(flux, count, area, group, photons)
    np.testing.assert_allclose(out[0], 40 * 0.1 / (100 * 1.0))  # its own: each half's 40 deposits
    sliver = 0.5 * (0.1 / (100 * 3e-6)) + 0.5 * (0.1 / (100 * 3e-6))  # each half: one deposit over the pool
    np.testing.assert_allclose(out[1], sliver, rtol=1e-12)
    np.testing.assert_allclose(out[2], sliver, rtol=1e-12)
    pooled = 0.5 * 0.1 / (100 * (1.0 + 1e-6))  # one half's one deposit over the object's three triangles
    np.testing.assert_allclose(out[3:], pooled, rtol=1e-12)
