"""The photons' indirect irradiance as the final gather reads it: a density estimate over a window of texels.

Where photons are sparse (a room lit through its windows: well under one deposit per texel) the histogram is a
few bright texels among empty ones, and a gather ray that happens to hit one brings a speckle; a texel with a
sliver of open surface that catches one photon is a firefly (one over its tiny area). Photon mapping estimates
density over the nearest photons instead of one bin; here each texel takes the smallest square window of
(2r + 1)² texels of its own map that holds at least ``DEPOSITS_PER_WINDOW`` deposits (r at most ``MAX_RADIUS``):
E = Σ flux / (photons · Σ open area) over the window. Bright, densely hit texels keep their own value; sparse
ones are averaged over a wider window. Only the final gather's lookups use it (one more bounce away from what the
map shows, where blur costs little); the ``DIRECT`` mode shows the plain histogram.
"""

from __future__ import annotations

import numpy as np

DEPOSITS_PER_WINDOW = 16
"""Deposits a window holds at least (where ``MAX_RADIUS`` allows): the lookups' relative noise is then at most
about 1/4."""

MAX_RADIUS = 8
"""Largest window radius, texels."""


def smoothed_irradiance(flux: np.ndarray, count: np.ndarray, open_area: np.ndarray, photons: int) -> np.ndarray:
    """(H, W, 3) W/m² indirect irradiance of one map from its summed deposits ``flux`` (H, W, 3) W, their
    ``count`` (H, W) and each texel's ``open_area`` (H, W) m², each texel over its own window (see the module);
    0 where no surface is open."""
    out = np.zeros_like(flux)
    y, x = np.nonzero(open_area > 0)
    tables = SummedArea(np.concatenate([count[..., None], open_area[..., None], flux], axis=-1))
    for r in range(MAX_RADIUS + 1):
        if len(y) == 0:
            break
        deposits = tables.window(y, x, r, channels=slice(0, 1))[:, 0]
        done = np.flatnonzero((deposits >= DEPOSITS_PER_WINDOW) | (r == MAX_RADIUS))
        sums = tables.window(y[done], x[done], r, channels=slice(1, 5))
        out[y[done], x[done]] = np.divide(sums[:, 1:], photons * sums[:, :1], out=np.zeros((len(done), 3)),
                                          where=sums[:, :1] > 0)
        keep = np.ones(len(y), bool)
        keep[done] = False
        y, x = y[keep], x[keep]
    return out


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
