"""The bake as a row of named passes: validate → unwrap (with exact texel areas) → trace → normalize → dilate.

``bake(scene, settings)`` runs them synchronously (scripts, the CLI, tests); ``BakeJob`` runs the same function on
a background thread for Blender's modal operator. Tracing happens in worker processes either way.
"""

from __future__ import annotations

import os
import tempfile
import threading
import time
from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np

from .dilate import dilate
from .errors import BakeCancelled, BakeError
from .lights import LightSources
from .normalize import paper_lightmaps, physical_lightmaps
from .scene import Scene
from .tracer import METHODS, SURVIVAL_RULES, TracePlan, TraceRules
from .workers import default_worker_count, job_folder_parent, layout_in_workers, trace_in_workers

# float64 flux per worker and for the merge, areas, coverage, output and dilation copies: bytes per texel
_BYTES_PER_TEXEL = 24 * 3 + 8 + 1 + 12 * 3
MAX_RESOLUTION_LIMIT = 16384


@dataclass
class BakeSettings:
    """What to bake and how. Units: ``texels_per_metre`` texels per metre of surface; ``max_resolution`` and
    ``padding_texels`` texels."""

    photons: int = 2_000_000
    seed: int = 0
    workers: int = 0  # 0: all cores
    texels_per_metre: float = 20.0
    max_resolution: int = 1024
    method: str = "PHYSICAL"  # or "PAPER"
    max_bounces: int = 64
    survival: str = "AUTO"  # roulette rule: "MAX" or "MEAN" of the photon's colour; AUTO: MAX, or MEAN for PAPER
    padding_texels: int = 2
    batch_photons: int = 262144


@dataclass
class Lightmap:
    """One object's baked map. ``uv``: (T, 3, 2) float32 per-corner UVs in [0, 1] in the object's triangle order.
    ``pixels``: (H, W, 3) float32, row 0 = bottom; PHYSICAL: E/π in W/(m²·sr), PAPER: normalized to 1.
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


@dataclass
class BakeResult:
    lightmaps: list[Lightmap]
    stats: BakeStats


def validate(scene: Scene, settings: BakeSettings) -> None:
    """Raise ``BakeError`` with a specific message for input the bake cannot handle."""
    if settings.method not in METHODS:
        raise BakeError(f"Unknown method {settings.method!r}: use one of {', '.join(METHODS)}.")
    if settings.survival not in SURVIVAL_RULES:
        raise BakeError(f"Unknown survival rule {settings.survival!r}: use one of {', '.join(SURVIVAL_RULES)}.")
    if settings.photons < 1:
        raise BakeError("The photon count must be at least 1.")
    if not 4 <= settings.max_resolution <= MAX_RESOLUTION_LIMIT:
        raise BakeError(f"Maximum resolution {settings.max_resolution} is outside 4–{MAX_RESOLUTION_LIMIT}.")
    if not settings.texels_per_metre > 0:
        raise BakeError("Texels per metre must be positive.")
    if not scene.objects:
        raise BakeError("There are no mesh objects to bake.")
    if not any(o.bake for o in scene.objects):
        raise BakeError("No object is included in the bake: include at least one mesh.")
    for obj in scene.objects:
        if len(obj.triangles) == 0:
            raise BakeError(f"Object '{obj.name}' has no faces: remove it from the bake or give it geometry.")
        if not np.isfinite(obj.positions).all():
            raise BakeError(f"Object '{obj.name}' has vertices with NaN or infinite coordinates: fix or delete them.")
        if obj.triangles.min() < 0 or obj.triangles.max() >= len(obj.positions):
            raise BakeError(f"Object '{obj.name}' has triangles that index missing vertices.")
        if not (np.isfinite(obj.albedo).all() and np.isfinite(obj.emission).all()):
            raise BakeError(f"Object '{obj.name}' has a material with NaN or infinite colour values.")
        if obj.bake and obj.resolution > MAX_RESOLUTION_LIMIT:
            raise BakeError(f"Object '{obj.name}': resolution {obj.resolution} exceeds {MAX_RESOLUTION_LIMIT}; "
                            "choose a smaller lightmap resolution.")
        if obj.unwrap_like is not None:
            other = scene.objects[obj.unwrap_like] if 0 <= obj.unwrap_like < len(scene.objects) else None
            if (other is None or other is obj or not other.bake or other.unwrap_like is not None
                    or len(other.triangles) != len(obj.triangles)):
                raise BakeError(f"Object '{obj.name}' is to reuse the unwrap of object {obj.unwrap_like}, which is "
                                "not a baked object with the same triangles that unwraps on its own.")
        if obj.bake and obj.triangle_areas().sum() <= 0:
            raise BakeError(f"Object '{obj.name}' has zero surface area: every face is degenerate.")
    try:
        LightSources.from_scene(scene).emitters(1e-6)
    except ValueError:
        raise BakeError("The scene emits no light: add a light, an emissive material or a world colour.") from None


def _layout_objects(scene: Scene, baked: list[int]) -> list:
    """The baked objects for the layout pass, ``unwrap_like`` renumbered to positions in that list."""
    position = {i: k for k, i in enumerate(baked)}
    out = []
    for i in baked:
        obj = scene.objects[i]
        like = obj.unwrap_like if obj.lightmap_uv is None else None
        out.append(replace(obj, unwrap_like=None if like is None else position[like]))
    return out


def available_memory_bytes() -> int | None:
    """Memory the bake can still use: Linux's MemAvailable (free memory plus reclaimable caches), else the free
    physical pages; None where neither is known."""
    try:
        with open("/proc/meminfo") as meminfo:
            for line in meminfo:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def _check_memory(texels: int, workers: int) -> None:
    need = texels * (_BYTES_PER_TEXEL + 24 * workers)
    available = available_memory_bytes()
    if available is not None and need > 0.8 * available:
        raise BakeError(f"The lightmaps need {texels:,} texels (about {need / 2**30:.1f} GiB), more memory than is "
                        f"free ({available / 2**30:.1f} GiB): lower texels per metre or the maximum resolution.")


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
    seconds = {}

    baked = [i for i, o in enumerate(scene.objects) if o.bake]
    with tempfile.TemporaryDirectory(prefix="photon_bake_job_", dir=job_folder_parent()) as job_dir:
        # -- unwrap: one xatlas atlas per baked object and the exact world area of every texel (workers) ------
        start = time.perf_counter()
        bar.report(0.0, "Unwrapping")

        def laid_out(done: int, total: int) -> None:
            bar.report(0.1 * done / total, f"Unwrapped {done} of {total} objects")

        options = {"texels_per_metre": settings.texels_per_metre, "max_resolution": settings.max_resolution,
                   "padding_texels": settings.padding_texels}
        layouts = layout_in_workers(_layout_objects(scene, baked), options, workers, job_dir, laid_out,
                                    bar.cancel)
        atlases = {i: atlas for i, (atlas, _) in zip(baked, layouts)}
        grids = {i: grid for i, (_, grid) in zip(baked, layouts)}
        seconds["unwrap"] = time.perf_counter() - start
        texels = sum(a.width * a.height for a in atlases.values())
        _check_memory(texels, workers)

        # -- trace: photons in worker processes -------------------------------------------------------------
        start = time.perf_counter()
        rules = TraceRules(settings.method, settings.survival, settings.max_bounces, settings.seed,
                           settings.batch_photons)
        plan = TracePlan.build(scene, [(atlases[i], grids[i]) if i in grids else None
                                       for i in range(len(scene.objects))], rules)
        bar.report(0.1, "Tracing photons")

        def traced(done: int, total: int) -> None:
            bar.report(0.1 + 0.85 * done / total, f"Tracing photons: {done:,} / {total:,}")

        tally = trace_in_workers(plan, settings.photons, workers, job_dir, traced, bar.cancel)
        seconds["trace"] = time.perf_counter() - start

    # -- normalize: flux → E/π (physical) or the paper's per-channel scaling ------------------------------------
    start = time.perf_counter()
    bar.report(0.95, "Normalizing")
    fluxes, offset = [], 0
    for i in baked:
        size = grids[i].width * grids[i].height
        fluxes.append(tally.flux[offset:offset + size])
        offset += size
    areas = [grids[i].area_m2 for i in baked]
    if settings.method == "PAPER":
        values = paper_lightmaps(fluxes, areas)
    else:
        values = physical_lightmaps(fluxes, areas, tally.photons)
    seconds["normalize"] = time.perf_counter() - start

    # -- dilate: fill chart padding so bilinear lookups never see black ------------------------------------------
    start = time.perf_counter()
    bar.report(0.98, "Dilating")
    lightmaps = []
    for i, value in zip(baked, values):
        grid = grids[i]
        pixels = dilate(value, grid.covered, max(settings.padding_texels, 1))
        lightmaps.append(Lightmap(scene.objects[i].name, grid.width, grid.height, atlases[i].uv, pixels,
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
