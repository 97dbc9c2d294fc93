"""The light passes, in worker processes: direct → photons → final gather, from the laid-out maps to each texel's
light (``TexelLight``), with the variance of every estimate and the guides the denoiser needs.

Arrays are flat over the plan's texels (every object's map, in object order, then the dummy texel of objects
without a map): ``texel_count + 1`` rows. Irradiance is in W/m² here; the normalize pass turns it into map values.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from typing import Callable

import numpy as np

from . import gather
from .object_map import ObjectMap
from .photon_density import chart_labels, smoothed_irradiance, triangle_irradiance
from .plan import TracePlan, TraceRules, half_photons
from .scene import Scene
from .settings import BakeSettings
from .tally import FluxTally
from .executor import Executor

Stage = Callable[[str, str], Callable[[int, int], None]]
"""``stage(name, label)`` → the progress callback ``report(done, total)`` of one pass."""


@dataclass(frozen=True)
class TexelLight:
    """What the light passes measured per texel (rows: the plan's texels and the dummy one).

    ``photons``: the photon tally (``TraceRules.tally_channels``; photons traced in ``photons.photons``) and
    ``halves``: the photons in each of its two halves. Where the light is gathered (``gathered``): ``direct``
    (N, 3) W/m² the direct pass's irradiance as the map shows it (``FULL``: from the lights but the world, whose
    light the final gather brings; ``DIRECT``: with the world's), ``indirect`` (N, 3) W/m² the rest (the final
    gather, or the photons' histogram over the open area), ``direct_variance`` and ``indirect_variance`` (N,)
    (W/m²)² the variance of each estimate's luminance (the mean of its RGB), ``weight`` (N,) m² the weight of the
    points that count, ``open_fraction`` (N,) the share of the texel's surface not buried in geometry, and the
    denoiser's guides: ``position_m`` (N, 3) the mean world position of the texel's open points and ``shading``
    (N, 3) their mean shading normal (not normalised). Without gathering these are None."""

    photons: FluxTally
    halves: tuple[int, int]
    direct: np.ndarray | None = None
    indirect: np.ndarray | None = None
    direct_variance: np.ndarray | None = None
    indirect_variance: np.ndarray | None = None
    weight: np.ndarray | None = None
    open_fraction: np.ndarray | None = None
    position_m: np.ndarray | None = None
    shading: np.ndarray | None = None

    @property
    def gathered(self) -> bool:
        return self.direct is not None


def measure_light(scene: Scene, settings: BakeSettings, maps: dict[int, ObjectMap], plan: TracePlan,
                  executor: Executor, stage: Stage, cancel: Callable[[], bool],
                  seconds: dict, rays: dict) -> TexelLight:
    """Run the light passes of ``settings`` over ``plan`` on ``executor``'s workers, with
    each pass's progress from ``stage``; adds each pass's seconds and rays to ``seconds`` and ``rays``."""
    halves = half_photons(settings.photons, plan.rules)
    if not settings.gathers_direct:
        photons = _timed(seconds, "photons", executor.trace, plan, settings.photons,
                         stage("photons", "Tracing photons"), cancel)
        return TexelLight(photons, halves)

    # -- direct: light samples and shadow rays from points on every texel, again where its points disagree ----
    tally, rays["direct"] = _timed(seconds, "direct", direct_pass, plan, settings.direct_samples, executor, stage,
                                   cancel)
    direct, weight, open_fraction, direct_variance = weighted_mean(tally.flux)
    world, _, _, all_variance = weighted_mean(tally.flux, gather.WORLD_RGB, gather.SPREAD_ALL)
    position = _guide(tally.flux, gather.POSITION)
    shading = _guide(tally.flux, gather.SHADING)
    del tally

    # -- photons ---------------------------------------------------------------------------------------------
    photons = _timed(seconds, "photons", executor.trace, plan, settings.photons,
                     stage("photons", "Tracing photons"), cancel, open_fraction)
    area = np.concatenate([maps[i].grid.area_m2.ravel() for i in sorted(maps)] + [np.ones(1)])
    open_area = area * open_fraction  # photons land on the open part of a texel only
    flux = plan.rules.summed_rgb(photons.flux[:plan.texel_count + 1])
    histogram = np.divide(flux, (photons.photons * open_area)[:, None], out=np.zeros_like(flux),
                          where=open_area[:, None] > 0)
    if not settings.gathers_final:  # DIRECT: the world's light from the direct pass, the rest from the photons
        variance = halves_variance(plan.rules, photons.flux[:plan.texel_count + 1], halves, histogram)
        return TexelLight(photons, halves, direct + world, histogram, all_variance, variance, weight,
                          open_fraction, position, shading)

    # -- final gather: one bounce over the known irradiance (the world's light comes from its escaping rays) ----
    def final_gather(progress, cancel_):
        density = _photon_density(maps, plan.rules, photons.flux, list(halves), open_area, histogram)
        back = _back_face_irradiance(plan, scene, photons, list(halves))
        lookups = np.concatenate([direct + world + density, back])
        tally, count = executor.gather(plan, "final", settings.gather_samples, lookups, open_fraction, progress,
                                       cancel_)
        return tally, count, density

    tally, rays["final"], density = _timed(seconds, "final", final_gather, stage("final", "Final gather: points"),
                                           cancel)
    indirect, final_weight, _, indirect_variance = weighted_mean(tally.flux)  # buried points left out
    # a texel with direct-light points but no final-gather point at all (a sliver of a triangle at a chart's edge:
    # the final gather has fewer points per texel) reads what the lookups hold there, a value of unknown error
    # (its variance is taken as its own square); one whose final-gather points are all buried is filled by
    # dilation
    reached = tally.flux[:, gather.PROBED] > 0
    missed = ~reached & (weight > 0)
    indirect[missed] = world[missed] + density[missed]
    indirect_variance[missed] = indirect[missed].mean(axis=1) ** 2
    weight = np.where(reached, np.minimum(weight, final_weight), weight)
    return TexelLight(photons, halves, direct, indirect, direct_variance, indirect_variance, weight, open_fraction,
                      position, shading)


RESAMPLE_SPREAD = 0.1
"""A texel whose direct-pass points disagree, the standard deviation of their values above this share of their
mean, is sampled again (``resampled_texels``): where a sharp light's shadow edge crosses it."""

RESAMPLE_POINTS = 8
"""A resampled texel's points, in texels' worth of the pass's points (``direct_pass``). Japanese classroom at
the defaults (a soft sun), against 16 × the samples: 3.24 / 3.51 % denoised in 64–69 s bakes without (seeds 1
and 2); 2.41 / 2.47 % in 84–90 s with it, about 79 000 of its 1.5 M texels looked at again."""


def direct_pass(plan: TracePlan, samples: int, executor: Executor, stage: Stage,
                cancel: Callable[[], bool]) -> tuple[FluxTally, int]:
    """The direct pass's tally (``gather.CHANNELS["direct"]``) and rays at ``samples`` per texel. Where a sharp
    light (a sun, or a point or spot light of no radius) takes one sample per point, a texel's points resolve
    its shadow edges by their positions alone, and its noise is the spread of its points, which no variance of
    theirs measures and the denoiser leaves; a partly buried texel's value is the mean of its open points, few
    where little of it is open. Those texels (``resampled_texels``) are sampled again from their own squares
    with ``RESAMPLE_POINTS`` times the points, in a second pass whose independent points replace the first's
    there (the first's, having been chosen for disagreeing, would be biased towards it). The texels left keep
    points that all agreed: one whose shadowed share p is too small for any of its N points to catch reads
    unshadowed, with nothing now to balance it, p·(1 − p)^N too bright on average, at most about 1/(e·N) of
    the light (1.1 % at the default 32)."""
    tally, rays = executor.gather(plan, "direct", samples, None, None, stage("direct", "Direct light: points"),
                                  cancel)
    if gather.samples_per_point("direct", samples, plan.lights) > 1:
        return tally, rays
    texels = resampled_texels(tally.flux)
    if len(texels) == 0:
        return tally, rays
    again, more = executor.gather(replace(plan, resampled=texels), "direct", samples * RESAMPLE_POINTS, None, None,
                                  stage("edges", "Direct light: shadow edges"), cancel)
    sums, second = tally.flux, again.flux
    # a texel that got no point again keeps its first: one of a one-texel-per-triangle map (no square to sample)
    # or one whose square's terms all missed its thin coverage
    texels = texels[second[texels, gather.PROBED] > 0]
    sums[texels] = second[texels]
    return tally, rays + more


def resampled_texels(sums: np.ndarray) -> np.ndarray:
    """(R,) int64 the flat texels of a direct-pass tally's ``sums`` (N, ``gather.CHANNELS["direct"]``) to sample
    again: those whose open points disagree (their luminances' weighted standard deviation above
    ``RESAMPLE_SPREAD`` of their weighted mean) and those partly buried (some of their points open, not all)."""
    weight, probed = sums[:, gather.WEIGHT], sums[:, gather.PROBED]
    positive = weight > 0
    mean = np.divide(sums[:, gather.RGB].mean(axis=1), weight, out=np.zeros(len(sums)), where=positive)
    square = np.divide(sums[:, gather.SQUARES], weight, out=np.zeros(len(sums)), where=positive)
    spread = positive & (mean > 0) & (square - mean * mean > (RESAMPLE_SPREAD * mean) ** 2)
    partly_buried = positive & (sums[:, gather.OPEN] < probed * (1 - 1e-6))
    return np.flatnonzero(spread | partly_buried)


def _timed(seconds: dict, name: str, run, *args):
    """``run(*args)``, its wall-clock seconds stored as ``seconds[name]``."""
    start = time.perf_counter()
    try:
        return run(*args)
    finally:
        seconds[name] = time.perf_counter() - start


def weighted_mean(sums: np.ndarray, rgb: slice = gather.RGB,
                  spread: int = gather.SPREAD) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(value (N, 3), weight (N,) m², open fraction (N,), variance (N,)) of a gathering tally's ``sums`` (N,
    ``gather.CHANNELS[kind]``): the weighted mean of the channels ``rgb`` over each texel's points that count (0
    where it has none), their total weight, the share of its probed points' weight that is open (1 where none was
    probed), and the variance of the mean's luminance, Σ w² v / (Σ w)² from the channel ``spread`` (Σ w² v over
    the points, v each point's own variance: ``gather.point_variance``; ``SPREAD_ALL`` for the value with the
    world's light added, as the ``DIRECT`` mode shows it)."""
    weight, probed = sums[:, gather.WEIGHT], sums[:, gather.PROBED]
    positive = weight > 0
    mean = np.divide(sums[:, rgb], weight[:, None], out=np.zeros((len(sums), 3)), where=positive[:, None])
    variance = np.divide(sums[:, spread], weight ** 2, out=np.zeros(len(sums)), where=positive)
    opened = np.divide(sums[:, gather.OPEN], probed, out=np.ones(len(sums)), where=probed > 0)
    return mean, weight, opened, variance


def halves_variance(rules: TraceRules, flux: np.ndarray, halves: tuple[int, int], value: np.ndarray) -> np.ndarray:
    """(N,) the variance of the luminance of a photon estimate ``value`` (N, 3) from the photon tally's two
    independent halves (``flux`` (N, ``rules.tally_channels``), ``halves`` photons each): with a_h the per-photon
    mean luminance of half h, the estimate's relative variance is about ((a₀ − a₁)/(a₀ + a₁))² (one degree of
    freedom per texel: the denoiser smooths it)."""
    parts = rules.split_halves(flux)[..., :3].mean(axis=-1)  # (2, N)
    a0, a1 = parts[0] / max(halves[0], 1), parts[1] / max(halves[1], 1)
    total = a0 + a1
    relative = np.divide((a0 - a1) ** 2, total ** 2, out=np.ones(len(total)), where=total > 0)
    return relative * value.mean(axis=-1) ** 2


def _guide(sums: np.ndarray, channels: slice) -> np.ndarray:
    """(N, 3) the weighted mean of a direct-pass tally's ``channels`` over each texel's open points (0 where none)."""
    weight = sums[:, gather.WEIGHT]
    return np.divide(sums[:, channels], weight[:, None], out=np.zeros((len(sums), 3)), where=weight[:, None] > 0)


def _back_face_irradiance(plan: TracePlan, scene: Scene, photons: FluxTally, halves: list[int]) -> np.ndarray:
    """(T, 3) W/m² the irradiance on each triangle's back face (table rows 1 … T), from the photons' back-face
    deposits (``TraceRules.back_faces``) in ``halves``, per triangle where enough photons hit it and pooled over
    the object's other triangles (``photon_density.triangle_irradiance``); none (0, 3) where the rules tally no
    back faces."""
    if not plan.rules.back_faces:
        return np.zeros((0, 3))
    rows = plan.rules.split_halves(photons.flux[plan.texel_count + 1:])  # (2, T, 4)
    return triangle_irradiance(rows[..., :3], rows[..., 3], plan.triangle_areas(), scene.triangle_owners(),
                               tuple(halves))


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
