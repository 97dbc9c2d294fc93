"""The Cornell quality part's budget run (``benchmarks/bench.py``): the samples it picks fill the wall-time budget
at the least predicted noise."""

import pathlib
import sys
from types import SimpleNamespace

import pytest

sys.path[:0] = [str(pathlib.Path(__file__).resolve().parents[1] / d) for d in ("benchmarks", "tools")]

import bench  # noqa: E402
from photon_bake.engine.gather import FINAL_RAYS_PER_POINT  # noqa: E402
from photon_bake.engine.settings import BakeSettings  # noqa: E402

BASE = BakeSettings(direct_samples=32, gather_samples=128)
RUN = SimpleNamespace(stats=SimpleNamespace(seconds={"unwrap": 0.3, "direct": 2.8, "photons": 0.9, "final": 2.2}))
SPLIT = {"direct": 0.022, "indirect": 0.029}
WALL_S = 6.4  # 1.4 s beside the two gathering passes


def seconds(settings: BakeSettings) -> float:
    """The wall time the model behind ``budget_samples`` expects: passes linear in their samples."""
    return (WALL_S - 5.0 + 2.8 * settings.direct_samples / 32 + 2.2 * settings.gather_samples / 128)


def noise(settings: BakeSettings) -> float:
    return sum(v ** 2 for v in bench.scaled_split(SPLIT, BASE, settings).values()) ** 0.5


def test_budget_samples_fill_the_budget_at_the_least_noise():
    budget = bench.budget_samples(BASE, RUN, WALL_S, SPLIT, 19.0)
    assert budget.gather_samples % FINAL_RAYS_PER_POINT == 0
    # rounding moves the time by at most half a sample of each pass
    assert seconds(budget) == pytest.approx(19.0, abs=0.5 * 2.8 / 32 + 0.5 * 4 * 2.2 / 128)
    for shift in (-0.2, 0.2):  # moving time between the passes (same total) only adds noise
        moved = BakeSettings(direct_samples=round(budget.direct_samples * (1 + shift)),
                             gather_samples=round(budget.gather_samples
                                                  - budget.direct_samples * shift * (2.8 / 32) / (2.2 / 128)))
        assert seconds(moved) == pytest.approx(seconds(budget), abs=0.1)
        assert noise(moved) > noise(budget)


def test_scaled_split_falls_as_one_over_the_root_of_the_samples():
    split = bench.scaled_split(SPLIT, BASE, BakeSettings(direct_samples=128, gather_samples=128 * 9))
    assert split == pytest.approx({"direct": 0.011, "indirect": 0.029 / 3})
