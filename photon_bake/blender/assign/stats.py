"""The figures of the last bake → ``Scene.photon_bake.stat_*`` (shown under Photon Bake ▸ Last Bake)."""

from __future__ import annotations

from ..properties import STAGES


def store_stats(scene, stats, assign_seconds: float, n_objects: int):
    """Store the engine's ``BakeStats`` and the assign stage's seconds."""
    s = scene.photon_bake
    seconds = dict(stats.seconds)
    s.stat_photons = float(stats.photons)
    s.stat_ray_segments = float(stats.ray_segments)
    s.stat_photons_per_second = float(stats.photons_per_second)
    s.stat_texels = float(stats.texels)
    s.stat_workers = int(stats.workers)
    s.stat_objects = n_objects
    for stage, passes in STAGES.items():
        setattr(s, f"stat_seconds_{stage}", float(sum(seconds.get(name, 0.0) for name in passes)))
    s.stat_seconds_assign = assign_seconds
    s.stat_seconds_total = float(sum(seconds.values())) + assign_seconds
    s.has_stats = True
