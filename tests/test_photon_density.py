"""The photon density window the final gather reads (``photon_density``): its window sums against a direct sum,
its radius rule, and what it keeps of a uniform field. All deterministic: no sampling here."""

from __future__ import annotations

import numpy as np
import pytest

from photon_bake.engine.photon_density import (DEPOSITS_PER_WINDOW, MAX_RADIUS, _window_sum, smoothed_irradiance,
                                               window_radius)


def direct_window_sum(values: np.ndarray, r: int) -> np.ndarray:
    h, w = values.shape
    out = np.zeros_like(values)
    for y in range(h):
        for x in range(w):
            out[y, x] = values[max(0, y - r):y + r + 1, max(0, x - r):x + r + 1].sum()
    return out


@pytest.mark.parametrize("r", [1, 3, 8])
def test_window_sums_match_a_direct_sum(rng, r):
    values = rng.random((13, 21))
    np.testing.assert_allclose(_window_sum(values, r), direct_window_sum(values, r), rtol=1e-12)


def test_a_window_of_zeros_sums_to_zero_beside_bright_texels(rng):
    # A summed-area table's differences round to ~1e-16 of the map's total: unclamped, windows of zeros beside
    # texels of 1e3 W come out slightly negative, and a final gather that reads them writes negative texels.
    values = np.zeros((64, 64))
    values[:, :20] = rng.random((64, 20)) * 1e3
    sums = _window_sum(values, 2)
    assert (sums >= 0).all()
    assert sums[:, 30:].max() <= 1e-12 * values.sum()  # only rounding where the window holds zeros


@pytest.mark.parametrize("deposits, texels, radius", [
    (0, 100, MAX_RADIUS),                      # nothing to spread: the widest window
    (100 * DEPOSITS_PER_WINDOW, 100, 0),       # enough deposits in every texel: no window
    (100 * DEPOSITS_PER_WINDOW / 9, 100, 1),   # a 3 x 3 window holds DEPOSITS_PER_WINDOW
    (1, 10 ** 6, MAX_RADIUS),                  # far too few: capped
])
def test_window_radius_holds_the_deposits_asked_for(deposits, texels, radius):
    assert window_radius(deposits, texels) == radius


def test_a_uniform_field_stays_uniform_and_closed_texels_stay_zero():
    h, w, photons, irradiance = 16, 24, 1000, 2.5  # W/m²
    open_area = np.full((h, w), 0.01)
    open_area[:, 10] = 0.0  # a closed column (no open surface)
    open_area[3, 3] = 0.004  # a partly open texel gets flux in proportion
    flux = (irradiance * photons * open_area)[..., None] * np.ones(3)
    count = np.full((h, w), 0.2)  # sparse: a wide window
    out = smoothed_irradiance(flux, count, open_area, photons)
    np.testing.assert_allclose(out[open_area > 0], irradiance, rtol=1e-12)
    assert (out[:, 10] == 0).all()
