"""The bake as a row of named passes: validate → unwrap (with exact texel areas) → direct → photons → final gather
→ normalize → dilate.

``bake(scene, settings)`` runs them synchronously (scripts, the CLI, tests); ``BakeJob`` runs the same function on
a background thread for Blender's modal operator. Tracing happens in worker processes either way.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np

from . import gather
from .dilate import dilate
from .errors import BakeCancelled
from .estimators import estimator
from .memory import check_memory
from .object_map import ObjectMap, per_triangle_map
from .photon_density import chart_labels, smoothed_irradiance, triangle_irradiance
from .plan import TracePlan, TraceRules, batch_sizes, half_photons
from .scene import Scene
from .settings import BakeSettings
from .validation import validate
from .workers import default_worker_count, gather_in_workers, job_folder, trace_in_workers, unwrap_in_workers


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
    the final gather's escaping rays bring) and the rest (the final gather, or the photons); ``pixels`` holds
    their sum, dilated."""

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
    """Figures of one bake: photons traced, photon ray segments cast, seconds per pass, rays per gathering pass
    (``rays``: "direct" shadow rays, "final" gather rays), photon throughput, texels, workers."""

    photons: int = 0
    ray_segments: int = 0
    seconds: dict = field(default_factory=dict)
    rays: dict = field(default_factory=dict)
    photons_per_second: float = 0.0
    texels: int = 0
    workers: int = 0


@dataclass(frozen=True)
class BakeResult:
    """The baked maps, the figures of the bake, and what the user should know about the result (``warnings``,
    one line each)."""

    lightmaps: list[Lightmap]
    stats: BakeStats
    warnings: tuple[str, ...] = ()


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
    seconds, rays = {}, {}
    # progress bar share of each pass
    spans = ({"unwrap": 0.1, "direct": 0.15, "photons": 0.25, "final": 0.45} if settings.gathers_final else
             {"unwrap": 0.1, "direct": 0.2, "photons": 0.65, "final": 0.0} if settings.gathers_direct else
             {"unwrap": 0.1, "direct": 0.0, "photons": 0.85, "final": 0.0})
    at = [0.0]

    def stage(name: str, label: str) -> Callable[[int, int], None]:
        begin = at[0]
        at[0] += spans[name]

        def report(done: int, total: int) -> None:
            bar.report(begin + spans[name] * done / max(total, 1), f"{label}: {done:,} / {total:,}")
        return report

    baked = [i for i, o in enumerate(scene.objects) if o.bake]
    with job_folder() as job_dir:
        # -- unwrap: one xatlas atlas per baked object and the exact world area of every texel (workers) ------
        start = time.perf_counter()
        bar.report(0.0, "Unwrapping")
        maps = dict(zip(baked, unwrap_in_workers(_unwrap_objects(scene, baked), settings.unwrap, workers, job_dir,
                                                 stage("unwrap", "Unwrapped objects"), bar.cancel)))
        seconds["unwrap"] = time.perf_counter() - start
        if settings.gathers_final:  # gather rays that hit an object without a lightmap find its light here
            for i, obj in enumerate(scene.objects):
                maps.setdefault(i, per_triangle_map(obj.triangle_areas()))
        texels = sum(maps[i].grid.width * maps[i].grid.height for i in baked)
        check_memory(sum(m.grid.width * m.grid.height for m in maps.values()), workers, _largest(scene, maps),
                     gathered=settings.gathers_direct)
        plan = TracePlan.build(scene, [maps.get(i) for i in range(len(scene.objects))],
                               TraceRules.from_settings(settings))
        area = np.concatenate([maps[i].grid.area_m2.ravel() for i in sorted(maps)] + [np.ones(1)])

        # -- direct: light samples and shadow rays from points on every texel (workers) ----------------------
        direct = None
        if settings.gathers_direct:
            start = time.perf_counter()
            tally, rays["direct"] = gather_in_workers(plan, "direct", settings.direct_samples, None, None,
                                                      workers, job_dir, stage("direct", "Direct light: points"),
                                                      bar.cancel)
            direct, weight, open_fraction = _weighted_mean(tally)
            world = _weighted_mean(tally, gather.WORLD_RGB)[0]
            seconds["direct"] = time.perf_counter() - start

        # -- photons: traced in worker processes ---------------------------------------------------------------
        start = time.perf_counter()
        photons = trace_in_workers(plan, settings.photons, workers, job_dir, stage("photons", "Tracing photons"),
                                   bar.cancel)
        seconds["photons"] = time.perf_counter() - start

        # -- final gather: one bounce over the known irradiance, from points on every texel (workers) -----------
        if settings.gathers_direct:
            open_area = area * open_fraction  # photons land on the open part of a texel only
            flux = plan.rules.summed_rgb(photons.flux[:plan.texel_count + 1])
            indirect = np.divide(flux, (photons.photons * open_area)[:, None], out=np.zeros_like(flux),
                                 where=open_area[:, None] > 0)
            if settings.gathers_final:  # the world's light is shown from the final gather's escaping rays
                start = time.perf_counter()
                sizes = batch_sizes(settings.photons, plan.rules.batch_photons, plan.rules.halves)
                halves = half_photons(sizes, plan.rules.halves)
                density = _photon_density(maps, plan.rules, photons.flux, halves, open_area, indirect)
                back = _back_face_irradiance(plan, scene, photons, halves)
                lookups = np.concatenate([direct + world + density, back])
                tally, rays["final"] = gather_in_workers(plan, "final", settings.gather_samples, lookups,
                                                         open_fraction, workers, job_dir,
                                                         stage("final", "Final gather: points"), bar.cancel)
                indirect, final_weight, _ = _weighted_mean(tally)  # over the open points: buried ones left out
                # a texel with direct-light points but no final-gather point at all (a sliver of a triangle at a
                # chart's edge: the final gather has fewer points per texel) reads what the lookups hold there; one
                # whose final-gather points are all buried is filled by dilation
                reached = tally.flux[:, gather.PROBED] > 0
                missed = ~reached & (weight > 0)
                indirect[missed] = world[missed] + density[missed]
                weight = np.where(reached, np.minimum(weight, final_weight), weight)
                seconds["final"] = time.perf_counter() - start
            else:
                direct = direct + world

    # -- normalize: the estimator's map values, or the gathered irradiance E/π -----------------------------------
    start = time.perf_counter()
    bar.report(0.95, "Normalizing")
    slices, first = {}, 0
    for i in sorted(maps):
        size = maps[i].grid.width * maps[i].grid.height
        slices[i] = slice(first, first + size)
        first += size
    def per_map(values: np.ndarray, i: int) -> np.ndarray:
        return (values[slices[i]] / np.pi).reshape(maps[i].grid.height, maps[i].grid.width, 3).astype(np.float32)

    passes = [(None, None)] * len(baked)
    if direct is not None:
        energy = direct + indirect
        values = [per_map(energy, i) for i in baked]
        passes = [(per_map(direct, i), per_map(indirect, i)) for i in baked]
        usable = (weight > 0) & (open_fraction >= gather.MIN_OPEN_FRACTION)
        valid = [maps[i].grid.covered & usable[slices[i]].reshape(maps[i].grid.covered.shape) for i in baked]
        opened = [open_fraction[slices[i]].reshape(maps[i].grid.covered.shape) for i in baked]
    else:
        rgb = plan.rules.summed_rgb(photons.flux)
        values = method.lightmaps([rgb[slices[i]] for i in baked],
                                  [maps[i].grid.area_m2 for i in baked], photons.photons)
        valid = [maps[i].grid.covered for i in baked]
        opened = [np.ones(maps[i].grid.covered.shape) for i in baked]
    seconds["normalize"] = time.perf_counter() - start

    # -- dilate: fill chart padding (and texels no sample point reached) from valid neighbours ---------------------
    start = time.perf_counter()
    bar.report(0.98, "Dilating")
    lightmaps = []
    for i, value, ok, open_i, (direct_i, indirect_i) in zip(baked, values, valid, opened, passes):
        atlas, grid = maps[i].atlas, maps[i].grid
        # an unusable texel's own value is not shown: dilation fills the ones near usable texels, the rest stay 0
        pixels = dilate(np.where(ok[..., None], value, 0.0), ok, max(settings.padding, 1))
        if direct_i is not None:
            direct_i[~ok] = indirect_i[~ok] = 0.0
        lightmaps.append(Lightmap(scene.objects[i].name, grid.width, grid.height, atlas.uv, pixels,
                                  grid.covered, grid.area_m2, ok, open_i.astype(np.float32), direct_i, indirect_i))
    seconds["dilate"] = time.perf_counter() - start
    bar.report(1.0, "Done")

    stats = BakeStats(photons=photons.photons, ray_segments=photons.segments, seconds=seconds, rays=rays,
                      photons_per_second=photons.photons / max(seconds["photons"], 1e-9), texels=texels,
                      workers=workers)
    return BakeResult(lightmaps, stats, _dark_objects(lightmaps))


DARK_SHARE = 0.01
"""An object whose mean map value is below this share of the median object's is reported as dark."""


def _dark_objects(lightmaps: list[Lightmap]) -> tuple[str, ...]:
    """One warning naming the objects whose front faces get almost no light (most often faces whose normals
    point away from the light, which the bake does not light, or surfaces enclosed by other geometry)."""
    means = {}
    for lm in lightmaps:
        area = lm.texel_area_m2 * lm.valid
        means[lm.name] = float((lm.pixels.mean(axis=-1) * area).sum() / area.sum()) if area.sum() > 0 else 0.0
    lit = [m for m in means.values() if m > 0]
    if not lit:
        return ()
    floor = DARK_SHARE * float(np.median(lit))
    dark = sorted((m, name) for name, m in means.items() if m < floor)
    if not dark:
        return ()
    names = ", ".join(f"'{name}'" for _, name in dark[:50]) + (f" and {len(dark) - 50} more" if len(dark) > 50 else "")
    return (f"{len(dark)} object(s) get almost no light on the front of their faces ({names}): only the side a "
            "face's normal points to is baked, so if one renders black, its normals probably point away from the "
            "light (Mesh ▸ Normals ▸ Recalculate Outside, or Flip) or it is enclosed by other geometry.",)


def _back_face_irradiance(plan: TracePlan, scene: Scene, photons, halves: list[int]) -> np.ndarray:
    """(T, 3) W/m² the irradiance on each triangle's back face (table rows 1 … T), from the photons' back-face
    deposits (``TraceRules.back_faces``) in ``halves``, per triangle where enough photons hit it and pooled over
    the object's other triangles (``photon_density.triangle_irradiance``); none (0, 3) where the rules tally no
    back faces."""
    if not plan.rules.back_faces:
        return np.zeros((0, 3))
    rows = plan.rules.split_halves(photons.flux[plan.texel_count + 1:])  # (2, T, 4)
    group = np.repeat(np.arange(len(scene.objects)), [len(o.triangles) for o in scene.objects])
    return triangle_irradiance(rows[..., :3], rows[..., 3], plan.triangle_areas(), group, tuple(halves))


def _photon_density(maps: dict[int, ObjectMap], rules: TraceRules, flux: np.ndarray, photons: list[int],
                    open_area: np.ndarray, histogram: np.ndarray) -> np.ndarray:
    """(texels + 1, 3) W/m² the photons' indirect irradiance as the final gather reads it, from a photon tally's
    ``flux`` (texels + 1, 8), halved by the ``rules``, and each half's ``photons``: over windows of texels within
    each chart of a lightmap (``photon_density``), per triangle (the ``histogram`` itself) for
    one-texel-per-triangle maps, whose texels are whole triangles already."""
    out = histogram.copy()
    first = 0
    for i in sorted(maps):
        grid = maps[i].grid
        size = grid.width * grid.height
        if not maps[i].per_triangle:
            part = slice(first, first + size)
            shape = (grid.height, grid.width)
            halves = rules.split_halves(flux[part]).reshape(2, *shape, 4)
            out[part] = smoothed_irradiance(halves[..., :3], halves[..., 3], open_area[part].reshape(shape),
                                            tuple(photons), chart_labels(grid.covered)).reshape(size, 3)
        first += size
    return out


def _weighted_mean(tally, rgb: slice = gather.RGB) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(texel values (texels + 1, 3), weight (texels + 1,) m², open fraction (texels + 1,)) of a gathering tally
    (``gather.CHANNELS``): the weighted mean of the channels ``rgb`` over each texel's points that count (0 where
    it has none), their total weight, and the share of its probed points' weight that is open (1 where none was
    probed)."""
    sums = tally.flux
    weight, probed = sums[:, gather.WEIGHT], sums[:, gather.PROBED]
    mean = np.divide(sums[:, rgb], weight[:, None], out=np.zeros((len(sums), 3)), where=weight[:, None] > 0)
    return mean, weight, np.divide(sums[:, gather.OPEN], probed, out=np.ones(len(sums)), where=probed > 0)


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
