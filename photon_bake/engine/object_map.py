"""One object's lightmap layout as the unwrap pass produces it: the UVs and map size (``Atlas``), the world area
inside every texel (``TexelGrid``), and both together (``ObjectMap``)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Atlas:
    """One object's lightmap layout: ``width`` × ``height`` texels and ``uv`` (T, 3, 2) float32 per-corner UVs in
    [0, 1] (V up: v = 0 is the bottom row, row 0 of the [y, x] arrays)."""

    width: int
    height: int
    uv: np.ndarray


@dataclass(frozen=True)
class TexelGrid:
    """Per-texel surface areas of one object's lightmap.

    ``area_m2``: (H, W) float64 world-space area of the surface inside each texel, m².
    ``covered``: (H, W) bool, ``area_m2 > 0``.
    ``fallback_texel``: (T,) int32 flat index (y·W + x) of a texel each triangle covers: one holding its largest
    UV piece, or, for a triangle of (almost) zero UV area, the texel of its UV centroid, which then holds its whole
    area. It is covered for every triangle of positive world area; a triangle of zero world area (which receives
    no photons) gets the texel of its UV centroid, covered or not.
    """

    width: int
    height: int
    area_m2: np.ndarray
    covered: np.ndarray
    fallback_texel: np.ndarray


@dataclass(frozen=True)
class ObjectMap:
    """What the unwrap pass gives one object: its UV layout and the world area inside each of its texels."""

    atlas: Atlas
    grid: TexelGrid
