"""Keeping each chart's light: after a filter changes a map, scale it back so every chart's flux Σ E·A_open is
what it was, per channel. The per-object means (which agree with Cycles) then stay as the gathering passes
measured them."""

from __future__ import annotations

import numpy as np


def chart_flux(values: np.ndarray, open_area_m2: np.ndarray, chart: np.ndarray, counted: np.ndarray) -> np.ndarray:
    """(charts, 3) float64 Σ values · open_area_m2 over the ``counted`` (H, W) texels of each chart (``chart``
    (H, W) int, −1 for none; charts numbered 0 … max)."""
    charts = int(chart.max()) + 1 if chart.size else 0
    keep = counted & (chart >= 0)
    label = chart[keep]
    weighted = values[keep].astype(np.float64) * open_area_m2[keep, None]
    # float64 even where no texel counts (numpy's bincount of nothing is an integer array)
    return np.stack([np.bincount(label, weighted[:, c], minlength=charts).astype(np.float64) for c in range(3)],
                    axis=1)


def restore_flux(values: np.ndarray, reference: np.ndarray, open_area_m2: np.ndarray, chart: np.ndarray,
                 counted: np.ndarray, changeable: np.ndarray | None = None) -> np.ndarray:
    """``values`` (H, W, 3) with each chart's flux over its ``counted`` texels made equal, per channel, to that of
    ``reference`` (the map before the filter), by scaling the chart's ``changeable`` texels (default: its counted
    ones) by one factor per channel; texels outside them are returned bit-identical. A chart whose changeable
    texels carry no flux in a channel keeps that channel as it is. Returns float32."""
    changeable = counted if changeable is None else changeable
    want = chart_flux(reference, open_area_m2, chart, counted)
    have = chart_flux(values, open_area_m2, chart, counted)
    movable = chart_flux(values, open_area_m2, chart, counted & changeable)
    fixed = have - movable
    # the changeable part is scaled so that fixed + scale · movable = want
    scale = np.divide(want - fixed, movable, out=np.ones_like(movable), where=movable > 0)
    out = np.array(values, np.float32)
    where = changeable & (chart >= 0)
    out[where] = (values[where].astype(np.float64) * scale[chart[where]]).astype(np.float32)
    return out
