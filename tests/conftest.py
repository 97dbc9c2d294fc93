"""Fixtures of the engine tests: the one seed every random draw and bake comes from, and independent random
streams derived from it.

What a test module needs while it is imported (``MATERIAL``, ``planar_uv``, the meshes, ``normal_bound``) is in
``analytic_scenes``: a test module cannot ``import conftest`` by name, since pytest may have put
``tests/bpy_module``'s conftest under that name.
"""

from __future__ import annotations

import numpy as np
import pytest

from analytic_scenes import SEED


def _generator(*key: int) -> np.random.Generator:
    return np.random.Generator(np.random.SFC64(np.random.SeedSequence(SEED, spawn_key=key)))


@pytest.fixture
def seed() -> int:
    """The seed of a test's bakes and traces (``BakeSettings(seed=seed)``; batch i then draws from the engine's
    stream (seed, i))."""
    return SEED


@pytest.fixture
def rng() -> np.random.Generator:
    """A random generator from ``SEED``, independent of the engine's streams (seed, i) (it is keyed by numpy's
    ``SeedSequence``, which the engine does not use)."""
    return _generator(0)


@pytest.fixture
def streams():
    """``streams(k)``: k independent generators from ``SEED`` (``SeedSequence`` spawn keys (1, 0) … (1, k − 1))."""
    return lambda count: [_generator(1, i) for i in range(count)]
