"""The photons' indirect irradiance as the final gather reads it: a density estimate over a window of texels.

Where photons are sparse (a room lit through its windows: well under one deposit per texel) the histogram is a
few bright texels among empty ones, and a gather ray that happens to hit one brings a speckle. Photon mapping
estimates density over a neighbourhood instead of one bin; here the neighbourhood is a square window of
(2r + 1)² texels of the same map, r chosen per map so that the window holds about ``DEPOSITS_PER_WINDOW``
deposits on average (at most ``MAX_RADIUS``): E_i = Σ flux / (photons · Σ open area) over the window. Only the
final gather's lookups use it (one more bounce away from what the map shows, where blur costs little); the
``DIRECT`` mode shows the plain histogram.
"""

from __future__ import annotations

import math

import numpy as np

DEPOSITS_PER_WINDOW = 16
"""Deposits a window should hold on average: the lookups' relative noise is then about 1/4."""

MAX_RADIUS = 8
"""Largest window radius, texels."""


def window_radius(deposits: float, covered_texels: int) -> int:
    """The radius r (texels) of the window that holds about ``DEPOSITS_PER_WINDOW`` of a map's ``deposits``."""
    per_texel = deposits / max(covered_texels, 1)
    if per_texel <= 0:
        return MAX_RADIUS
    side = math.sqrt(DEPOSITS_PER_WINDOW / per_texel)
    return int(min(MAX_RADIUS, max(0, math.ceil((side - 1) / 2))))


def smoothed_irradiance(flux: np.ndarray, count: np.ndarray, open_area: np.ndarray, photons: int) -> np.ndarray:
    """(H, W, 3) W/m² indirect irradiance of one map from its summed deposits ``flux`` (H, W, 3) W, their
    ``count`` (H, W) and each texel's ``open_area`` (H, W) m², over the window ``window_radius`` picks; 0 where
    no surface is open."""
    covered = open_area > 0
    r = window_radius(float(count.sum()), int(covered.sum()))
    if r == 0:
        return np.divide(flux, photons * open_area[..., None], out=np.zeros_like(flux),
                         where=covered[..., None])
    total_flux = np.stack([_window_sum(flux[..., c], r) for c in range(3)], axis=-1)
    total_area = _window_sum(open_area, r)
    return np.divide(total_flux, photons * total_area[..., None], out=np.zeros_like(flux),
                     where=covered[..., None] & (total_area[..., None] > 0))


def _window_sum(values: np.ndarray, r: int) -> np.ndarray:
    """Sum of ``values`` (H, W), all >= 0, over the (2r + 1)² window around each texel (clipped at the map's
    edge), from a summed-area table. The table's differences round (to about 1e-16 of the map's total), which can
    leave a window of zeros slightly below 0; such a sum is clamped to its true floor, 0."""
    h, w = values.shape
    table = np.zeros((h + 1, w + 1))
    table[1:, 1:] = values.cumsum(axis=0).cumsum(axis=1)
    y0 = np.clip(np.arange(h) - r, 0, h)
    y1 = np.clip(np.arange(h) + r + 1, 0, h)
    x0 = np.clip(np.arange(w) - r, 0, w)
    x1 = np.clip(np.arange(w) + r + 1, 0, w)
    total = table[y1][:, x1] - table[y0][:, x1] - table[y1][:, x0] + table[y0][:, x0]
    return np.maximum(total, 0.0, out=total)
