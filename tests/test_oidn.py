"""The optional OIDN denoiser: it removes noise, never reads invalid texels, keeps charts' light apart, fills each
chart's gutter from that chart, and says how to install pyoidn when it is missing.

The tests that run OIDN skip where pyoidn is not installed (``pip install -r requirements/oidn.txt``); each OIDN
call here is on a 128² map with one thread (about 0.1 s).
"""

from __future__ import annotations

import sys

import numpy as np
import pytest

from photon_bake.engine.dilate import dilate
from photon_bake.engine.errors import BakeError
from photon_bake.engine.post.oidn import denoise_oidn, fill_from_charts, oidn_available

needs_pyoidn = pytest.mark.skipif(not oidn_available(),
                                  reason="the module pyoidn is not installed (pip install -r requirements/oidn.txt)")

SIZE = 128
# relative standard deviation of the noise added to the true values: raw maps have a relative RMSE of about this
NOISE = 0.25


def one_chart() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A smooth true map (a soft light spot on a dimmer floor, tinted), one chart with a gutter and holes of
    untrusted texels inside: (truth (H, W, 3), valid (H, W), chart (H, W))."""
    y, x = np.mgrid[:SIZE, :SIZE] / SIZE
    spot = 0.2 + 1.5 * np.exp(-((x - 0.4) ** 2 + (y - 0.6) ** 2) / 0.05)
    truth = spot[..., None] * np.array([1.0, 0.8, 0.6])
    chart = np.full((SIZE, SIZE), -1)
    chart[8:120, 10:118] = 0
    valid = chart == 0
    valid[40:44, 30:90] = False  # a covered strip without trusted values
    return truth, valid, chart


def noisy(truth: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    return (truth * (1 + NOISE * rng.standard_normal(truth.shape))).astype(np.float32)


def relative_rmse(values: np.ndarray, truth: np.ndarray, where: np.ndarray) -> float:
    return float(np.sqrt(np.mean(((values - truth) / truth)[where] ** 2)))


@needs_pyoidn
def test_removes_at_least_half_the_noise(rng):
    truth, valid, chart = one_chart()
    raw = noisy(truth, rng)
    out = denoise_oidn(raw, valid, chart)
    assert out.shape == raw.shape and out.dtype == np.float32
    assert relative_rmse(raw, truth, valid) == pytest.approx(NOISE, rel=0.05)
    assert relative_rmse(out, truth, valid) <= NOISE / 2  # measured: about NOISE / 7
    assert (out[~valid] == 0).all()


@needs_pyoidn
def test_invalid_texels_do_not_reach_the_result(rng):
    truth, valid, chart = one_chart()
    raw = noisy(truth, rng)
    raw[~valid] = 0.0
    poisoned = raw.copy()
    poisoned[~valid] = 1e6
    np.testing.assert_array_equal(denoise_oidn(poisoned, valid, chart), denoise_oidn(raw, valid, chart))


@needs_pyoidn
def test_charts_keep_their_own_light(rng):
    # a bright chart and one ten times darker, 2 texels apart; the dark one's 4 columns facing the bright one are
    # covered but untrusted, so a fill that ignored charts would give them the bright chart's values
    chart = np.full((SIZE, SIZE), -1)
    chart[8:120, 8:62] = 0
    chart[8:120, 64:120] = 1
    valid = chart >= 0
    valid[:, 64:68] = False
    level = {0: 1.0, 1: 0.1}
    truth = np.ones((SIZE, SIZE, 3))
    for c, light in level.items():
        truth[chart == c] = light
    out = denoise_oidn(noisy(truth, rng), valid, chart)
    # the valid texels with an invalid 8-neighbour: an unfilled (black) gutter darkens them by 6-11 %
    around = np.pad(~valid, 1, constant_values=True)
    edge = valid & np.any([around[1 + dy:SIZE + 1 + dy, 1 + dx:SIZE + 1 + dx]
                           for dy in (-1, 0, 1) for dx in (-1, 0, 1)], axis=0)
    for c, light in level.items():
        np.testing.assert_allclose(out[(chart == c) & valid].mean(axis=0), light, rtol=0.02)  # measured: ≤ 1 %
        np.testing.assert_allclose(out[(chart == c) & edge].mean(axis=0), light, rtol=0.05)  # measured: ≤ 3 %


def test_each_chart_is_filled_from_its_own_texels():
    chart = np.full((12, 16), -1)
    chart[2:10, 1:7] = 0
    chart[2:10, 9:15] = 1
    chart[0, 0] = 2  # a chart without a single valid texel
    valid = chart >= 0
    valid[:, 9:12] = False  # chart 1's side facing chart 0: nearer chart 0's valid texels than its own
    valid[0, 0] = False
    value = np.full((12, 16, 3), np.nan, np.float32)  # invalid texels must never be read
    value[chart == 0] = 1.0
    value[chart == 1] = 5.0
    value[~valid] = np.nan
    out = fill_from_charts(value, valid, chart)
    assert out.dtype == np.float32 and np.isfinite(out).all()
    assert (out[chart == 0] == 1.0).all() and (out[chart == 1] == 5.0).all()
    # the gap between them holds one chart's value or, where both arrive at once, their mean
    assert set(np.unique(out[2:10, 7:9])) <= {1.0, 3.0, 5.0}
    assert out[0, 0, 0] == 1.0  # the chart with no valid texel takes its nearest neighbour's


def test_one_chart_fills_as_dilation_does(rng):
    valid = rng.random((30, 40)) < 0.02
    value = rng.random((30, 40, 3)).astype(np.float32)
    expected = dilate(value, valid, 30 + 40)
    for label in (0, -1):
        np.testing.assert_array_equal(fill_from_charts(value, valid, np.full((30, 40), label)), expected)


@pytest.fixture
def without_pyoidn(monkeypatch):
    """pyoidn made unimportable (a ``None`` in ``sys.modules`` makes ``import`` fail), the cached check redone."""
    monkeypatch.setitem(sys.modules, "pyoidn", None)
    oidn_available.cache_clear()
    yield
    oidn_available.cache_clear()


def test_missing_pyoidn_says_how_to_install_it(without_pyoidn):
    assert not oidn_available()
    truth, valid, chart = one_chart()
    with pytest.raises(BakeError) as raised:
        denoise_oidn(truth, valid, chart)
    message = str(raised.value)
    assert "pyoidn is not installed" in message
    assert '-m pip install pyoidn' in message and "sys.executable" in message
    assert "NLM" in message
