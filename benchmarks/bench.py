"""Engine benchmark: bakes the Cornell box and the Japanese classroom (103 832 triangles) and prints figures.

For each scene, from one run: wall time per pass (and rays per gathering pass), ray segments per second of the
photon tracer in one process, raw embreex rays per second on the very same rays (same triangles, same batch
size), their ratio, the same for each gathering pass (``TexelGatherer`` on whole chunks of texel sample points
against raw embreex with the same calls: closest-hit probes and occlusion shadow rays for the direct pass,
closest hits for the final gather), photons per second with one worker and with all workers (end to end and in
the steady state; best of three alternating runs, beside raw embreex in one and in as many processes), and peak
memory. The last line is JSON:
``tracer_efficiency``, ``worker_scaling``, ``peak_rss_mb``, ``texels`` (of the large scene) and every figure per
scene. Usage: ``make bench`` (or ``python benchmarks/bench.py [--photons N] [--scenes DIR]``).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import resource
import sys
import tempfile
import time

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[1]
sys.path[:0] = [str(REPO), str(REPO / "benchmarks"), str(REPO / "tools")]

from glb_scene import load_glb  # noqa: E402
from cornell_box import cornell_box_scene  # noqa: E402
from photon_bake.engine.bake import bake  # noqa: E402
from photon_bake.engine.gather import CHANNELS, PASSES, TexelGatherer  # noqa: E402
from photon_bake.engine.object_map import ObjectMap, per_triangle_map  # noqa: E402
from photon_bake.engine.plan import TracePlan, TraceRules  # noqa: E402
from photon_bake.engine.rasterize import rasterize  # noqa: E402
from photon_bake.engine.settings import BakeSettings  # noqa: E402
from photon_bake.engine.tally import FluxTally  # noqa: E402
from photon_bake.engine.transport import PhotonTracer  # noqa: E402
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
                      chunks: int = 3, rounds: int = 5) -> dict:
    """Rays/s of one gathering pass (``TexelGatherer.run_chunk`` on ``chunks`` chunks spread over the maps) vs raw
    ``embree.run`` with the very same arguments (the direct pass: its buried-point probes, closest-hit queries,
    and its shadow rays, occlusion queries; the final gather: closest hits), alternately in this process's CPU
    time; medians of ``rounds``. A chunk's random stream is fixed by its index, so the rays recorded in the
    warm-up are exactly those of every timed round."""
    gatherer = TexelGatherer(plan, kind, per_texel, irradiance)
    bounds = gatherer.sampler.bounds
    picked = [int(c) for c in np.unique(np.linspace(0, len(bounds) - 2, chunks).round())]
    recorder = RecordingCalls(gatherer.embree)
    gatherer.embree = recorder
    for chunk in picked:  # warm-up and ray capture
        gatherer.run_chunk(chunk, FluxTally(plan.texel_count, CHANNELS))
    gatherer.embree = recorder.scene
    calls = recorder.calls
    ray_count = sum(len(o) for o, _, _ in calls)
    shadow = sum(len(o) for o, _, kw in calls if kw.get("query") == "OCCLUDED")
    gathered, raw = [], []
    tally = FluxTally(plan.texel_count, CHANNELS)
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
        kinds = PASSES if settings.gathers_final else ("direct",)
        for kind in kinds:
            per_texel = settings.direct_samples if kind == "direct" else settings.gather_samples
            energy = np.ones((gather_plan.texel_count + 1, 3)) if kind == "final" else None
            gathering[kind] = gather_efficiency(gather_plan, kind, per_texel, energy)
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


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--photons", type=int, default=4_000_000, help="photons per bake (default 4 M)")
    parser.add_argument("--scaling-photons", type=int, default=16_000_000,
                        help="photons for each 1-worker and all-workers run (default 16 M)")
    parser.add_argument("--scenes", default=str(REPO.parent / "shared" / "scenes"),
                        help="folder of the shared test scenes")
    args = parser.parse_args(argv)
    print(f"machine: {os.cpu_count()} cores, Python {sys.version.split()[0]}, numpy {np.__version__}")
    figures = {}
    figures["cornell_box"] = run_scene(
        "Cornell box", cornell_box_scene(),
        BakeSettings(photons=args.photons, texels_per_unit=200, max_resolution=256), 1_000_000,
        args.scaling_photons)
    classroom = pathlib.Path(args.scenes) / "japanese-classroom" / "japanese_classroom.glb"
    if not classroom.exists():
        print(f"error: {classroom} not found (pass --scenes)", file=sys.stderr)
        return 1
    scene = load_glb(str(classroom))
    # the 221 m outdoor ground quad would make the sun's photon disk (the scene's bounding sphere) 150 m wide,
    # so almost every photon would land outside the 47 m building
    scene.objects = [o for o in scene.objects if o.name != "Floor_035"]
    scene.world_radiance = np.array([0.3, 0.35, 0.45])  # stands in for the sunsky's sky
    figures["japanese_classroom"] = run_scene(
        "Japanese classroom", scene,
        BakeSettings(photons=args.photons, texels_per_unit=40, max_resolution=1024), 1_000_000,
        args.scaling_photons)
    big = figures["japanese_classroom"]
    print(json.dumps({"tracer_efficiency": big["tracer_efficiency"], "worker_scaling": big["worker_scaling"],
                      "peak_rss_mb": big["peak_rss_mb"], "texels": big["texels"], "scenes": figures}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
