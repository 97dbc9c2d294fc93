"""The photons' indirect irradiance as the final gather reads it: a density estimate over a window of texels.

Where photons are sparse (a room lit through its windows: well under one deposit per texel) the histogram is a
few bright texels among empty ones, and a gather ray that happens to hit one brings a speckle; a texel with a
sliver of open surface that catches one photon is a firefly (one over its tiny area). Photon mapping estimates
density over the nearest photons instead of one bin; here each texel takes a square window of (2r + 1)² texels
of its own chart, r at most ``MAX_RADIUS``: E = Σ flux / (photons · Σ open area) over the window. Bright, densely
hit texels keep their own value; sparse ones are averaged over a wider window. A window never reaches another
chart of the map (``chart_labels``): charts packed side by side are unrelated surfaces, and in the classroom
windows that reached from sparsely lit inside walls into sunlit neighbours had ``FULL`` read Wall_073 9.8 % and
Black_005 4.3 % above the unbiased ``DIRECT`` mode (4.3 % and 1.9 % with the windows kept in their chart).

A window chosen from the very deposits it then sums is biased: the smallest window that holds k deposits stops
early where the deposits happen to crowd, and reads high (on a uniform field of deposits, +5 % at 0.3 per texel
and +9 % at 16, where k = 16). So the photons come in two independent halves (the even and the odd batches,
``TraceRules.halves``): each half's estimate takes the smallest window that holds ``DEPOSITS_PER_WINDOW`` of the
*other* half's deposits, so its window does not depend on its own deposits and its estimate of the window's mean
is unbiased; the two estimates are averaged, weighted by their photons. Only the final gather's lookups use it
(one more bounce away from what the map shows, where blur costs little); the ``DIRECT`` mode shows the plain
histogram. Back faces, which have no map, get one estimate per triangle the same way
(``triangle_irradiance``).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .components import component_labels

DEPOSITS_PER_WINDOW = 8
"""Deposits of the other half a window holds at least (where ``MAX_RADIUS`` allows): the window then holds about
16 deposits of both halves, and the lookups' relative noise is at most about 1/4."""

MAX_RADIUS = 8
"""Largest window radius, texels."""


def smoothed_irradiance(flux: np.ndarray, count: np.ndarray, open_area: np.ndarray, photons: tuple[int, int],
                        charts: np.ndarray | None = None) -> np.ndarray:
    """(H, W, 3) W/m² indirect irradiance of one map from the two halves' summed deposits ``flux`` (2, H, W, 3)
    W, their ``count`` (2, H, W), each half's ``photons`` and each texel's ``open_area`` (H, W) m², over the
    windows the module describes, each within its texel's chart (``charts`` (H, W): the chart of every texel,
    as ``chart_labels`` numbers them, −1 for none; None: the map is one chart); 0 where no surface is open.

    A window must not reach into a neighbouring chart: charts packed side by side in a map are unrelated
    surfaces (an outside wall beside an inside one), and a sparse texel's window that reached a densely hit
    neighbour read its light. So each chart's texels are copied, alone, onto shelves of a canvas with
    ``MAX_RADIUS`` + 1 empty texels around each chart, and the windows are taken there."""
    if sum(photons) == 0:
        return np.zeros(flux.shape[1:])
    values = np.concatenate([count.transpose(1, 2, 0), open_area[..., None], *flux], axis=-1)
    if charts is None:
        return _windowed(values, photons)
    out = np.zeros(flux.shape[1:])
    for shelf in _shelves(charts):
        canvas = np.zeros((*shelf.shape, values.shape[-1]))
        for chart, box, at in shelf.charts:
            inside = charts[box] == chart
            canvas[at][inside] = values[box][inside]
        estimate = _windowed(canvas, photons)
        for chart, box, at in shelf.charts:
            inside = charts[box] == chart
            out[box][inside] = estimate[at][inside]
    return out


class _Shelf(NamedTuple):
    """One row of charts on the canvas: its ``shape`` (rows, columns) and, per chart, (chart number, its box in
    the map, its box on the shelf)."""

    shape: tuple[int, int]
    charts: list


def _shelves(charts: np.ndarray) -> list[_Shelf]:
    """The charts' bounding boxes laid out on shelves at most as wide as the map plus margins, tallest first,
    each with a margin of ``MAX_RADIUS`` + 1 empty texels on every side."""
    labels = charts.ravel()
    count = int(labels.max(initial=-1)) + 1
    if count == 0:
        return []
    y, x = np.divmod(np.flatnonzero(labels >= 0), charts.shape[1])
    chart = labels[labels >= 0]
    y0, x0 = np.full(count, charts.shape[0]), np.full(count, charts.shape[1])
    y1, x1 = np.zeros(count, np.int64), np.zeros(count, np.int64)
    np.minimum.at(y0, chart, y), np.minimum.at(x0, chart, x)
    np.maximum.at(y1, chart, y + 1), np.maximum.at(x1, chart, x + 1)
    margin = MAX_RADIUS + 1
    width = charts.shape[1] + 2 * margin
    shelves, placed, cursor, height = [], [], margin, 0
    for k in np.argsort(-(y1 - y0), kind="stable"):
        h, w = int(y1[k] - y0[k]), int(x1[k] - x0[k])
        if placed and cursor + w + margin > width:
            shelves.append(_Shelf((height + 2 * margin, width), placed))
            placed, cursor, height = [], margin, 0
        box = slice(int(y0[k]), int(y1[k])), slice(int(x0[k]), int(x1[k]))
        placed.append((int(k), box, (slice(margin, margin + h), slice(cursor, cursor + w))))
        cursor, height = cursor + w + margin, max(height, h)
    shelves.append(_Shelf((height + 2 * margin, width), placed))
    return shelves


def _windowed(values: np.ndarray, photons: tuple[int, int]) -> np.ndarray:
    """(H, W, 3) the estimate over windows of the whole of ``values`` (H, W, 9): both halves' counts, the open
    area, both halves' flux."""
    out = np.zeros((*values.shape[:2], 3))
    y, x = np.nonzero(values[..., 2] > 0)
    total = sum(photons)
    if len(y) == 0:
        return out
    tables = SummedArea(values)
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


def triangle_irradiance(flux: np.ndarray, count: np.ndarray, area: np.ndarray, group: np.ndarray,
                        photons: tuple[int, int]) -> np.ndarray:
    """(T, 3) W/m² one irradiance per triangle (the back faces' light, which has no map) from the two halves'
    summed deposits ``flux`` (2, T, 3) W and their ``count`` (2, T), the triangles' ``area`` (T,) m², their
    ``group`` (T,) (the object each belongs to) and each half's ``photons``. A triangle keeps its own estimate
    where the other half left ``DEPOSITS_PER_WINDOW`` deposits on it; the others of its object share one, their
    summed flux over their summed area, so that a sliver that caught one photon is no firefly. As for the
    windows, each half's choice comes from the other half's deposits, and the halves are averaged by photons."""
    out = np.zeros(flux.shape[1:])
    total = sum(photons)
    groups = int(group.max(initial=-1)) + 1
    for half in (0, 1):
        if photons[half] == 0 or groups == 0:
            continue
        own = count[1 - half] >= DEPOSITS_PER_WINDOW
        shared = ~own
        pooled_flux = np.zeros((groups, 3))
        np.add.at(pooled_flux, group[shared], flux[half][shared])
        pooled_area = np.bincount(group[shared], area[shared], minlength=groups)
        summed = np.where(own[:, None], flux[half], pooled_flux[group])
        summed_area = np.where(own, area, pooled_area[group])
        estimate = np.divide(summed, photons[half] * summed_area[:, None], out=np.zeros_like(summed),
                             where=summed_area[:, None] > 0)
        out += (photons[half] / total) * estimate
    return out


def chart_labels(covered: np.ndarray) -> np.ndarray:
    """(H, W) int64 the chart of every covered texel (H, W): its 8-connected component of covered texels,
    numbered from 0; −1 for the others. The unwrap's padding keeps charts apart in texel space, so each is one
    component (or several, where a chart's coverage breaks). Runs of covered texels along the rows are joined
    where they touch a run of the next row, by union-find over the runs."""
    h, w = covered.shape
    edges = np.diff(np.pad(covered, ((0, 0), (1, 1))).astype(np.int8), axis=1)
    row, start = np.nonzero(edges == 1)  # runs [start, end) in row order
    end = np.nonzero(edges == -1)[1]
    labels = np.full((h, w), -1, np.int64)
    if len(row) == 0:
        return labels
    stride = w + 2
    key_start, key_end = row * stride + start, row * stride + end
    # the runs of the next row that touch [start − 1, end + 1): end > start − 1 and start < end + 1
    lo = np.searchsorted(key_end, (row + 1) * stride + start - 1, side="right")
    hi = np.searchsorted(key_start, (row + 1) * stride + end + 1, side="left")
    links = np.maximum(hi - lo, 0)
    a = np.repeat(np.arange(len(row)), links)
    b = np.arange(links.sum()) - np.repeat(np.cumsum(links) - links, links) + np.repeat(lo, links)
    run_chart = component_labels(len(row), a, b)
    lengths = end - start
    flat = np.repeat(row * w + start - np.cumsum(lengths) + lengths, lengths) + np.arange(lengths.sum())
    labels.ravel()[flat] = np.repeat(run_chart, lengths)
    return labels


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
