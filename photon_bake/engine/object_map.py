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
    ``coverage``: (H, W) float32 the share of each texel's square that the triangles' UVs cover (0 … 1), below 1
    where a chart's border cuts through the texel (``texel_samples`` gives such texels extra points).
    """

    width: int
    height: int
    area_m2: np.ndarray
    covered: np.ndarray
    fallback_texel: np.ndarray
    coverage: np.ndarray


@dataclass(frozen=True)
class ObjectMap:
    """What the unwrap pass gives one object: its UV layout and the world area inside each of its texels.
    ``per_triangle``: a coarse internal map of one texel per triangle (see ``per_triangle_map``)."""

    atlas: Atlas
    grid: TexelGrid
    per_triangle: bool = False


def per_triangle_map(areas_m2: np.ndarray) -> ObjectMap:
    """A one-row map with one texel per triangle (areas ``areas_m2`` (T,) m²): what the gathering passes keep
    for objects that get no lightmap, so gather rays that hit them find the light there. Never written out."""
    count = len(areas_m2)
    uv = np.zeros((count, 3, 2), np.float32)
    uv[:, :, 0] = ((np.arange(count) + 0.5) / count)[:, None]
    uv[:, :, 1] = 0.5
    area = np.asarray(areas_m2, np.float64).reshape(1, count)
    return ObjectMap(Atlas(count, 1, uv), TexelGrid(count, 1, area, area > 0, np.arange(count, dtype=np.int32),
                                                    np.ones((1, count), np.float32)),
                     per_triangle=True)
