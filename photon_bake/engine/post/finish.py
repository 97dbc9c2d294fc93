"""The post-passes of one object, in a row: denoise → dilate → stitch, from its ``RawMap`` to its finished map
(``FinishedMap``). The bake runs it in the workers, one object per task; Refine runs it again on a kept raw bake.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..dilate import dilate
from ..raw_map import RawMap
from ..settings import PostSettings
from .denoise import DIRECT_PATCH_RADIUS, PATCH_RADIUS, denoise_nlm
from .flux import restore_flux
from .oidn import denoise_oidn
from .stitch import find_seams, stitch


@dataclass(frozen=True)
class FinishedMap:
    """One object's map after the post-passes: ``pixels`` (H, W, 3) float32 the map as written (valid texels
    denoised, the gutter dilated, seams stitched), ``direct`` and ``indirect`` (H, W, 3) float32 the denoised
    passes on the valid texels (0 elsewhere; ``direct`` None without a direct pass), and each pass's
    ``seconds``."""

    pixels: np.ndarray
    direct: np.ndarray | None
    indirect: np.ndarray
    seconds: dict


def finish(raw: RawMap, settings: PostSettings) -> FinishedMap:
    """Run the post-passes of ``settings`` on ``raw``. The paper's method (``raw.filterable`` False) is only
    dilated: its maps are the paper's."""
    seconds = {}
    start = time.perf_counter()
    filter_ = _filter(raw, settings)
    direct = None if raw.direct is None else _denoise(raw, raw.direct, raw.direct_variance, filter_,
                                                      DIRECT_PATCH_RADIUS)
    indirect = _denoise(raw, raw.indirect, raw.indirect_variance, filter_, PATCH_RADIUS)
    value = indirect if direct is None else direct + indirect
    seconds["denoise"] = time.perf_counter() - start

    start = time.perf_counter()
    # an unusable texel's own value is not shown: dilation fills the ones near usable texels, the rest stay 0; a
    # covered one (buried, or straddling a wall) from its darkest neighbour
    pixels = dilate(np.where(raw.valid[..., None], value, 0.0), raw.valid, raw.padding,
                    darkest=raw.covered & ~raw.valid)
    seconds["dilate"] = time.perf_counter() - start

    start = time.perf_counter()
    if raw.filterable and settings.stitch_seams:
        seams = find_seams(raw.uv, raw.corners_m.astype(np.float64), raw.corner_normals, raw.width, raw.height)
        pixels = stitch(pixels, seams, raw.valid, raw.open_area_m2, raw.chart)
    seconds["stitch"] = time.perf_counter() - start
    return FinishedMap(pixels, direct, indirect, seconds)


def _filter(raw: RawMap, settings: PostSettings):
    """The denoiser of ``settings`` for ``raw``'s passes, as ``filter_(value, variance, patch_radius) → filtered``
    ((H, W, 3) each; the built-in filter's patch half-width, which OIDN has none of), or None where the map is not
    filtered."""
    if not raw.filterable or settings.denoiser == "NONE" or settings.denoise_strength <= 0:
        return None
    if settings.denoiser == "OIDN":
        return lambda value, variance, patch_radius: denoise_oidn(value, raw.valid, raw.chart)
    # a whole texel's world size: the map has one density, and its border texels hold only part of a texel
    full = np.percentile(raw.texel_area_m2[raw.covered], 90) if raw.covered.any() else 1.0
    texel_m = np.full(raw.valid.shape, np.sqrt(full))
    return lambda value, variance, patch_radius: denoise_nlm(value, variance, raw.valid, raw.chart, raw.position_m,
                                                             raw.normal, texel_m, settings.denoise_strength,
                                                             patch_radius)


def _denoise(raw: RawMap, value: np.ndarray, variance: np.ndarray, filter_, patch_radius: int) -> np.ndarray:
    """One pass of ``raw`` (``value`` (H, W, 3), its luminance ``variance`` (H, W)) denoised by ``filter_``
    (``_filter``, with patches of half-width ``patch_radius``; None: as it is), each chart's flux Σ E·A_open
    restored exactly per channel; invalid texels 0.
    The per-channel variance the filter reads is the luminance's, scaled by each channel's share of the luminance
    squared (the photons carry all three channels along one path, so their noise is shared)."""
    valid = raw.valid
    kept = np.where(valid[..., None], value, 0.0)
    if filter_ is None:
        return kept.astype(np.float32)
    luminance = value.mean(axis=-1, keepdims=True)
    share = np.divide(value, luminance, out=np.ones_like(value), where=luminance > 0)
    filtered = filter_(value, variance[..., None] * share ** 2, patch_radius)
    return restore_flux(filtered, kept, raw.open_area_m2, raw.chart, valid)


def write_finished(raw: RawMap, settings: PostSettings, out) -> dict:
    """Run ``finish`` on ``raw`` and write everything the bake's ``Lightmap`` holds to ``out`` (a path or a
    binary file) as .npz, so that the bake's process need not read the raw map itself; returns the passes'
    seconds."""
    done = finish(raw, settings)
    arrays = {"name": np.array(raw.name), "width": raw.width, "height": raw.height, "uv": raw.uv,
              "covered": raw.covered, "texel_area_m2": raw.texel_area_m2, "valid": raw.valid,
              "open_fraction": raw.open_fraction, "pixels": done.pixels, "indirect": done.indirect}
    if done.direct is not None:
        arrays["direct"] = done.direct
    np.savez(out, **arrays)
    return done.seconds
