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
from .denoise import denoise_nlm
from .flux import restore_flux
from .oidn import denoise_oidn
from .stitch import find_seams, stitch


@dataclass(frozen=True)
class FinishedMap:
    """One object's map after the post-passes: ``pixels`` (H, W, 3) float32 the map as written (valid texels
    denoised, the gutter dilated, seams stitched), ``direct`` and ``indirect`` (H, W, 3) float32 the denoised
    passes on the valid texels (0 elsewhere; ``direct`` None without a direct pass), ``noise`` the median relative
    standard error of the raw map's valid texels, and each pass's ``seconds``."""

    pixels: np.ndarray
    direct: np.ndarray | None
    indirect: np.ndarray
    noise: float
    seconds: dict


def finish(raw: RawMap, settings: PostSettings) -> FinishedMap:
    """Run the post-passes of ``settings`` on ``raw``. The paper's method (``raw.filterable`` False) is only
    dilated: its maps are the paper's."""
    seconds = {}
    start = time.perf_counter()
    filtering = raw.filterable and settings.denoiser != "NONE" and settings.denoise_strength > 0
    direct = None if raw.direct is None else denoise(raw, raw.direct, raw.direct_variance, settings, filtering)
    indirect = denoise(raw, raw.indirect, raw.indirect_variance, settings, filtering)
    value = indirect if direct is None else direct + indirect
    seconds["denoise"] = time.perf_counter() - start

    start = time.perf_counter()
    # an unusable texel's own value is not shown: dilation fills the ones near usable texels, the rest stay 0
    pixels = dilate(np.where(raw.valid[..., None], value, 0.0), raw.valid, raw.padding)
    seconds["dilate"] = time.perf_counter() - start

    start = time.perf_counter()
    if raw.filterable and settings.stitch_seams:
        seams = find_seams(raw.uv, raw.corners_m.astype(np.float64), raw.corner_normals, raw.width, raw.height)
        pixels = stitch(pixels, seams, raw.valid, raw.open_area_m2, raw.chart)
    seconds["stitch"] = time.perf_counter() - start
    errors = raw.relative_errors()
    noise = float(np.median(errors)) if len(errors) else 0.0
    return FinishedMap(pixels, direct, indirect, noise, seconds)


def denoise(raw: RawMap, value: np.ndarray, variance: np.ndarray, settings: PostSettings,
            filtering: bool) -> np.ndarray:
    """One pass of ``raw`` (``value`` (H, W, 3), its luminance ``variance`` (H, W)) denoised by
    ``settings.denoiser`` when ``filtering``, each chart's flux Σ E·A_open restored exactly per channel; invalid
    texels 0. The per-channel variance the filter reads is the luminance's, scaled by each channel's share of the
    luminance squared (the photons carry all three channels along one path, so their noise is shared)."""
    valid = raw.valid
    if not filtering:
        return np.where(valid[..., None], value, 0.0).astype(np.float32)
    if settings.denoiser == "OIDN":
        filtered = denoise_oidn(value, valid, raw.chart)
    else:
        luminance = value.mean(axis=-1, keepdims=True)
        share = np.divide(value, luminance, out=np.ones_like(value), where=luminance > 0)
        # a whole texel's world size: the map has one density, and its border texels hold only part of a texel
        full = np.percentile(raw.texel_area_m2[raw.covered], 90) if raw.covered.any() else 1.0
        texel_m = np.full(valid.shape, np.sqrt(full))
        filtered = denoise_nlm(value, variance[..., None] * share ** 2, valid, raw.chart, raw.position_m,
                               raw.normal, texel_m, settings.denoise_strength)
    return restore_flux(filtered, np.where(valid[..., None], value, 0.0), raw.open_area_m2, raw.chart, valid)
