"""The figures of the last bake → ``Scene.photon_bake.stat_*`` (shown under Photon Bake ▸ Last Bake)."""

from __future__ import annotations

from ..properties import PASSES, POST_PASSES, RAY_PASSES, TRACE_PASSES


def store_stats(scene, stats, assign_seconds: float, n_objects: int):
    """Store the engine's ``BakeStats`` and the assign stage's seconds. A pass the bake did not run (the gathering
    passes of a PAPER bake, say) stores 0 seconds and 0 rays."""
    s = scene.photon_bake
    seconds, rays = dict(stats.seconds), dict(stats.rays)
    s.stat_photons = float(stats.photons)
    s.stat_ray_segments = float(stats.ray_segments)
    s.stat_photons_per_second = float(stats.photons_per_second)
    s.stat_texels = float(stats.texels)
    s.stat_workers = int(stats.workers)
    s.stat_objects = n_objects
    for name in PASSES:
        setattr(s, f"stat_seconds_{name}", float(seconds.get(name, 0.0)))
    store_post_stats(scene, stats)
    s.stat_noise = float(stats.noise)
    s.stat_flipped_m2 = float(stats.flipped_m2)
    s.stat_capped = "\n".join(f"{c.name}\t{c.texels_per_m:.1f}" for c in stats.capped)
    for name in RAY_PASSES:
        setattr(s, f"stat_rays_{name}", float(rays.get(name, 0)))
    s.stat_seconds_trace = float(sum(seconds.get(name, 0.0) for name in TRACE_PASSES))
    s.stat_seconds_assign = assign_seconds
    s.stat_seconds_total = float(sum(seconds.values())) + assign_seconds
    s.has_stats = True


def store_post_stats(scene, stats):
    """Store the post-passes' seconds of a bake's or a Refine's ``BakeStats``: their wall-clock time and each
    one's CPU seconds in the workers."""
    s = scene.photon_bake
    s.stat_seconds_post = float(stats.seconds.get("post", 0.0))
    for name in POST_PASSES:
        setattr(s, f"stat_seconds_{name}", float(stats.post_seconds.get(name, 0.0)))
