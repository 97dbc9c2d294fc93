"""The NL-means denoiser on a synthetic map whose truth is known: it cuts the noise, keeps hard shadow edges,
chart borders and each chart's light where they are, never reads invalid texels, and strength 0 is the identity.

The map (128², texel 1 cm, light E/π in W/(m²·sr)) lies in the plane z = 0: chart 0 (columns 0–79) is a
smooth gradient with a hard shadow (10 % of the light) from column 40 on; a 4-column gap of empty texels; chart 1
(columns 84–127, rows 0–59) and, touching it below, chart 2 with 10 times the light and another normal. 3 % of
the chart texels are invalid (masked or buried). A second map (512 × 40, one chart) is folded by 90° along a
column, the far side getting 85 % of the light. The raw maps have Gaussian noise of 10 % of the light per texel,
the same draw in the three channels (a texel's channels are sums over the same photons); the variance they come
with is the true one times an independent χ²(4)/4 factor (an estimate from few samples).

Tolerances come from that noise: the raw relative RMSE is 0.10, and a region of n texels has a raw mean
uncertain by 10 %/√n, 0.2 %–0.5 % for the regions held to 2–3 % below (0.9 % for those held to 5 %), so the
bounds test bias (light leaking across an edge, a border darkened by empty texels) and not luck. An edge's
profile is the mean of 128 or 512 rows, which puts its levels within about 0.3 % of the truth.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest

from analytic_scenes import SEED
from photon_bake.engine.post import denoise as denoise_module
from photon_bake.engine.post.denoise import denoise_nlm

SIZE = 128
TEXEL_M = 0.01
SHADOW_COLUMN = 40   # chart 0 is in shadow from this column on
SHADOW = 0.1         # the shadow's share of the light
CHART_2_LIGHT = 10.0
COLOUR = np.array([1.0, 0.8, 0.6])
RELATIVE_NOISE = 0.1
FOLD_ROWS = 512
FOLD_COLUMN = 20     # the folded map is folded here, the far side getting FOLD_LIGHT of the light
FOLD_LIGHT = 0.85    # a step of 1.5 noise standard deviations, too little for the patch distance alone
FOLD_PROFILE = slice(FOLD_COLUMN - 12, FOLD_COLUMN + 13)  # the columns the fold's edge is measured over


@functools.lru_cache(maxsize=1)
def scene() -> tuple[dict, np.ndarray, np.ndarray]:
    """(the inputs of ``denoise_nlm``, the true map (H, W, 3), the light before shadows and folds (H, W))."""
    rng = np.random.default_rng(SEED)
    y, x = np.mgrid[:SIZE, :SIZE].astype(np.float64)
    chart = np.full((SIZE, SIZE), -1, np.int64)
    chart[:, :80] = 0
    chart[:60, 84:] = 1
    chart[60:, 84:] = 2
    gradient = 1.0 + 0.5 * x / SIZE + 0.3 * y / SIZE
    light = gradient * np.select([chart == 2, chart < 0], [CHART_2_LIGHT, 0.0], 1.0)
    truth = (light * np.where((chart == 0) & (x >= SHADOW_COLUMN), SHADOW, 1.0))[..., None] * COLOUR
    normal = np.zeros((SIZE, SIZE, 3))
    normal[..., 2] = 1.0
    normal[chart == 2] = (0.6, 0.0, 0.8)
    position = np.stack([x, y, np.zeros_like(x)], axis=-1) * TEXEL_M
    return noisy_inputs(rng, truth, chart, position, normal), truth, light


@functools.lru_cache(maxsize=1)
def fold_scene() -> tuple[dict, np.ndarray, np.ndarray]:
    """``scene`` for the folded map: a plane folded up by 90° along column FOLD_COLUMN, whose far side faces −x and
    gets FOLD_LIGHT of the light."""
    rng = np.random.default_rng(SEED + 1)
    y, x = np.mgrid[:FOLD_ROWS, :2 * FOLD_COLUMN].astype(np.float64)
    light = 1.0 + 0.3 * y / FOLD_ROWS
    far = x >= FOLD_COLUMN
    truth = (light * np.where(far, FOLD_LIGHT, 1.0))[..., None] * COLOUR
    position = np.stack([np.minimum(x, FOLD_COLUMN), y, np.maximum(x - FOLD_COLUMN, 0.0)], axis=-1) * TEXEL_M
    normal = np.where(far[..., None], (-1.0, 0.0, 0.0), (0.0, 0.0, 1.0))
    return noisy_inputs(rng, truth, np.zeros(x.shape, np.int64), position, normal), truth, light


def noisy_inputs(rng: np.random.Generator, truth: np.ndarray, chart: np.ndarray, position: np.ndarray,
                 normal: np.ndarray) -> dict:
    """The inputs of ``denoise_nlm`` for the true map ``truth`` (H, W, 3): 3 % of the chart texels invalid, noise
    and variance estimate as the module's docstring says."""
    shape = chart.shape
    valid = (chart >= 0) & (rng.random(shape) >= 0.03)
    sigma = RELATIVE_NOISE * truth
    value = truth + rng.standard_normal(shape + (1,)) * sigma
    variance = sigma ** 2 * rng.chisquare(4, shape + (1,)) / 4
    return dict(value=value.astype(np.float32), variance=variance.astype(np.float32), valid=valid, chart=chart,
                position_m=position.astype(np.float32), normal=normal.astype(np.float32),
                texel_m=np.full(shape, TEXEL_M, np.float32))


PATCHES = [denoise_module.PATCH_RADIUS, denoise_module.DIRECT_PATCH_RADIUS]
"""The patch half-widths the bake filters with (the indirect and the direct light): each is held to the same
bounds."""


@functools.lru_cache(maxsize=2)
def denoised(patch_radius: int = denoise_module.PATCH_RADIUS) -> np.ndarray:
    return denoise_nlm(**scene()[0], patch_radius=patch_radius)


def relative_rmse(values: np.ndarray) -> float:
    inputs, truth, _ = scene()
    valid = inputs["valid"]
    return float(np.sqrt(np.mean(np.square(values[valid] / truth[valid] - 1.0))))


def region_bias(values: np.ndarray, region: np.ndarray) -> float:
    """Relative error of the mean of ``values`` over the valid texels of ``region`` (H, W)."""
    inputs, truth, _ = scene()
    region = region & inputs["valid"]
    return float(values[region].mean() / truth[region].mean() - 1.0)


def step_profile(maps: tuple[dict, np.ndarray, np.ndarray], values: np.ndarray, columns: slice) -> np.ndarray:
    """The mean over the rows (valid texels only) and channels of ``values`` over the light before shadows and
    folds of ``maps`` (a ``scene``), per column of ``columns``: a profile from 1 down to the step's share."""
    inputs, _, light = maps
    ratio = values[:, columns] / (light[:, columns, None] * COLOUR)
    valid = inputs["valid"][:, columns]
    return (ratio.mean(axis=-1) * valid).sum(axis=0) / valid.sum(axis=0)


def edge_width(profile: np.ndarray) -> float:
    """10 %–90 % width in texels of the falling step in ``profile``, between its first and last 3 columns' levels,
    with the crossings linearly interpolated between texel centres (a sharp step measures 0.8)."""
    high, low = profile[:3].mean(), profile[-3:].mean()

    def crossing(level: float) -> float:
        after = int(np.argmax(profile < level))
        return after - 1 + (profile[after - 1] - level) / (profile[after - 1] - profile[after])

    return crossing(low + 0.1 * (high - low)) - crossing(low + 0.9 * (high - low))


def border_ring(chart_id: int) -> np.ndarray:
    """(H, W) the texels of chart ``chart_id`` within 2 texels (Chebyshev) of a texel of no or another chart, the
    image's outside counting as none."""
    inside = np.pad(scene()[0]["chart"] == chart_id, 2)
    core = np.ones((SIZE, SIZE), bool)
    for dy in range(5):
        for dx in range(5):
            core &= inside[dy:dy + SIZE, dx:dx + SIZE]
    return inside[2:-2, 2:-2] & ~core


@pytest.mark.parametrize("patch_radius", PATCHES)
def test_noise_drops_below_a_third(patch_radius):
    raw = relative_rmse(scene()[0]["value"])
    assert raw == pytest.approx(RELATIVE_NOISE, rel=0.05)
    # measured: 0.20 of the raw with 3 × 3 patches, 0.18 with 5 × 5
    assert relative_rmse(denoised(patch_radius)) <= raw / 3


@pytest.mark.parametrize("patch_radius", PATCHES)
def test_shadow_and_chart_borders_keep_their_light(patch_radius):
    x = np.arange(SIZE)[None, :]
    chart = scene()[0]["chart"]
    # the shadow is 10 % of the light, not near 0, so the bound is 3 % of the shadow's own value
    assert abs(region_bias(denoised(patch_radius), (chart == 0) & (x >= SHADOW_COLUMN))) <= 0.03
    for chart_id in range(3):
        assert abs(region_bias(denoised(patch_radius), border_ring(chart_id))) <= 0.03


@pytest.mark.parametrize("patch_radius", PATCHES)
def test_edges_stay_sharp(patch_radius):
    shadow = slice(SHADOW_COLUMN - 10, SHADOW_COLUMN + 11)
    true_width = edge_width(step_profile(scene(), scene()[1], shadow))  # 0.8
    # measured: 0.8 with either patch
    assert edge_width(step_profile(scene(), denoised(patch_radius), shadow)) <= true_width + 1.0
    # the fold's 1.5-standard-deviation step is kept by the normal guide (measured: 0.82 against 0.80 with
    # 3 × 3 patches, 0.81 with 5 × 5)
    true_width = edge_width(step_profile(fold_scene(), fold_scene()[1], FOLD_PROFILE))
    folded = denoise_nlm(**fold_scene()[0], patch_radius=patch_radius)
    assert edge_width(step_profile(fold_scene(), folded, FOLD_PROFILE)) <= true_width + 1.0


def test_the_edge_test_can_fail(monkeypatch):
    # with the patch distance off (strength 100) the shadow's edge blurs (measured: 5 texels wide)
    shadow = slice(SHADOW_COLUMN - 10, SHADOW_COLUMN + 11)
    blurred = denoise_nlm(**scene()[0], strength=100.0)
    true_width = edge_width(step_profile(scene(), scene()[1], shadow))
    assert edge_width(step_profile(scene(), blurred, shadow)) > true_width + 1.0
    # with the normal guide off the fold's edge does (measured: 2.8 texels wide)
    monkeypatch.setattr(denoise_module, "NORMAL_SIGMA", 1e9)
    blurred = denoise_nlm(**fold_scene()[0])
    true_width = edge_width(step_profile(fold_scene(), fold_scene()[1], FOLD_PROFILE))
    assert edge_width(step_profile(fold_scene(), blurred, FOLD_PROFILE)) > true_width + 1.0


@pytest.mark.parametrize("patch_radius", PATCHES)
@pytest.mark.parametrize("poison", [1e6, np.nan])
def test_invalid_texels_are_never_read(poison, patch_radius):
    inputs = dict(scene()[0])
    invalid = ~inputs["valid"]
    for name in ("value", "variance") + (("position_m", "normal", "texel_m") if np.isnan(poison) else ()):
        inputs[name] = inputs[name].copy()
        inputs[name][invalid] = poison
    out = denoise_nlm(**inputs, patch_radius=patch_radius)
    np.testing.assert_array_equal(out, denoised(patch_radius))
    assert not out[invalid].any()


@pytest.mark.parametrize("patch_radius", PATCHES)
@pytest.mark.parametrize("strength", [1.0, 100.0])
def test_light_does_not_cross_charts(strength, patch_radius):
    # charts 1 and 2 touch, chart 2 with 10 times the light. At strength 100 the patch distance is off and only the
    # chart labels keep them apart (merging the two charts' labels then puts 44 % more light into chart 1's rows
    # next to chart 2).
    out = denoise_nlm(**scene()[0], strength=strength, patch_radius=patch_radius)
    chart = scene()[0]["chart"]
    for chart_id in range(3):
        # a chart's mean is uncertain by 0.2 % (≥ 2500 texels): 2 % is 10 standard errors
        assert abs(region_bias(out, chart == chart_id)) <= 0.02, chart_id
    rows = np.arange(SIZE)[:, None]
    reach = denoise_module.SEARCH_RADIUS
    # the ≈ 128 texels of each within the search window of the other: 5 % is 5.6 standard errors of their mean
    assert abs(region_bias(out, (chart == 1) & (rows >= 60 - reach))) <= 0.05
    assert abs(region_bias(out, (chart == 2) & (rows < 60 + reach))) <= 0.05


def test_strength_zero_is_the_identity():
    inputs = scene()[0]
    out = denoise_nlm(**inputs, strength=0.0)
    valid = inputs["valid"]
    np.testing.assert_array_equal(out[valid], inputs["value"][valid])
    assert out.dtype == np.float32 and not out[~valid].any()
