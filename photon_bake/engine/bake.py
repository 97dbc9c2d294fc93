"""The bake as a row of named passes: validate → unwrap (with exact texel areas) → trace → normalize → dilate.

``bake(scene, settings)`` runs them synchronously (scripts, the CLI, tests); ``BakeJob`` runs the same function on
a background thread for Blender's modal operator. Tracing happens in worker processes either way.
"""

from __future__ import annotations

import tempfile
import threading
import time
from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np

from .dilate import dilate
from .errors import BakeCancelled
from .estimators import estimator
from .memory import check_memory
from .object_map import ObjectMap
from .plan import TracePlan, TraceRules
from .scene import Scene
from .settings import BakeSettings
from .validation import validate
from .workers import default_worker_count, job_folder_parent, trace_in_workers, unwrap_in_workers


@dataclass(frozen=True)
class Lightmap:
    """One object's baked map. ``uv``: (T, 3, 2) float32 per-corner UVs in [0, 1] in the object's triangle order.
    ``pixels``: (H, W, 3) float32, row 0 = bottom, in the estimator's ``map_unit`` (PHYSICAL: E/π in W/(m²·sr)).
    ``covered``: (H, W) bool texels with surface; ``texel_area_m2``: (H, W) world area per texel."""

    name: str
    width: int
    height: int
    uv: np.ndarray
    pixels: np.ndarray
    covered: np.ndarray
    texel_area_m2: np.ndarray


@dataclass
class BakeStats:
    """Figures of one bake: photons traced, ray segments cast, seconds per pass, throughput, texels, workers."""

    photons: int = 0
    ray_segments: int = 0
    seconds: dict = field(default_factory=dict)
    photons_per_second: float = 0.0
    texels: int = 0
    workers: int = 0


@dataclass(frozen=True)
class BakeResult:
    lightmaps: list[Lightmap]
    stats: BakeStats


def _unwrap_objects(scene: Scene, baked: list[int]) -> list:
    """The baked objects for the unwrap pass, ``unwrap_like`` renumbered to positions in that list."""
    position = {i: k for k, i in enumerate(baked)}
    out = []
    for i in baked:
        obj = scene.objects[i]
        like = obj.unwrap_like if obj.lightmap_uv is None else None
        out.append(replace(obj, unwrap_like=None if like is None else position[like]))
    return out


def _largest(scene: Scene, maps: dict[int, ObjectMap]) -> str:
    i = max(maps, key=lambda k: maps[k].grid.width * maps[k].grid.height)
    return f"object '{scene.objects[i].name}' at {maps[i].grid.width}×{maps[i].grid.height} texels"


class _Progress:
    """Maps pass-local progress onto one 0–1 bar and checks for cancellation between steps."""

    def __init__(self, callback, cancel):
        self.callback = callback
        self.cancel = cancel or (lambda: False)

    def report(self, fraction: float, message: str) -> None:
        if self.cancel():
            raise BakeCancelled("bake cancelled")
        if self.callback is not None:
            self.callback(float(fraction), message)


def bake(scene: Scene, settings: BakeSettings, progress: Callable[[float, str], None] | None = None,
         cancel: Callable[[], bool] | None = None) -> BakeResult:
    """Bake lightmaps for every object of ``scene`` with ``bake=True``.

    ``progress(fraction, message)`` is called along the way; when ``cancel()`` returns True the bake stops and
    raises ``BakeCancelled``. Bad input raises ``BakeError``."""
    validate(scene, settings)
    bar = _Progress(progress, cancel)
    workers = settings.workers or default_worker_count()
    method = estimator(settings.method, settings.survival)
    seconds = {}

    baked = [i for i, o in enumerate(scene.objects) if o.bake]
    with tempfile.TemporaryDirectory(prefix="photon_bake_job_", dir=job_folder_parent()) as job_dir:
        # -- unwrap: one xatlas atlas per baked object and the exact world area of every texel (workers) ------
        start = time.perf_counter()
        bar.report(0.0, "Unwrapping")

        def unwrapped(done: int, total: int) -> None:
            bar.report(0.1 * done / total, f"Unwrapped {done} of {total} objects")

        maps = dict(zip(baked, unwrap_in_workers(_unwrap_objects(scene, baked), settings.unwrap, workers, job_dir,
                                                 unwrapped, bar.cancel)))
        seconds["unwrap"] = time.perf_counter() - start
        texels = sum(m.grid.width * m.grid.height for m in maps.values())
        check_memory(texels, workers, _largest(scene, maps))

        # -- trace: photons in worker processes -------------------------------------------------------------
        start = time.perf_counter()
        plan = TracePlan.build(scene, [maps.get(i) for i in range(len(scene.objects))],
                               TraceRules.from_settings(settings))
        bar.report(0.1, "Tracing photons")

        def traced(done: int, total: int) -> None:
            bar.report(0.1 + 0.85 * done / total, f"Tracing photons: {done:,} / {total:,}")

        tally = trace_in_workers(plan, settings.photons, workers, job_dir, traced, bar.cancel)
        seconds["trace"] = time.perf_counter() - start

    # -- normalize: summed deposits → the estimator's map values -------------------------------------------------
    start = time.perf_counter()
    bar.report(0.95, "Normalizing")
    fluxes, first = [], 0
    for i in baked:
        size = maps[i].grid.width * maps[i].grid.height
        fluxes.append(tally.flux[first:first + size])
        first += size
    values = method.lightmaps(fluxes, [maps[i].grid.area_m2 for i in baked], tally.photons)
    seconds["normalize"] = time.perf_counter() - start

    # -- dilate: fill chart padding so bilinear lookups never see black ------------------------------------------
    start = time.perf_counter()
    bar.report(0.98, "Dilating")
    lightmaps = []
    for i, value in zip(baked, values):
        atlas, grid = maps[i].atlas, maps[i].grid
        pixels = dilate(value, grid.covered, max(settings.padding, 1))
        lightmaps.append(Lightmap(scene.objects[i].name, grid.width, grid.height, atlas.uv, pixels,
                                  grid.covered, grid.area_m2))
    seconds["dilate"] = time.perf_counter() - start
    bar.report(1.0, "Done")

    stats = BakeStats(photons=tally.photons, ray_segments=tally.segments, seconds=seconds,
                      photons_per_second=tally.photons / max(seconds["trace"], 1e-9), texels=texels,
                      workers=min(workers, max(1, -(-settings.photons // settings.batch_photons))))
    return BakeResult(lightmaps, stats)


class BakeJob:
    """``bake`` on a background thread, for a caller that must keep its own loop running (Blender's UI).

    Read ``fraction`` and ``message`` at any time; ``done`` turns True when it ends; ``result()`` then returns the
    ``BakeResult`` or raises what the bake raised. ``cancel()`` stops the workers promptly."""

    def __init__(self, scene: Scene, settings: BakeSettings):
        self.scene = scene
        self.settings = settings
        self.fraction = 0.0
        self.message = "Starting"
        self._cancelled = threading.Event()
        self._result: BakeResult | None = None
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="photon_bake", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def _progress(self, fraction: float, message: str) -> None:
        self.fraction, self.message = fraction, message

    def _run(self) -> None:
        try:
            self._result = bake(self.scene, self.settings, self._progress, self._cancelled.is_set)
        except BaseException as error:  # handed to the caller's thread by result()
            self._error = error

    @property
    def done(self) -> bool:
        return self._thread.ident is not None and not self._thread.is_alive()

    def cancel(self) -> None:
        """Ask the bake to stop; ``result()`` will raise ``BakeCancelled``."""
        self._cancelled.set()

    def result(self, timeout: float | None = None) -> BakeResult:
        self._thread.join(timeout)
        if self._error is not None:
            raise self._error
        if self._result is None:
            raise BakeCancelled("bake did not finish")
        return self._result
