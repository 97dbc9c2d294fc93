"""The photon density windows the final gather reads (``photon_density``): the window sums against a direct sum,
each texel's window against the deposits it must hold, and what the estimate keeps of a uniform field. All
deterministic: no sampling here."""

from __future__ import annotations

import numpy as np
import pytest

from photon_bake.engine.photon_density import DEPOSITS_PER_WINDOW, MAX_RADIUS, SummedArea, smoothed_irradiance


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
    """The estimate at (y, x) as the module defines it, by direct sums: the smallest window holding
    DEPOSITS_PER_WINDOW deposits, else the widest."""
    for r in range(MAX_RADIUS + 1):
        if direct_window_sum(count, y, x, r) >= DEPOSITS_PER_WINDOW or r == MAX_RADIUS:
            return direct_window_sum(flux, y, x, r) / (photons * direct_window_sum(area, y, x, r))


def test_each_texel_takes_the_smallest_window_that_holds_enough_deposits(rng):
    h, w, photons = 20, 30, 1000
    count = rng.poisson(rng.choice([0.2, 3.0, 40.0], size=(h, w))).astype(np.float64)  # sparse, medium, dense
    flux = count[..., None] * rng.random((h, w, 3))
    area = rng.uniform(0.2, 1.0, (h, w)) * 1e-4
    area[3, 4] = 0.0  # a texel without open surface
    out = smoothed_irradiance(flux, count, area, photons)
    for y in range(h):
        for x in range(w):
            expected = 0.0 if area[y, x] == 0 else window_estimate(flux, count, area, photons, y, x)
            np.testing.assert_allclose(out[y, x], expected, rtol=1e-10)


def test_a_sliver_texel_that_caught_one_photon_is_no_firefly():
    # Densely hit texels (20 deposits each: their own window suffices) around one with 1e-3 of their open area
    # that caught one photon of the same power: alone it would read 50 times their irradiance (a window radius
    # chosen per map, from its mean deposits, left it alone); its own window holds 16 deposits and reads theirs.
    h, w, photons = 9, 9, 100
    area = np.full((h, w), 1e-4)
    count = np.full((h, w), 20.0)
    area[4, 4], count[4, 4] = 1e-7, 1.0
    flux = np.repeat(count[..., None], 3, axis=-1) * 0.5
    out = smoothed_irradiance(flux, count, area, photons)
    neighbour = 20 * 0.5 / (photons * 1e-4)
    np.testing.assert_allclose(out[3, 3], neighbour, rtol=1e-12)
    assert out[4, 4, 0] < 1.02 * neighbour


def test_a_uniform_field_stays_uniform_and_closed_texels_stay_zero():
    h, w, photons, irradiance = 16, 24, 1000, 2.5  # W/m²
    open_area = np.full((h, w), 0.01)
    open_area[:, 10] = 0.0  # a closed column (no open surface)
    open_area[3, 3] = 0.004  # a partly open texel gets flux in proportion
    flux = (irradiance * photons * open_area)[..., None] * np.ones(3)
    count = np.full((h, w), 0.2)  # sparse: wide windows
    out = smoothed_irradiance(flux, count, open_area, photons)
    np.testing.assert_allclose(out[open_area > 0], irradiance, rtol=1e-12)
    assert (out[:, 10] == 0).all()
