"""The photons' indirect irradiance as the final gather reads it: a density estimate over a window of texels.

Where photons are sparse (a room lit through its windows: well under one deposit per texel) the histogram is a
few bright texels among empty ones, and a gather ray that happens to hit one brings a speckle; a texel with a
sliver of open surface that catches one photon is a firefly (one over its tiny area). Photon mapping estimates
density over the nearest photons instead of one bin; here each texel takes a square window of (2r + 1)² texels
of its own map, r at most ``MAX_RADIUS``: E = Σ flux / (photons · Σ open area) over the window. Bright, densely
hit texels keep their own value; sparse ones are averaged over a wider window.

A window chosen from the very deposits it then sums is biased: the smallest window that holds k deposits stops
early where the deposits happen to crowd, and reads high (on a uniform field of deposits, +5 % at 0.3 per texel
and +9 % at 16, where k = 16). So the photons come in two independent halves (the even and the odd batches,
``TraceRules.halves``): each half's estimate takes the smallest window that holds ``DEPOSITS_PER_WINDOW`` of the
*other* half's deposits, so its window does not depend on its own deposits and its estimate of the window's mean
is unbiased; the two estimates are averaged, weighted by their photons. Only the final gather's lookups use it
(one more bounce away from what the map shows, where blur costs little); the ``DIRECT`` mode shows the plain
histogram.
"""

from __future__ import annotations

import numpy as np

DEPOSITS_PER_WINDOW = 8
"""Deposits of the other half a window holds at least (where ``MAX_RADIUS`` allows): the window then holds about
16 deposits of both halves, and the lookups' relative noise is at most about 1/4."""

MAX_RADIUS = 8
"""Largest window radius, texels."""


def smoothed_irradiance(flux: np.ndarray, count: np.ndarray, open_area: np.ndarray,
                        photons: tuple[int, int]) -> np.ndarray:
    """(H, W, 3) W/m² indirect irradiance of one map from the two halves' summed deposits ``flux`` (2, H, W, 3)
    W, their ``count`` (2, H, W), each half's ``photons`` and each texel's ``open_area`` (H, W) m², over the
    windows the module describes; 0 where no surface is open."""
    out = np.zeros(flux.shape[1:])
    y, x = np.nonzero(open_area > 0)
    total = sum(photons)
    if len(y) == 0 or total == 0:
        return out
    tables = SummedArea(np.concatenate([count.transpose(1, 2, 0), open_area[..., None], *flux], axis=-1))
    for half in (0, 1):
        if photons[half] == 0:
            continue
        radius = window_radii(tables, y, x, 1 - half)
        flux_channels = slice(3 + 3 * half, 6 + 3 * half)
        for r in np.unique(radius):
            at = np.flatnonzero(radius == r)
            area = tables.window(y[at], x[at], int(r), channels=slice(2, 3))
            sums = tables.window(y[at], x[at], int(r), channels=flux_channels)
            estimate = np.divide(sums, photons[half] * area, out=np.zeros_like(sums), where=area > 0)
            out[y[at], x[at]] += (photons[half] / total) * estimate
    return out


def window_radii(tables: "SummedArea", y: np.ndarray, x: np.ndarray, channel: int) -> np.ndarray:
    """(n,) the window radius of each texel (y, x): the smallest that holds ``DEPOSITS_PER_WINDOW`` of the
    deposits counted in ``channel`` of ``tables``, else ``MAX_RADIUS``."""
    radius = np.full(len(y), MAX_RADIUS)
    pending = np.arange(len(y))
    for r in range(MAX_RADIUS):
        deposits = tables.window(y[pending], x[pending], r, channels=slice(channel, channel + 1))[:, 0]
        done = deposits >= DEPOSITS_PER_WINDOW
        radius[pending[done]] = r
        pending = pending[~done]
        if len(pending) == 0:
            break
    return radius


class SummedArea:
    """Summed-area tables of ``values`` (H, W, C), all >= 0, for sums over square windows of texels."""

    def __init__(self, values: np.ndarray):
        h, w, c = values.shape
        self.shape = (h, w)
        self.table = np.zeros((h + 1, w + 1, c))
        self.table[1:, 1:] = values.cumsum(axis=0).cumsum(axis=1)

    def window(self, y: np.ndarray, x: np.ndarray, r: int, channels: slice = slice(None)) -> np.ndarray:
        """(n, C') sums of the ``channels`` over the (2r + 1)² window around each texel (y, x) (clipped at the
        map's edge). The table's differences round (to about 1e-16 of the map's total), which can leave a window
        of zeros slightly below 0; such a sum is clamped to its true floor, 0."""
        h, w = self.shape
        y0, y1 = np.clip(y - r, 0, h), np.clip(y + r + 1, 0, h)
        x0, x1 = np.clip(x - r, 0, w), np.clip(x + r + 1, 0, w)
        t = self.table[..., channels]
        total = t[y1, x1] - t[y0, x1] - t[y1, x0] + t[y0, x0]
        return np.maximum(total, 0.0, out=total)
