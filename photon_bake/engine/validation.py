"""The one check of a bake's input: settings and scene, before any work starts.

``validate`` raises ``BakeError`` with a message that names the object, says what is wrong and what to do; the
Blender glue calls it before it touches the scene and shows the message as it is. Every other pass may assume
what is checked here.
"""

from __future__ import annotations

import numpy as np

from .errors import BakeError
from .estimators import ESTIMATORS
from .executor import check_scheduler
from .scene import MeshObject, Scene
from .settings import DENOISERS, GATHER_MODES, LIT_SIDES, SURVIVAL_RULES, BakeSettings, PostSettings

MIN_RESOLUTION = 4
"""Smallest lightmap width or height in texels."""

MAX_RESOLUTION = 16384
"""Largest lightmap width or height in texels."""

UV_TOLERANCE = 1e-4
"""How far lightmap UVs of the user's own may stray outside [0, 1] (float rounding in other tools' exports)
before they are an error; within it they are clamped."""


def validate(scene: Scene, settings: BakeSettings) -> None:
    """Raise ``BakeError`` for settings or scene content the bake cannot handle."""
    validate_settings(settings)
    if not scene.objects:
        raise BakeError("There are no mesh objects to bake.")
    if not any(o.bake for o in scene.objects):
        raise BakeError("No object is included in the bake: include at least one mesh.")
    for index, obj in enumerate(scene.objects):
        _validate_object(scene, index, obj)
    if not scene.emits_light():
        raise BakeError("The scene emits no light: add a light, an emissive material or a world colour.")


def validate_settings(settings: BakeSettings) -> None:
    """Raise ``BakeError`` for settings outside their ranges."""
    if settings.method not in ESTIMATORS:
        raise BakeError(f"Unknown method {settings.method!r}: use one of {', '.join(ESTIMATORS)}.")
    if settings.survival not in SURVIVAL_RULES:
        raise BakeError(f"Unknown survival rule {settings.survival!r}: use one of {', '.join(SURVIVAL_RULES)}.")
    if settings.gather not in GATHER_MODES:
        raise BakeError(f"Unknown gather mode {settings.gather!r}: use one of {', '.join(GATHER_MODES)}.")
    if settings.lit_side not in LIT_SIDES:
        raise BakeError(f"Unknown lit side {settings.lit_side!r}: use one of {', '.join(LIT_SIDES)}.")
    if settings.direct_samples < 1 or settings.gather_samples < 1:
        raise BakeError("The direct and gather samples per texel must be at least 1.")
    if settings.photons < 1:
        raise BakeError("The photon count must be at least 1.")
    if settings.batch_photons < 1:
        raise BakeError("The photons per batch must be at least 1.")
    if settings.max_bounces < 0:
        raise BakeError("The maximum bounce count must be zero or more.")
    if settings.workers < 0:
        raise BakeError("The worker count must be zero (one per core) or more.")
    check_scheduler(settings.scheduler)
    if not MIN_RESOLUTION <= settings.max_resolution <= MAX_RESOLUTION:
        raise BakeError(f"Maximum resolution {settings.max_resolution} is outside "
                        f"{MIN_RESOLUTION}–{MAX_RESOLUTION}.")
    if not (np.isfinite(settings.texels_per_unit) and settings.texels_per_unit > 0):
        raise BakeError("Texels per metre must be positive.")
    if settings.padding < 0:
        raise BakeError("Padding must be zero or more texels.")
    validate_post(settings.post)


def validate_post(post: PostSettings) -> None:
    """Raise ``BakeError`` for post-pass settings the post-passes cannot run (also before a Refine)."""
    if post.denoiser not in DENOISERS:
        raise BakeError(f"Unknown denoiser {post.denoiser!r}: use one of {', '.join(DENOISERS)}.")
    if not (np.isfinite(post.denoise_strength) and post.denoise_strength >= 0):
        raise BakeError("The denoise strength must be zero (off) or more.")
    if post.denoiser == "OIDN":
        from .post.oidn import OIDN_HELP, oidn_available
        if not oidn_available():
            raise BakeError(OIDN_HELP)


def _validate_object(scene: Scene, index: int, obj: MeshObject) -> None:
    name = obj.name
    if len(obj.triangles) == 0:
        raise BakeError(f"Object '{name}' has no faces: remove it from the bake or give it geometry.")
    if not np.isfinite(obj.positions).all():
        raise BakeError(f"Object '{name}' has vertices with NaN or infinite coordinates: fix or delete them.")
    if obj.triangles.min() < 0 or obj.triangles.max() >= len(obj.positions):
        raise BakeError(f"Object '{name}' has triangles that index missing vertices.")
    if not (np.isfinite(obj.albedo).all() and np.isfinite(obj.emission).all()):
        raise BakeError(f"Object '{name}' has a material with NaN or infinite colour values.")
    if not obj.bake:
        return
    if obj.resolution != 0 and not MIN_RESOLUTION <= obj.resolution <= MAX_RESOLUTION:
        raise BakeError(f"Object '{name}': lightmap resolution {obj.resolution} is outside "
                        f"{MIN_RESOLUTION}–{MAX_RESOLUTION}; use 0 (automatic) or a size in that range.")
    if not obj.triangle_areas().sum() > 0:
        raise BakeError(f"Object '{name}' has zero surface area: every face is degenerate.")
    if obj.lightmap_uv is not None:
        _validate_uv(name, obj.lightmap_uv)
    if obj.unwrap_like is not None:
        like = obj.unwrap_like
        other = scene.objects[like] if 0 <= like < len(scene.objects) and like != index else None
        if (other is None or not other.bake or other.unwrap_like is not None or other.lightmap_uv is not None
                or not np.array_equal(other.triangles, obj.triangles)):
            raise BakeError(f"Object '{name}' is to reuse the unwrap of object {like}, which is not a baked "
                            "object with the same triangles that unwraps on its own.")


def _validate_uv(name: str, uv: np.ndarray) -> None:
    if not np.isfinite(uv).all():
        raise BakeError(f"Object '{name}': its lightmap UV map has NaN or infinite coordinates; fix the UV map or "
                        "let photon_bake unwrap the object.")
    lo, hi = uv.reshape(-1, 2).min(axis=0), uv.reshape(-1, 2).max(axis=0)
    if lo.min() < -UV_TOLERANCE or hi.max() > 1 + UV_TOLERANCE:
        raise BakeError(f"Object '{name}': its lightmap UVs reach outside [0, 1] (u {lo[0]:.4g} to {hi[0]:.4g}, "
                        f"v {lo[1]:.4g} to {hi[1]:.4g}); pack the UV islands into the unit square "
                        "(UV ▸ Pack Islands) or let photon_bake unwrap the object.")
