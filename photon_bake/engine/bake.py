"""The bake as a row of named passes: validate → unwrap (with exact texel areas) → lit sides → direct → photons →
final gather (``texel_light``) → normalize → denoise → dilate → stitch (``post``).

``bake(scene, settings)`` runs them synchronously (scripts, the CLI, tests); ``BakeJob`` runs the same function on
a background thread for Blender's modal operator. Tracing and the post-passes happen in worker processes either
way. ``refine(raw, settings)`` runs the post-passes again on a bake's raw maps, which ``BakeResult.raw`` keeps.
"""

from __future__ import annotations

import os
import threading
import time
from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np

from .errors import BakeCancelled
from .lit_side import SIDES_PHOTON_SHARE, LitSides, measure_sides
from .memory import check_memory
from .normalize import normalize
from .object_map import ObjectMap, per_triangle_map
from .plan import TracePlan, TraceRules
from .raw_map import RawMap
from .report import Capped, capped_objects, capped_warning, dark_objects
from .scene import Scene
from .settings import BakeSettings, PostSettings
from .texel_light import measure_light
from .validation import validate, validate_post
from .executor import Executor, open_executor
from .workers import default_worker_count, job_folder


@dataclass(frozen=True)
class Lightmap:
    """One object's baked map. ``uv``: (T, 3, 2) float32 per-corner UVs in [0, 1] in the object's triangle order.
    ``pixels``: (H, W, 3) float32, row 0 = bottom, in the estimator's ``map_unit`` (PHYSICAL: E/π in W/(m²·sr)).
    ``covered``: (H, W) bool texels with surface; ``texel_area_m2``: (H, W) world area per texel; ``valid``: (H, W)
    bool texels whose value was baked (covered, reached by sample points and at least a tenth open), the rest
    filled by dilation; ``open_fraction``: (H, W) float32 share of each texel's surface not buried in other
    geometry (1 where the direct light is not gathered, which is where it is measured). ``direct`` and
    ``indirect``: (H, W, 3) float32 E/π of the gathered passes on the valid texels before dilation, where
    ``gather`` is not NONE (else None): the direct pass's light (with ``gather='FULL'`` all but the world's, which
    the final gather's escaping rays bring) and the rest (the final gather, or the photons), each denoised;
    ``pixels`` holds their sum, dilated and with its seams stitched."""

    name: str
    width: int
    height: int
    uv: np.ndarray
    pixels: np.ndarray
    covered: np.ndarray
    texel_area_m2: np.ndarray
    valid: np.ndarray
    open_fraction: np.ndarray
    direct: np.ndarray | None = None
    indirect: np.ndarray | None = None


@dataclass
class BakeStats:
    """Figures of one bake: photons traced, photon ray segments cast, wall-clock seconds per pass (``seconds``;
    "post": the post-passes of every object), the post-passes' CPU seconds summed over the workers
    (``post_seconds``: "denoise", "dilate", "stitch"), rays per gathering pass (``rays``: "direct" shadow rays,
    "final" gather rays), photon throughput, texels, workers, and ``noise``: the median relative standard error
    of all baked texels before denoising; ``flipped_m2``: the area baked from behind (``lit_side``), m², and
    ``capped``: the objects whose texel density Max Resolution capped; ``cluster``: on a Dask cluster, per kind
    of request ("unwrap", "trace", "direct", "final", "probe", "post"), its "tasks", "bytes_inputs" (the inputs its
    tasks read: plans, arrays, meshes, raw maps), "bytes_sent" (those sent to the workers as bytes), "bytes_received" (partial results), "seconds_total" (wall clock), "work_s" (the tasks' own
    seconds) and "reduce_s" (the client's seconds on their results), summed (empty for the local pool)."""

    photons: int = 0
    ray_segments: int = 0
    seconds: dict = field(default_factory=dict)
    post_seconds: dict = field(default_factory=dict)
    rays: dict = field(default_factory=dict)
    photons_per_second: float = 0.0
    texels: int = 0
    workers: int = 0
    noise: float = 0.0
    flipped_m2: float = 0.0
    capped: tuple[Capped, ...] = ()
    cluster: dict = field(default_factory=dict)


@dataclass(frozen=True)
class BakeResult:
    """The baked maps, the figures of the bake, what the user should know about the result (``warnings``, one
    line each), and each map's raw bake (``raw``, in the order of ``lightmaps``), which ``refine`` reads."""

    lightmaps: list[Lightmap]
    stats: BakeStats
    warnings: tuple[str, ...] = ()
    raw: tuple[RawMap, ...] = ()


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
    """Maps pass-local progress onto one 0–1 bar and checks for cancellation between steps. ``spans``: each
    pass's share of the bar, in the order they run."""

    def __init__(self, callback, cancel, spans: dict[str, float]):
        self.callback = callback
        self.cancel = cancel or (lambda: False)
        total = sum(spans.values())
        self.spans = {name: share / total for name, share in spans.items()}
        self.at = 0.0

    def report(self, fraction: float, message: str) -> None:
        if self.cancel():
            raise BakeCancelled("bake cancelled")
        if self.callback is not None:
            self.callback(float(fraction), message)

    def stage(self, name: str, label: str) -> Callable[[int, int], None]:
        """The progress callback ``report(done, total)`` of the pass ``name``, which starts where the last ended."""
        begin = self.at
        span = self.spans.get(name, 0.0)
        self.at += span

        def report(done: int, total: int) -> None:
            self.report(begin + span * done / max(total, 1), f"{label}: {done:,} / {total:,}")
        return report


def _spans(settings: BakeSettings) -> dict[str, float]:
    """Each pass's share of the progress bar, from what it costs at the defaults."""
    if settings.gathers_final:
        spans = {"unwrap": 0.1, "sides": 0.05, "direct": 0.12, "edges": 0.03, "photons": 0.15, "final": 0.45,
                 "post": 0.1}
    elif settings.gathers_direct:
        spans = {"unwrap": 0.1, "sides": 0.15, "direct": 0.15, "edges": 0.05, "photons": 0.45, "post": 0.1}
    else:
        spans = {"unwrap": 0.1, "sides": 0.4, "photons": 0.4, "post": 0.1}
    if settings.lit_side != "AUTO":
        del spans["sides"]
    return spans


def bake(scene: Scene, settings: BakeSettings, progress: Callable[[float, str], None] | None = None,
         cancel: Callable[[], bool] | None = None) -> BakeResult:
    """Bake lightmaps for every object of ``scene`` with ``bake=True``.

    ``progress(fraction, message)`` is called along the way; when ``cancel()`` returns True the bake stops and
    raises ``BakeCancelled``. Bad input raises ``BakeError``."""
    validate(scene, settings)
    bar = _Progress(progress, cancel, _spans(settings))
    seconds, post_seconds, rays = {}, {}, {}
    baked = [i for i, o in enumerate(scene.objects) if o.bake]
    with job_folder() as job_dir:
        if settings.scheduler:
            bar.report(0.0, f"Connecting to the cluster at {settings.scheduler}")
        with open_executor(settings.scheduler, settings.workers or default_worker_count(), job_dir) as executor:
            workers = executor.workers
            bar.report(0.0, "Unwrapping")
            maps = _unwrap(scene, settings, baked, executor, bar, seconds)
            texels = sum(maps[i].grid.width * maps[i].grid.height for i in baked)
            rules = TraceRules.from_settings(settings)
            sides = _lit_sides(scene, settings, rules, baked, executor, bar, seconds)
            plan = TracePlan.build(scene, [maps.get(i) for i in range(len(scene.objects))], rules, sides.flipped)
            light = measure_light(scene, settings, maps, plan, executor, bar.stage, bar.cancel, seconds, rays)
            start = time.perf_counter()
            bar.report(bar.at, "Normalizing")
            raw = normalize(scene, settings, maps, light, plan.texel_count)
            seconds["normalize"] = time.perf_counter() - start
            photons, segments = light.photons.photons, light.photons.segments
            del light, plan
            lightmaps = _post_process(raw, settings.post, executor, job_dir, bar, seconds, post_seconds)
            cluster = executor.figures
    bar.report(1.0, "Done")
    stats = BakeStats(photons=photons, ray_segments=segments, seconds=seconds, post_seconds=post_seconds, rays=rays,
                      photons_per_second=photons / max(seconds["photons"], 1e-9), texels=texels, workers=workers,
                      noise=_pooled_noise(raw), flipped_m2=float(sides.flipped_m2.sum()),
                      capped=capped_objects([scene.objects[i] for i in baked], [maps[i].atlas for i in baked],
                                            settings.texels_per_unit, settings.max_resolution),
                      cluster=cluster)
    warnings = (*sides.warning(scene), *capped_warning(stats.capped, settings.texels_per_unit,
                                                       settings.max_resolution),
                *dark_objects(lightmaps, settings.lit_side, sides.undecided(scene)))
    return BakeResult(lightmaps, stats, warnings, tuple(raw))


def _unwrap(scene: Scene, settings: BakeSettings, baked: list[int], executor: Executor, bar: _Progress,
            seconds: dict) -> dict[int, ObjectMap]:
    """The unwrap pass: one xatlas atlas per baked object and the exact world area of every texel (workers); with
    the final gather also a one-texel-per-triangle map of every other object, whose light its rays find there.
    Checks that the maps fit in memory."""
    start = time.perf_counter()
    maps = dict(zip(baked, executor.unwrap(_unwrap_objects(scene, baked), settings.unwrap,
                                           bar.stage("unwrap", "Unwrapped objects"), bar.cancel)))
    seconds["unwrap"] = time.perf_counter() - start
    if settings.gathers_final:
        for i, obj in enumerate(scene.objects):
            maps.setdefault(i, per_triangle_map(obj.triangle_areas()))
    check_memory(sum(m.grid.width * m.grid.height for m in maps.values()), executor.local_processes,
                 _largest(scene, maps),
                 gathered=settings.gathers_direct)
    return maps


def _lit_sides(scene: Scene, settings: BakeSettings, rules: TraceRules, baked: list[int], executor: Executor,
               bar: _Progress, seconds: dict) -> LitSides:
    """The lit sides pass (``lit_side``): with ``AUTO`` which faces are baked from behind, from the photons of
    the photon pass; with ``FRONT`` none."""
    if settings.lit_side != "AUTO":
        return LitSides.front(scene)
    start = time.perf_counter()
    sides = measure_sides(scene, rules, max(1, settings.photons // SIDES_PHOTON_SHARE), baked, executor,
                          bar.stage("sides", "Lit sides: photons"), bar.cancel)
    seconds["sides"] = time.perf_counter() - start
    return sides


def _post_process(raw: list[RawMap | str], settings: PostSettings, executor: Executor, job_dir: str,
                  bar: _Progress, seconds: dict, post_seconds: dict) -> list[Lightmap]:
    """The post-passes (``post.finish``: denoise → dilate → stitch) of every raw map (a ``RawMap``, written to
    the job folder for the workers, or the path of one's file, which only the workers read), one object per task
    in the ``executor``'s workers; stores their wall-clock seconds as ``seconds["post"]`` and each pass's CPU seconds in
    ``post_seconds``."""
    start = time.perf_counter()
    jobs = []
    for k, r in enumerate(raw):
        if isinstance(r, RawMap):
            path = os.path.join(job_dir, f"raw_{k}.npz")
            r.save(path)
        else:
            path = r
        jobs.append((path, os.path.join(job_dir, f"finished_{k}.npz")))
    sizes = [os.path.getsize(path) for path, _ in jobs]  # the work grows with the texels, as the file does
    post_seconds.update(executor.post(jobs, sizes, settings, bar.stage("post", "Denoised and stitched objects"),
                                      bar.cancel))
    lightmaps = []
    for _, finished in jobs:
        with np.load(finished, allow_pickle=False) as d:
            direct = d["direct"] if "direct" in d else None
            lightmaps.append(Lightmap(str(d["name"]), int(d["width"]), int(d["height"]), d["uv"], d["pixels"],
                                      d["covered"], d["texel_area_m2"], d["valid"], d["open_fraction"], direct,
                                      None if direct is None else d["indirect"]))
    seconds["post"] = time.perf_counter() - start
    return lightmaps


def _pooled_noise(raw: list[RawMap]) -> float:
    """The median relative standard error over every raw map's valid texels (``RawMap.relative_errors``)."""
    errors = [r.relative_errors() for r in raw]
    errors = np.concatenate(errors) if errors else np.zeros(0)
    return float(np.median(errors)) if len(errors) else 0.0


def refine(raw: list[RawMap | str], settings: PostSettings, workers: int = 0,
           progress: Callable[[float, str], None] | None = None,
           cancel: Callable[[], bool] | None = None, scheduler: str = "") -> BakeResult:
    """Run the post-passes (denoise → dilate → stitch) of ``settings`` again on a bake's raw maps (``RawMap``
    records, or the paths of their files, which the workers read), tracing nothing: the same maps as a bake with
    those settings and the bake's seed, in this computer's ``workers`` processes (0: one per core) or on the
    cluster at ``scheduler`` (``executor.open_executor``). The raw maps, their noise and the warnings are the bake's: the result
    holds none of them (``raw`` and ``warnings`` empty, ``stats.noise`` 0)."""
    validate_post(settings)
    bar = _Progress(progress, cancel, {"post": 1.0})
    seconds, post_seconds = {}, {}
    with job_folder() as job_dir:
        with open_executor(scheduler, workers or default_worker_count(), job_dir) as executor:
            workers = executor.workers
            lightmaps = _post_process(raw, settings, executor, job_dir, bar, seconds, post_seconds)
    bar.report(1.0, "Done")
    texels = sum(lm.width * lm.height for lm in lightmaps)
    stats = BakeStats(seconds=seconds, post_seconds=post_seconds, texels=texels, workers=workers)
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
