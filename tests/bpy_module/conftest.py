"""Fixtures for the bpy-module tests of the Blender glue (``photon_bake.blender``): the add-on, an empty scene
with small settings, and a seeded random generator. Shared helpers (scene builders, snapshots, hand-made
results) are in ``pb_scenes.py`` and ``pb_helpers.py``.

``BLENDER_USER_RESOURCES`` is pointed at a temporary folder before ``bpy`` is imported, so the tests never touch
the user's Blender configuration. The add-on is enabled from the repository with ``addon_utils.enable`` and the
data is reset with ``read_homefile(use_empty=True)`` (``read_factory_settings`` would disable add-ons).
"""

from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path

os.environ.setdefault("BLENDER_USER_RESOURCES", tempfile.mkdtemp(prefix="photon_bake_user_"))

import pytest  # noqa: E402

bpy = pytest.importorskip("bpy")
import addon_utils  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

SEED = 20251217
"""The one seed of the tests' random inputs."""


@pytest.fixture
def rng():
    """A seeded generator, fresh for every test, so each test's random inputs are the same on every run."""
    import numpy as np

    return np.random.default_rng(SEED)


@pytest.fixture(scope="session")
def addon():
    """Enable the add-on from the repository once per session."""
    mod = addon_utils.enable("photon_bake", default_set=True, handle_error=None)
    assert mod is not None, "photon_bake could not be enabled"
    yield mod
    addon_utils.disable("photon_bake", default_set=True)


@pytest.fixture
def empty(addon):
    """An empty scene with the add-on enabled; settings set small enough for 2-core CI."""
    bpy.ops.wm.read_homefile(use_empty=True)
    s = bpy.context.scene.photon_bake
    s.photons = 50_000
    s.workers = 1
    s.texels_per_unit = 8.0
    s.max_resolution = 64
    yield bpy.context.scene
    bpy.ops.wm.read_homefile(use_empty=True)
