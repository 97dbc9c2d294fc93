"""Engine benchmark: bakes the Cornell box and the Japanese classroom (103 832 triangles) and prints figures.

For each scene, from one run: wall time per pass (and rays per gathering pass), ray segments per second of the
photon tracer in one process, raw embreex rays per second on the very same rays (same triangles, same batch
size), their ratio, the same for each gathering pass (``TexelGatherer`` on whole chunks of texel sample points
against raw embreex with the same calls: closest-hit probes and occlusion shadow rays for the direct pass,
closest hits for the final gather), photons per second with one worker and with all workers (end to end and in
the steady state; best of three alternating runs, beside raw embreex in one and in as many processes), and peak
memory. Then the quality figures, each printed beside its target:

* the Cornell box: relative RMSE of all covered texels (area-weighted) against a FULL bake with 50× the photons
  and samples (cached in ``out/bench_cache``), for FULL at the engine's defaults, for FULL with its direct and
  gather samples scaled to fill the 20 s target (split between the passes by their noise and seconds per sample,
  measured at the defaults from two seeds), and for NONE given the defaults' wall time;
* the classroom at the default settings: per-texel relative noise between two seeds, and the bake time;
* the classroom at 10 texels/m against Cycles in the same UVs (``cycles_classroom.py``, run in a subprocess: it
  needs the ``bpy`` module);
* the Cornell box, with its emissive quad and with an area light, against converged Cycles in the same UVs
  (``cycles_cornell.py``, a subprocess too): error, per-object means and the share of Cycles' time;
* the classroom (glTF import, defaults) against photon_bake with 16 × its samples (``classroom_reference.py``, a
  subprocess; the reference is cached in ``out/bench_cache``): the denoised bake's per-texel error.
* the unwrap of big single meshes (the Stanford bunny and dragon scans, read from ``--scenes``, and a 1 M-triangle
  torus, ``torus_mesh``): seconds of unwrap + exact texel areas, texel stretch and wasted map area
  (``layout_quality``), and with ``--unwrap-before`` the same for the scans with the whole mesh charted at
  xatlas's default options, as before the projection charts.

The last line is JSON: ``tracer_efficiency``, ``worker_scaling``, ``peak_rss_mb``, ``texels`` (of the large
scene) and every figure per part. Usage: ``make bench`` (or ``python benchmarks/bench.py [--photons N] [--scenes
DIR] [--parts a,b]``)."""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import pathlib
import resource
import subprocess
import sys
import tempfile
import time
from dataclasses import replace

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[1]
sys.path[:0] = [str(REPO), str(REPO / "benchmarks"), str(REPO / "tools")]

from glb_scene import cut_ground, load_glb  # noqa: E402
from cornell_box import cornell_box_scene  # noqa: E402
from photon_bake.engine.bake import bake, refine  # noqa: E402
from photon_bake.engine.gather import FINAL_RAYS_PER_POINT, TexelGatherer  # noqa: E402
from photon_bake.engine.object_map import ObjectMap, per_triangle_map  # noqa: E402
from photon_bake.engine.plan import TracePlan, TraceRules  # noqa: E402
from photon_bake.engine.rasterize import rasterize  # noqa: E402
from photon_bake.engine.scene import MeshObject  # noqa: E402
from photon_bake.engine.settings import BakeSettings, PostSettings, UnwrapSettings  # noqa: E402
from photon_bake.engine.tally import FluxTally  # noqa: E402
from photon_bake.engine.transport import PhotonTracer  # noqa: E402
from photon_bake.engine import unwrap as unwrap_module  # noqa: E402
from photon_bake.engine.unwrap import unwrap  # noqa: E402
from photon_bake.engine.workers import default_worker_count, job_folder_parent, trace_in_workers  # noqa: E402


def peak_rss_mb() -> tuple[float, float]:
    """Peak resident memory of this process and of its largest child so far, MiB (Linux reports KiB)."""
    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    child = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    return own, child


class RecordingEmbree:
    """Wraps an Embree scene, keeping a copy of the first rays cast through it."""

    def __init__(self, scene, keep: int):
        self.scene, self.keep, self.rays = scene, keep, []

    def run(self, origin, direction, output=1):
        if len(self.rays) < self.keep:
            self.rays.append((origin.copy(), direction.copy()))
        return self.scene.run(origin, direction, output=output)


def tracer_efficiency(plan: TracePlan, photons: int, rounds: int = 5) -> dict:
    """Segments/s of the tracer vs raw ``embree.run`` on the same rays, measured alternately in this process's
    CPU time (both are single-threaded, so other load on the machine does not enter); medians."""
    tracer = PhotonTracer(plan)
    recorder = RecordingEmbree(tracer.embree, keep=40)
    tracer.embree = recorder
    tracer.trace_batch(0, min(photons, 200_000), FluxTally(plan.texel_count))  # warm-up and ray capture
    tracer.embree = recorder.scene
    rays = recorder.rays
    ray_count = sum(len(o) for o, _ in rays)
    traced, raw = [], []
    tally = FluxTally(plan.texel_count)  # one per worker process in a bake, too
    for r in range(rounds):
        segments, start = tally.segments, time.process_time()
        tracer.trace_batch(r + 1, photons, tally)
        tally.flux  # adds the buffered deposits
        traced.append((tally.segments - segments) / (time.process_time() - start))
        start = time.process_time()
        for _ in range(3):
            for origin, direction in rays:
                recorder.scene.run(origin, direction, output=1)
        raw.append(3 * ray_count / (time.process_time() - start))
    seg, ray = float(np.median(traced)), float(np.median(raw))
    return {"tracer_segments_per_s": seg, "raw_embree_rays_per_s": ray, "tracer_efficiency": seg / ray,
            "segments_per_photon": tally.segments / (rounds * photons), "batch_rays": tracer.wavefront,
            "rays": rays}


class RecordingCalls:
    """Wraps an Embree scene, keeping a copy of every call's arguments (origins, directions, distances, query)."""

    def __init__(self, scene):
        self.scene, self.calls = scene, []

    def run(self, origin, direction, **kwargs):
        kept = {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in kwargs.items()}
        self.calls.append((origin.copy(), direction.copy(), kept))
        return self.scene.run(origin, direction, **kwargs)


def gather_efficiency(plan: TracePlan, kind: str, per_texel: int, irradiance: np.ndarray | None,
                      open_fraction: np.ndarray | None, chunks: int = 3, rounds: int = 5) -> dict:
    """Rays/s of one gathering pass (``TexelGatherer.run_chunk`` on ``chunks`` chunks spread over the maps) vs raw
    ``embree.run`` with the very same arguments (the direct pass: its buried-point probes, closest-hit queries,
    and its shadow rays, occlusion queries; the final gather: closest hits), alternately in this process's CPU
    time; medians of ``rounds``. A chunk's random stream is fixed by its index, so the rays recorded in the
    warm-up are exactly those of every timed round."""
    gatherer = TexelGatherer(plan, kind, per_texel, irradiance, open_fraction)
    bounds = gatherer.sampler.bounds
    picked = [int(c) for c in np.unique(np.linspace(0, len(bounds) - 2, chunks).round())]
    recorder = RecordingCalls(gatherer.embree)
    gatherer.embree = recorder
    for chunk in picked:  # warm-up and ray capture
        gatherer.run_chunk(chunk, FluxTally(plan.texel_count, gatherer.channels))
    gatherer.embree = recorder.scene
    calls = recorder.calls
    ray_count = sum(len(o) for o, _, _ in calls)
    shadow = sum(len(o) for o, _, kw in calls if kw.get("query") == "OCCLUDED")
    gathered, raw = [], []
    tally = FluxTally(plan.texel_count, gatherer.channels)
    for _ in range(rounds):
        rays, start = 0, time.process_time()
        for chunk in picked:
            rays += gatherer.run_chunk(chunk, tally)
        tally.flux  # adds the buffered deposits
        gathered.append(rays / (time.process_time() - start))
        start = time.process_time()
        for origin, direction, kwargs in calls:
            recorder.scene.run(origin, direction, **kwargs)
        raw.append(ray_count / (time.process_time() - start))
    if rays != ray_count:
        raise RuntimeError(f"{kind}: the timed rounds cast {rays} rays, the warm-up {ray_count}")
    points = int(sum(bounds[c + 1] - bounds[c] for c in picked))
    rate, ray = float(np.median(gathered)), float(np.median(raw))
    return {"rays_per_s": rate, "raw_embree_rays_per_s": ray, "efficiency": rate / ray,
            "rays_per_point": ray_count / points, "shadow_ray_share": shadow / ray_count, "points": points}


def print_gather_efficiency(kind: str, eff: dict) -> None:
    what = ("probes (closest hit) + shadow rays (occluded)" if kind == "direct" else "gather rays (closest hit)")
    print(f"  {kind:<6} pass {eff['rays_per_s'] / 1e6:6.2f} M rays/s (1 process, {eff['points']:,} points, "
          f"{eff['rays_per_point']:.2f} rays/point: {what})")
    print(f"  embreex    {eff['raw_embree_rays_per_s'] / 1e6:6.2f} M rays/s on the same rays and queries")
    print(f"  ratio      {eff['efficiency']:.3f}   (target ≥ 0.8)")


def _replay(corners: np.ndarray, rays_path: str, seconds: float, results) -> None:
    """In a child process: raw ``embree.run`` over the recorded rays for ``seconds``; puts its rays/s."""
    from embreex import rtcore_scene
    from embreex.mesh_construction import TriangleMesh

    scene = rtcore_scene.EmbreeScene()
    TriangleMesh(scene, corners)
    with np.load(rays_path) as data:
        batches = [(data[f"o{i}"], data[f"d{i}"]) for i in range(len(data.files) // 2)]
    rays, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        for origin, direction in batches:
            scene.run(origin, direction, output=1)
            rays += len(origin)
    results.put(rays / (time.perf_counter() - start))


def raw_embree_rates(plan: TracePlan, rays: list, workers: int, seconds: float = 3.0) -> list[float]:
    """Rays/s of raw ``embree.run`` in one process and in ``workers`` processes at once: their ratio is what this
    machine allows ``worker_scaling`` to reach (cores that share a physical core or memory bandwidth, or a busy
    host, scale less than ×N)."""
    import multiprocessing

    context = multiprocessing.get_context("spawn")
    corners = np.ascontiguousarray(plan.corners, dtype=np.float32)
    with tempfile.TemporaryDirectory(prefix="photon_bake_bench_") as folder:
        path = os.path.join(folder, "rays.npz")
        np.savez(path, **{f"{k}{i}": a for i, (o, d) in enumerate(rays) for k, a in (("o", o), ("d", d))})
        rates = []
        for count in (1, workers):
            results = context.Queue()
            processes = [context.Process(target=_replay, args=(corners, path, seconds, results))
                         for _ in range(count)]
            for process in processes:
                process.start()
            rates.append(sum(results.get() for _ in processes))
            for process in processes:
                process.join()
    return rates


SCALING_REPEATS = 3


def photons_per_second(plan: TracePlan, photons: int, workers: int) -> dict:
    """Photons/s of a trace in ``workers`` processes: end to end (start-up and merge included) and in the steady
    state (between the first and the last finished batch, from the workers' progress lines)."""
    finished = []  # (seconds since start, photons done)
    with tempfile.TemporaryDirectory(prefix="photon_bake_bench_", dir=job_folder_parent()) as job:
        start = time.perf_counter()
        trace_in_workers(plan, photons, workers, job,
                         progress=lambda done, total: finished.append((time.perf_counter() - start, done)))
        seconds = time.perf_counter() - start
    (first_s, first_done), (last_s, last_done) = finished[workers - 1], finished[-1]
    return {"end_to_end": photons / seconds, "steady": (last_done - first_done) / (last_s - first_s),
            "first_batches_s": first_s, "after_last_batch_s": seconds - last_s}


def run_scene(name: str, scene, settings: BakeSettings, efficiency_photons: int, scaling_photons: int) -> dict:
    print(f"\n== {name}: {len(scene.objects)} objects, {sum(len(o.triangles) for o in scene.objects):,} triangles")
    result = bake(scene, settings)
    stats = result.stats
    for stage, seconds in stats.seconds.items():
        rays = stats.rays.get(stage)
        print(f"  {stage:<10} {seconds:8.2f} s" + (f"   {rays:,} rays ({rays / seconds / 1e6:.2f} M/s, "
                                                  f"{stats.workers} workers)" if rays else ""))
    print(f"  texels     {stats.texels:,}   photons {stats.photons:,}   segments {stats.ray_segments:,}")

    maps = []
    for obj in scene.objects:
        if obj.bake:
            atlas = unwrap(obj, settings.unwrap)
            maps.append(ObjectMap(atlas, rasterize(obj, atlas)))
        else:
            maps.append(None)
    plan = TracePlan.build(scene, maps, TraceRules(seed=1, batch_photons=settings.batch_photons))
    eff = tracer_efficiency(plan, efficiency_photons)
    print(f"  tracer     {eff['tracer_segments_per_s'] / 1e6:6.2f} M segments/s (1 process, "
          f"{eff['segments_per_photon']:.2f} segments/photon)")
    print(f"  embreex    {eff['raw_embree_rays_per_s'] / 1e6:6.2f} M rays/s on the same rays, batches of "
          f"{eff['batch_rays']}")
    print(f"  ratio      {eff['tracer_efficiency']:.3f}")
    rays = eff.pop("rays")
    gathering = {}
    if settings.gathers_direct:
        gather_plan = plan  # as the bake does, objects without a map get a per-triangle one for the final gather
        if any(m is None for m in maps):
            full_maps = [m if m is not None else per_triangle_map(o.triangle_areas())
                         for m, o in zip(maps, scene.objects)]
            gather_plan = TracePlan.build(scene, full_maps, TraceRules(seed=1, batch_photons=settings.batch_photons))
        kinds = ("direct", "final") if settings.gathers_final else ("direct",)  # the bake's passes: not the probe
        for kind in kinds:
            per_texel = settings.direct_samples if kind == "direct" else settings.gather_samples
            energy = np.ones((gather_plan.texel_count + 1, 3)) if kind == "final" else None
            opened = np.ones(gather_plan.texel_count + 1) if kind == "final" else None  # no probes: open texels
            gathering[kind] = gather_efficiency(gather_plan, kind, per_texel, energy, opened)
            print_gather_efficiency(kind, gathering[kind])
        del gather_plan
    workers = default_worker_count()
    runs, raw = {1: [], workers: []}, []
    for _ in range(SCALING_REPEATS):  # alternating, so a slow spell of the machine hits both sides
        for count in runs:
            runs[count].append(photons_per_second(plan, scaling_photons, count))
        raw.append(raw_embree_rates(plan, rays, workers))
    one, all_ = (max(runs[count], key=lambda run: run["end_to_end"]) for count in (1, workers))
    ceiling = max(r[1] for r in raw) / max(r[0] for r in raw)
    scaling, steady = all_["end_to_end"] / one["end_to_end"], all_["steady"] / one["steady"]
    print(f"  photons/s  {one['end_to_end'] / 1e6:.2f} M with 1 worker, {all_['end_to_end'] / 1e6:.2f} M with "
          f"{workers} workers (×{scaling:.2f}; {scaling_photons:,} photons, wall time from start to merged tally, "
          f"best of {SCALING_REPEATS} alternating runs)")
    print(f"  steady     {one['steady'] / 1e6:.2f} M with 1 worker, {all_['steady'] / 1e6:.2f} M with {workers} "
          f"workers (×{steady:.2f}; between the first and the last finished batch)")
    print(f"  overhead   until {workers} first batches were done: {one['first_batches_s']:.2f} s (1 worker), "
          f"{all_['first_batches_s']:.2f} s ({workers}); after the last batch (save, merge): "
          f"{one['after_last_batch_s']:.2f} s, {all_['after_last_batch_s']:.2f} s")
    print(f"  embreex    ×{ceiling:.2f} alone in {workers} processes at once (the same rays): this machine's "
          "ceiling for the worker scaling")
    own, child = peak_rss_mb()
    peak = own + workers * child
    print(f"  peak RSS   {own:.0f} MiB main process, {child:.0f} MiB largest worker, "
          f"{peak:.0f} MiB with {workers} workers")
    return {"texels": stats.texels, "seconds": stats.seconds, "rays": stats.rays, "gather_efficiency": gathering,
            **eff, "photons_per_s_1_worker": one["end_to_end"],
            "photons_per_s_all_workers": all_["end_to_end"], "workers": workers, "worker_scaling": scaling,
            "worker_scaling_steady": steady, "raw_embree_process_scaling": ceiling,
            "peak_rss_mb": peak, "triangles": int(sum(len(o.triangles) for o in scene.objects))}


CACHE = REPO / "out" / "bench_cache"
"""Where the Cornell box's reference bake is kept between runs (``out/`` is not tracked)."""
TARGET_CORNELL_RMSE, TARGET_CORNELL_S = 0.022, 20.0
TARGET_CLASSROOM_NOISE, TARGET_CLASSROOM_S = 0.08, 180.0
TARGET_REFINE_S = 10.0
"""Refine of the classroom at the defaults: the post-passes again on a kept raw bake, in seconds."""
REFERENCE_WORK = 50
CLASSROOM = pathlib.PurePath("japanese-classroom", "japanese_classroom.glb")


PLUMBING = {"worker.py", "workers.py", "memory.py", "errors.py", "executor.py", "interrupts.py", "cluster.py",
            "cluster_client.py", "cluster_tasks.py"}
"""Engine modules that move work between processes or machines but do not change a map (the maps do not depend on
the worker count or the backend): edits to them keep the cached references."""


def engine_fingerprint() -> str:
    """A hash of the engine's source (but ``PLUMBING``), so a cached reference is rebaked when the engine's
    estimate may have changed."""
    digest = hashlib.sha256()
    for path in sorted((REPO / "photon_bake" / "engine").glob("*.py")):
        if path.name in PLUMBING:
            continue
        digest.update(path.name.encode() + path.read_bytes())
    return digest.hexdigest()[:12]


def cpu_seconds() -> float:
    """CPU time of this process and of its finished child processes (the bake's workers) so far."""
    own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def timed_bake(scene, settings: BakeSettings):
    """The bake's result, its wall seconds and its CPU seconds (main process and workers; on a busy machine the
    wall time grows, the CPU time much less)."""
    start, cpu = time.perf_counter(), cpu_seconds()
    result = bake(scene, settings)
    return result, time.perf_counter() - start, cpu_seconds() - cpu


def covered_texels(result) -> tuple[np.ndarray, np.ndarray]:
    """(values (n, 3), world areas (n,)) of every covered texel of every map, maps in order."""
    values = np.concatenate([np.asarray(lm.pixels, np.float64)[lm.covered] for lm in result.lightmaps])
    areas = np.concatenate([np.asarray(lm.texel_area_m2, np.float64)[lm.covered] for lm in result.lightmaps])
    return values, areas


def pass_noise(first, second) -> dict:
    """The per-texel noise of each gathered pass (``Lightmap.direct`` and ``indirect``) from two seeds' bakes, over
    the texels valid in both: the RMS of its difference / √2 divided by the mean of the whole map there, so the
    passes' squares add up to the whole map's."""
    out = {}
    both = [a.valid & b.valid for a, b in zip(first.lightmaps, second.lightmaps)]
    whole = [np.concatenate([np.asarray(lm.pixels, np.float64)[ok] for lm, ok in zip(r.lightmaps, both)])
             for r in (first, second)]
    mean = float(np.mean((whole[0] + whole[1]) / 2))
    for name in ("direct", "indirect"):
        a, b = (np.concatenate([np.asarray(getattr(lm, name), np.float64)[ok] for lm, ok in zip(r.lightmaps, both)])
                for r in (first, second))
        out[name] = float(np.sqrt(np.mean((a - b) ** 2) / 2) / mean)
    return out


def relative_rmse(values: np.ndarray, reference: np.ndarray, weight: np.ndarray) -> float:
    """Area-weighted RMS of (value − reference) over texels and RGB channels, divided by the area-weighted mean
    of the reference."""
    w = weight[:, None]
    return float(np.sqrt((w * (values - reference) ** 2).sum() / (3 * w.sum())) / ((w * reference).sum()
                                                                                  / (3 * w.sum())))


def seed_noise(a: np.ndarray, b: np.ndarray) -> float:
    """Per-texel relative noise of one bake from two seeds' values (n, 3): the RMS over texels and channels of
    the difference, / √2 (the noise of one bake), divided by the mean of both."""
    return float(np.sqrt(np.mean((a - b) ** 2) / 2) / np.mean((a + b) / 2))


def cornell_reference(scene, base: BakeSettings) -> tuple[np.ndarray, float, str]:
    """The covered texels' values of a FULL bake with ``REFERENCE_WORK`` × the photons and both sample counts, not
    denoised (a reference holds no filter's bias), cached under ``out/bench_cache`` by its settings and the
    engine's source; its bake seconds; the cache file."""
    ref = replace(base, gather="FULL", photons=base.photons * REFERENCE_WORK, seed=base.seed + 1000,
                  direct_samples=base.direct_samples * REFERENCE_WORK,
                  gather_samples=base.gather_samples * REFERENCE_WORK, denoiser="NONE")
    key = hashlib.sha256(f"{ref!r} {engine_fingerprint()}".encode()).hexdigest()[:16]
    path = CACHE / f"cornell_reference_{key}.npz"
    if path.exists():
        with np.load(path) as data:
            return data["values"], float(data["seconds"]), str(path)
    print(f"  reference: baking {ref.photons:,} photons, {ref.direct_samples} direct and {ref.gather_samples} "
          f"gather samples per texel (cached in {path.relative_to(REPO)})", flush=True)
    result, seconds, _ = timed_bake(scene, ref)
    values, _ = covered_texels(result)
    CACHE.mkdir(parents=True, exist_ok=True)
    np.savez(path, values=values, seconds=seconds, settings=repr(ref))
    return values, seconds, str(path)


BUDGET_FILL = 0.95
"""Share of the Cornell box's wall-time target that the scaled run aims at (room for the machine's jitter)."""


def budget_samples(settings: BakeSettings, run, wall_s: float, split: dict, budget_s: float) -> BakeSettings:
    """``settings`` with the direct and gather samples that fill ``budget_s`` wall seconds at the least noise, from
    a FULL bake ``run`` at ``settings`` that took ``wall_s``, and its passes' noise ``split`` (``pass_noise``):
    each pass's seconds grow in proportion to its samples and its variance falls as 1 / samples, so for seconds
    per sample t_p and variance V_p at one sample the best counts are ∝ √(V_p / t_p) (a Lagrange multiplier),
    scaled until the passes fill the budget left beside the bake's other passes."""
    passes = run.stats.seconds
    counts = {"direct": settings.direct_samples, "final": settings.gather_samples}
    per_sample = {p: passes[p] / counts[p] for p in counts}
    variance = {"direct": split["direct"] ** 2 * counts["direct"], "final": split["indirect"] ** 2 * counts["final"]}
    left = budget_s - (wall_s - passes["direct"] - passes["final"])
    weight = {p: np.sqrt(variance[p] / per_sample[p]) for p in counts}
    scale = left / sum(weight[p] * per_sample[p] for p in counts)
    gather = max(1, round(scale * weight["final"] / FINAL_RAYS_PER_POINT)) * FINAL_RAYS_PER_POINT
    return replace(settings, direct_samples=max(1, round(scale * weight["direct"])), gather_samples=gather)


def scaled_split(split: dict, base: BakeSettings, settings: BakeSettings) -> dict:
    """The passes' noise ``split`` (``pass_noise``, measured at ``base``'s samples) expected at ``settings``'
    samples: each pass's variance falls as 1 / samples."""
    return {"direct": split["direct"] * np.sqrt(base.direct_samples / settings.direct_samples),
            "indirect": split["indirect"] * np.sqrt(base.gather_samples / settings.gather_samples)}


def cornell_quality(settings: BakeSettings) -> dict:
    """Relative RMSE of the whole Cornell box map against the 50×-work reference, for FULL at ``settings``, for
    FULL with its samples scaled to fill the wall-time target (``budget_samples``, from the passes' noise between
    two seeds at ``settings``; rescaled once if its first bake misses the aim by more than 10 %), and for NONE
    with its photon count tuned to FULL's wall time."""
    scene = cornell_box_scene()
    print("\n== Cornell box quality: relative RMSE of all covered texels (area-weighted, RGB) against a FULL "
          f"bake with {REFERENCE_WORK}× the photons and samples")
    reference, ref_seconds, ref_path = cornell_reference(scene, settings)
    print(f"  reference  {ref_seconds:.1f} s to bake ({pathlib.Path(ref_path).name})")
    full, full_s, full_cpu = timed_bake(scene, replace(settings, gather="FULL"))
    values, area = covered_texels(full)
    full_rmse = relative_rmse(values, reference, area)
    undenoised = refine(list(full.raw), PostSettings(denoiser="NONE", stitch_seams=False), settings.workers)
    raw_rmse = relative_rmse(covered_texels(undenoised)[0], reference, area)
    # FULL in the budget: the passes' noise from a second seed, then samples for the target's wall time
    split = pass_noise(full, timed_bake(scene, replace(settings, gather="FULL", seed=settings.seed + 1))[0])
    aim = BUDGET_FILL * TARGET_CORNELL_S
    budget = budget_samples(replace(settings, gather="FULL"), full, full_s, split, aim)
    filled, filled_s, filled_cpu = timed_bake(scene, budget)
    first_try = ""
    if abs(filled_s / aim - 1) > 0.1:  # the passes did not scale as measured (a busy spell): once more
        first_try = f"; first try {budget.direct_samples} / {budget.gather_samples}: {filled_s:.1f} s"
        budget = budget_samples(budget, filled, filled_s, scaled_split(split, settings, budget), aim)
        filled, filled_s, filled_cpu = timed_bake(scene, budget)
    filled_rmse = relative_rmse(covered_texels(filled)[0], reference, area)
    predicted = float(np.sqrt(sum(v ** 2 for v in scaled_split(split, settings, budget).values())))
    # NONE: measure its fixed cost and photon rate once, then give it FULL's wall time
    trial_photons = 4 * settings.photons
    trial, trial_s, _ = timed_bake(scene, replace(settings, gather="NONE", photons=trial_photons))
    fixed = trial_s - trial.stats.seconds["photons"]
    photons = trial_photons
    for _ in range(2):
        rate = photons / trial.stats.seconds["photons"]
        photons = int(max(settings.photons, (full_s - fixed) * rate) // 1000 * 1000)
        trial, none_s, none_cpu = timed_bake(scene, replace(settings, gather="NONE", photons=photons))
        if abs(none_s / full_s - 1) < 0.1:
            break
    values, _ = covered_texels(trial)
    none_rmse = relative_rmse(values, reference, area)
    def met(rmse: float, seconds: float) -> str:
        return "met" if rmse <= TARGET_CORNELL_RMSE and seconds <= TARGET_CORNELL_S else "NOT met"

    print(f"  FULL       {full_rmse * 100:6.2f} % in {full_s:5.1f} s, {full_cpu:.1f} CPU s "
          f"({settings.photons:,} photons, "
          f"{settings.direct_samples} direct / {settings.gather_samples} gather samples per texel; "
          f"{full.stats.texels:,} texels; passes' noise from two seeds: direct {split['direct'] * 100:.2f} %, "
          f"final gather {split['indirect'] * 100:.2f} %)")
    print(f"  FULL raw   {raw_rmse * 100:6.2f} % (the same bake without its post-passes)")
    print(f"  budget     {filled_rmse * 100:6.2f} % in {filled_s:5.1f} s, {filled_cpu:.1f} CPU s (FULL, "
          f"{budget.direct_samples} direct / {budget.gather_samples} gather samples per texel, chosen to fill "
          f"{aim:.0f} s{first_try}; the passes' noise predicted from the defaults' {predicted * 100:.2f} %)")
    print(f"  NONE       {none_rmse * 100:6.2f} % in {none_s:5.1f} s, {none_cpu:.1f} CPU s ({photons:,} photons, the "
          "defaults' wall time)")
    print(f"  target     ≤ {TARGET_CORNELL_RMSE * 100:.1f} % in ≤ {TARGET_CORNELL_S:.0f} s: {met(full_rmse, full_s)} "
          f"at the defaults, {met(filled_rmse, filled_s)} in the budget (FULL, denoised)")
    return {"full_rmse": full_rmse, "full_raw_rmse": raw_rmse, "full_seconds": full_s, "full_cpu_seconds": full_cpu,
            "full_pass_seconds": full.stats.seconds, "pass_noise": split,
            "budget_rmse": filled_rmse, "budget_seconds": filled_s, "budget_cpu_seconds": filled_cpu,
            "budget_pass_seconds": filled.stats.seconds, "budget_direct_samples": budget.direct_samples,
            "budget_gather_samples": budget.gather_samples, "budget_predicted_noise": predicted,
            "none_rmse": none_rmse, "none_seconds": none_s,
            "none_cpu_seconds": none_cpu, "none_photons": photons,
            "reference_seconds": ref_seconds, "settings": repr(settings)}


def classroom_noise(scene, settings: BakeSettings) -> dict:
    """Per-texel relative noise between two seeds (``seed_noise`` over all covered texels) and bake times."""
    print(f"\n== Japanese classroom noise at the default settings ({settings.photons:,} photons, "
          f"{settings.texels_per_unit:g} texels/m, {settings.direct_samples} direct / {settings.gather_samples} "
          "gather samples per texel), two seeds")
    runs, results = [], []
    for seed in (0, 1):
        result, seconds, cpu = timed_bake(scene, replace(settings, seed=seed))
        runs.append((covered_texels(result)[0], seconds, result.stats, cpu))
        results.append(result)
        passes = ", ".join(f"{k} {v:.1f}" for k, v in result.stats.seconds.items())
        print(f"  seed {seed}     {seconds:6.1f} s, {cpu:.1f} CPU s ({passes} s)", flush=True)
    (a, ta, stats, ca), (b, tb, _, cb) = runs
    noise = seed_noise(a, b)
    split = pass_noise(*results) if results[0].lightmaps[0].direct is not None else {}
    raw_a, raw_b = ([np.concatenate([(r.indirect if r.direct is None else r.direct + r.indirect)[r.covered]
                                     for r in result.raw]) for result in results])
    raw_noise = seed_noise(raw_a, raw_b)
    start = time.perf_counter()
    refined = refine(list(results[0].raw), settings.post, settings.workers)
    refine_s = time.perf_counter() - start
    del results, refined
    post = {name: stats.post_seconds.get(name, 0.0) / max(stats.texels, 1) * 1e6 for name in ("denoise", "stitch")}
    zeros = float(np.mean((a.sum(axis=1) == 0) | (b.sum(axis=1) == 0)))
    seconds = max(ta, tb)
    met = "met" if noise <= TARGET_CLASSROOM_NOISE and seconds <= TARGET_CLASSROOM_S else "NOT met"
    print(f"  noise      {noise * 100:6.2f} % per texel ({len(a):,} covered texels; {zeros * 100:.2f} % zero in "
          f"one of the bakes), {seconds:.1f} s per bake (the slower)")
    if split:
        print(f"  passes     direct {split['direct'] * 100:.2f} %, indirect {split['indirect'] * 100:.2f} % of the "
              "mean (texels valid in both bakes; with gather FULL the sky is in the indirect pass)")
    print(f"  target     ≤ {TARGET_CLASSROOM_NOISE * 100:.0f} % in ≤ {TARGET_CLASSROOM_S / 60:.0f} min: {met}")
    print(f"  raw        {raw_noise * 100:6.2f} % per texel before the post-passes; the bake's own estimate "
          f"(median relative standard error) {stats.noise * 100:.2f} %")
    print(f"  post       denoise {post['denoise']:.2f}, stitch {post['stitch']:.2f} CPU s per million texels; "
          f"post-passes {stats.seconds.get('post', 0.0):.1f} s of the bake; Refine {refine_s:.1f} s "
          f"(target ≤ {TARGET_REFINE_S:.0f} s)")
    return {"noise": noise, "raw_noise": raw_noise, "estimated_noise": stats.noise, "post_cpu_s_per_mtexel": post,
            "refine_s": refine_s, "pass_noise": split, "seconds": [ta, tb], "cpu_seconds": [ca, cb],
            "pass_seconds": stats.seconds,
            "rays": stats.rays,
            "texels": stats.texels, "covered_texels": len(a), "zero_share": zeros}


def bpy_script(name: str, title: str, args: list) -> dict | None:
    """Runs the benchmark script ``name`` (it needs the ``bpy`` module) with this interpreter and ``args``,
    printing its output under ``title``; returns its last line, which is JSON, or None when it failed."""
    script = REPO / "benchmarks" / name
    print(f"\n== {title} ({script.name}, bpy module)", flush=True)
    process = subprocess.Popen([sys.executable, str(script), *args], stdout=subprocess.PIPE, text=True, cwd=REPO)
    last = None
    for line in process.stdout:
        if line.startswith("{"):
            last = line
        elif not line.startswith(("Info: Baking map saved", "Info: Baking map written", "Fra:")) and \
                "| INFO:" not in line:
            # (Cycles says one per image and reports its progress, the glTF importer one per node)
            print(line, end="", flush=True)
    if process.wait() != 0 or last is None:
        print(f"error: {script.name} failed (exit code {process.returncode})", file=sys.stderr)
        return None
    return json.loads(last)


def classroom_script(name: str, title: str, scenes: str) -> dict | None:
    """``bpy_script`` for a script that imports the classroom from ``scenes``; None when the file is missing."""
    if not (pathlib.Path(scenes) / CLASSROOM).exists():
        print(f"error: {title} skipped, {pathlib.Path(scenes) / CLASSROOM} not found (pass --scenes DIR)",
              file=sys.stderr)
        return None
    return bpy_script(name, title, ["--scenes", scenes])


def classroom_scene(scenes: str):
    """The Japanese classroom as the benchmark bakes it, or None when the file is missing."""
    path = pathlib.Path(scenes) / CLASSROOM
    if not path.exists():
        print(f"error: {path} not found (pass --scenes DIR, the folder that holds japanese-classroom/)",
              file=sys.stderr)
        return None
    scene = load_glb(str(path))
    # the 221 m outdoor ground quad Floor_035, which is the room's floor too, would make the sun's photon
    # rectangle, which covers the scene's bounding box, over 200 m wide, so almost every photon would land
    # outside the 47 m building: it is cut down to the other objects' x, y box and 1 m around
    # (cycles_classroom.py cuts it alike); a uniform sky stands in for the sunsky
    others = np.concatenate([o.positions for o in scene.objects if o.name != "Floor_035"])
    objects = [replace(o, positions=cut_ground(o.positions, others)) if o.name == "Floor_035" else o
               for o in scene.objects]
    return replace(scene, objects=objects, world_radiance=np.array([0.3, 0.35, 0.45]))


UNWRAP_MESHES = (("Stanford bunny", "stanford-bunny/bunny.ply"), ("Stanford dragon", "stanford-dragon/dragon_vrip.ply"))
UNWRAP_SETTINGS = UnwrapSettings(texels_per_unit=4000, max_resolution=1024)
"""4 texels per cm: both 20 cm scans fill about a 1024² map (the dragon is fitted down to it)."""


def read_ply(path: pathlib.Path) -> MeshObject:
    """A binary little-endian PLY of float x, y, z vertices and triangle faces (uchar count, int indices), as the
    shared scans are stored, in its file coordinates."""
    data = path.read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    counts = dict(line.split()[1:3] for line in data[:end].decode("ascii").splitlines()
                  if line.startswith("element "))
    vertices, faces = int(counts["vertex"]), int(counts["face"])
    positions = np.frombuffer(data, "<f4", vertices * 3, end).reshape(-1, 3)
    rows = np.frombuffer(data, np.dtype([("n", "u1"), ("index", "<i4", 3)]), faces, end + positions.nbytes)
    if not (rows["n"] == 3).all():
        raise ValueError(f"{path}: only triangle faces are read")
    return MeshObject(path.stem, positions.astype(np.float64), rows["index"].astype(np.int64), albedo=0.5,
                      emission=0.0)


def torus_mesh(around: int = 1000, across: int = 500, radius_m: float = 0.1, tube_m: float = 0.03) -> MeshObject:
    """A closed torus of 2 × around × across triangles (1 M by default; 20 cm across, like the scans): a dense
    smooth surface, as a sculpt or a subdivided model is."""
    u, v = np.meshgrid(np.linspace(0, 2 * np.pi, around + 1)[:-1], np.linspace(0, 2 * np.pi, across + 1)[:-1],
                       indexing="ij")
    ring = radius_m + tube_m * np.cos(v)
    positions = np.stack([ring * np.cos(u), ring * np.sin(u), tube_m * np.sin(v)], axis=-1).reshape(-1, 3)
    a = np.arange(around * across).reshape(around, across)
    b = np.roll(a, -1, axis=0)
    c, d = np.roll(b, -1, axis=1), np.roll(a, -1, axis=1)
    triangles = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    return MeshObject("torus", positions, triangles, albedo=0.5, emission=0.0)


def layout_quality(mesh: MeshObject, atlas, grid) -> dict:
    """Texel stretch and wasted map area of one unwrap: ``stretch_rms``, the area-weighted RMS of
    ln(texels per m² of a triangle / the object's mean), 0 for a layout of even density; ``stretch_p99``, the
    99th percentile of |ln| (area-weighted); ``wasted``, 1 − covered texels / all texels; ``area_error``, the
    relative error of the texel areas' sum against the mesh area (the invariant: ~1e-12)."""
    uv = atlas.uv.astype(np.float64) * (atlas.width, atlas.height)
    e1, e2 = uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]
    texels = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    world = mesh.triangle_areas()
    keep = (world > 0) & (texels > 0)
    log_stretch = np.abs(np.log(texels[keep] / world[keep] * world[keep].sum() / texels[keep].sum()))
    weight = world[keep] / world[keep].sum()
    order = np.argsort(log_stretch)
    p99 = log_stretch[order][np.searchsorted(np.cumsum(weight[order]), 0.99)]
    return {"stretch_rms": float(np.sqrt((weight * log_stretch**2).sum())), "stretch_p99": float(p99),
            "wasted": float(1.0 - grid.covered.mean()), "area_error": float(grid.area_m2.sum() / world.sum() - 1.0),
            "width": atlas.width, "height": atlas.height}


def timed_unwrap(mesh: MeshObject, settings: UnwrapSettings, before: bool) -> dict:
    """Unwrap and exact texel areas of ``mesh``, timed, with their ``layout_quality``. ``before``: as before the
    projection charts (xatlas's charting at its default options on the whole mesh)."""
    saved = unwrap_module.DENSE_FACES
    if before:
        unwrap_module.DENSE_FACES = sys.maxsize
    try:
        start, cpu = time.perf_counter(), time.process_time()
        atlas = unwrap(mesh, settings)
        grid = rasterize(mesh, atlas)
        seconds, cpu = time.perf_counter() - start, time.process_time() - cpu
    finally:
        unwrap_module.DENSE_FACES = saved
    return {"seconds": seconds, "cpu_seconds": cpu, **layout_quality(mesh, atlas, grid)}


def unwrap_speed(scenes: str, before: bool) -> dict | None:
    """Unwrap + exact texel areas of the big single meshes (the two scans and ``torus_mesh``): seconds (wall and
    CPU, all threads), texel stretch and wasted map area, now and, for the scans (``before``), with xatlas's
    charting at its defaults on the whole mesh."""
    print(f"\n== Unwrap of big single meshes ({UNWRAP_SETTINGS.texels_per_unit:g} texels/m, at most "
          f"{UNWRAP_SETTINGS.max_resolution}², padding {UNWRAP_SETTINGS.padding}; load average "
          f"{os.getloadavg()[0]:.2f})")
    figures = {}
    for name, relative in UNWRAP_MESHES + (("torus", None),):
        path = pathlib.Path(scenes) / relative if relative else None
        if path and not path.exists():
            print(f"error: {path} not found (pass --scenes DIR)", file=sys.stderr)
            return None
        mesh = read_ply(path) if path else torus_mesh()
        figures[mesh.name] = {"triangles": len(mesh.triangles)}
        for label in ("before", "after") if before and path else ("after",):
            run = timed_unwrap(mesh, UNWRAP_SETTINGS, label == "before")
            figures[mesh.name][label] = run
            print(f"  {name:<16} {len(mesh.triangles):>8,} triangles {label:<6} {run['seconds']:6.1f} s "
                  f"(CPU {run['cpu_seconds']:5.1f} s)  stretch RMS {run['stretch_rms']:.3f} "
                  f"(p99 {run['stretch_p99']:.2f})  wasted {run['wasted'] * 100:4.1f} % of "
                  f"{run['width']} × {run['height']}  area error {run['area_error']:.1e}", flush=True)
    return figures


PARTS = ("cornell", "classroom", "classroom-noise", "cycles", "cornell-quality", "cornell-cycles",
         "classroom-reference", "unwrap")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--photons", type=int, default=4_000_000, help="photons per bake (default 4 M)")
    parser.add_argument("--scaling-photons", type=int, default=16_000_000,
                        help="photons for each 1-worker and all-workers run (default 16 M)")
    parser.add_argument("--scenes", default=str(REPO.parent / "shared" / "scenes"),
                        help="folder of the shared test scenes")
    parser.add_argument("--unwrap-before", action="store_true",
                        help="in the unwrap part, also unwrap the scans as before the projection charts (whole "
                             "mesh, xatlas's default chart options; the dragon then takes many minutes)")
    parser.add_argument("--parts", default=",".join(PARTS),
                        help=f"comma-separated parts to run (default all: {','.join(PARTS)})")
    args = parser.parse_args(argv)
    parts = set(args.parts.split(","))
    if parts - set(PARTS):
        parser.error(f"unknown parts: {', '.join(sorted(parts - set(PARTS)))}")
    print(f"machine: {os.cpu_count()} cores, Python {sys.version.split()[0]}, numpy {np.__version__}, "
          f"load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    figures, status = {}, 0
    cornell = BakeSettings(photons=args.photons, texels_per_unit=200, max_resolution=256)
    if "cornell" in parts:
        figures["cornell_box"] = run_scene("Cornell box", cornell_box_scene(), cornell, 1_000_000,
                                           args.scaling_photons)
    if parts & {"classroom", "classroom-noise"}:
        scene = classroom_scene(args.scenes)
        if scene is None:
            status = 1
        else:
            if "classroom" in parts:
                figures["japanese_classroom"] = run_scene(
                    "Japanese classroom", scene,
                    BakeSettings(photons=args.photons, texels_per_unit=40, max_resolution=1024), 1_000_000,
                    args.scaling_photons)
            if "classroom-noise" in parts:
                figures["classroom_noise"] = classroom_noise(scene, BakeSettings())
    if "cycles" in parts:
        figures["cycles_classroom"] = classroom_script("cycles_classroom.py", "Japanese classroom against Cycles",
                                                       args.scenes)
        status = status or int(figures["cycles_classroom"] is None)
    if "cornell-quality" in parts:  # at the engine's default photons and samples, in the benchmark's layout
        figures["cornell_quality"] = cornell_quality(BakeSettings(texels_per_unit=200, max_resolution=256))
    if "cornell-cycles" in parts:
        figures["cornell_cycles"] = bpy_script("cycles_cornell.py", "Cornell box against converged Cycles", [])
        status = status or int(figures["cornell_cycles"] is None)
    if "classroom-reference" in parts:
        figures["classroom_reference"] = classroom_script(
            "classroom_reference.py", "Japanese classroom against 16 × its samples", args.scenes)
        status = status or int(figures["classroom_reference"] is None)
    if "unwrap" in parts:
        figures["unwrap"] = unwrap_speed(args.scenes, before=args.unwrap_before)
        status = status or int(figures["unwrap"] is None)
    print("load average at the end: " + " ".join(f"{x:.2f}" for x in os.getloadavg()))
    big = figures.get("japanese_classroom", {})
    print(json.dumps({"tracer_efficiency": big.get("tracer_efficiency"), "worker_scaling": big.get("worker_scaling"),
                      "peak_rss_mb": big.get("peak_rss_mb"), "texels": big.get("texels"), "scenes": figures}))
    return status


if __name__ == "__main__":
    sys.exit(main())
