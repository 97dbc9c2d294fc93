"""What a bake tells the user about its maps, one warning line per finding: objects whose map came out dark,
and objects whose texel density Max Resolution capped."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .object_map import Atlas
from .scene import MeshObject

DARK_SHARE = 0.01
"""An object whose mean map value is below this share of the median object's is reported as dark."""

CAPPED_SHARE = 0.95
"""An object whose map reached Max Resolution is reported as capped when its texel density is below this share
of the one asked for (an uncapped unwrap packs at the density asked for; only the charts' distortion, a few per
cent, makes the measured density differ)."""

NAMES_SHOWN = 50
"""Objects a warning names before it says how many more."""


class Capped(NamedTuple):
    """An object whose map Max Resolution scaled down: its ``name`` and its ``texels_per_m``, √(the texels its
    triangles cover / their world area)."""

    name: str
    texels_per_m: float


def _listed(items: list[str]) -> str:
    """The first ``NAMES_SHOWN`` of ``items``, comma-separated, and how many more there are."""
    shown = ", ".join(items[:NAMES_SHOWN])
    return shown + (f" and {len(items) - NAMES_SHOWN} more" if len(items) > NAMES_SHOWN else "")


def capped_objects(objects: list[MeshObject], atlases: list[Atlas], texels_per_m: float,
                   max_resolution: int) -> tuple[Capped, ...]:
    """The ``objects`` (with their ``atlases``) that Max Resolution scaled down: a map whose longer side is
    ``max_resolution`` and whose density is below ``CAPPED_SHARE`` of ``texels_per_m``. Objects with their own
    resolution are never capped: their size is what the user set. Sorted from the lowest density."""
    capped = []
    for obj, atlas in zip(objects, atlases):
        if obj.resolution or max(atlas.width, atlas.height) < max_resolution:
            continue
        uv = atlas.uv.astype(np.float64) * (atlas.width, atlas.height)
        e1, e2 = uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]
        texels = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]).sum()
        area_m2 = float(obj.triangle_areas().sum())
        density = float(np.sqrt(texels / area_m2)) if area_m2 > 0 else 0.0
        if density < CAPPED_SHARE * texels_per_m:
            capped.append(Capped(obj.name, density))
    return tuple(sorted(capped, key=lambda c: c.texels_per_m))


def capped_warning(capped: tuple[Capped, ...], texels_per_m: float, max_resolution: int) -> tuple[str, ...]:
    """One warning naming every capped object with its density, and what to do; none when nothing was capped."""
    if not capped:
        return ()
    names = _listed([f"'{c.name}' ({c.texels_per_m:.1f} texels/m)" for c in capped])
    return (f"{len(capped)} object(s) got fewer texels per metre than the {texels_per_m:g} asked for, because "
            f"their map would be larger than Max Resolution ({max_resolution}): {names}. Their light and shadows "
            "are blurred at that density; raise Max Resolution, give the object its own Resolution (Object ▸ "
            "Photon Bake), or split it into smaller objects.",)


def dark_objects(lightmaps: list, lit_side: str, undecided: set[str] = frozenset()) -> tuple[str, ...]:
    """The warnings naming the objects whose ``lightmaps`` (``bake.Lightmap``) are dark: an area-weighted mean
    below ``DARK_SHARE`` of the median lit object's. With ``lit_side`` ``'FRONT'`` such an object's front may
    face away from the light. With ``'AUTO'`` the lit side of every face was baked where the photons could tell:
    the dark objects among ``undecided`` (objects with regions that caught too few photons to tell,
    ``LitSides.undecided_m2``) get a line of their own, the rest are unlit on both sides."""
    names, means = [], []
    for lm in lightmaps:
        area = lm.texel_area_m2 * lm.valid
        names.append(lm.name)
        means.append(float((lm.pixels.mean(axis=-1) * area).sum() / area.sum()) if area.sum() > 0 else 0.0)
    lit = [m for m in means if m > 0]
    if not lit:
        return ()
    floor = DARK_SHARE * float(np.median(lit))
    dark = [name for m, name in sorted(zip(means, names)) if m < floor]
    if lit_side != "AUTO":
        return _dark_line(dark, "on the front of their faces: with Lit Side 'Front' only the side a face's "
                                "normal points to is baked, so if one renders black its normals probably point "
                                "away from the light (set Lit Side to 'Auto', or Mesh ▸ Normals ▸ Recalculate "
                                "Outside), or it is enclosed by other geometry")
    thin = [name for name in dark if name in undecided]
    return (*_dark_line([name for name in dark if name not in undecided],
                        "on either side of their faces: they are enclosed by other geometry, or no light reaches "
                        "them"),
            *_dark_line(thin, "on the front of their faces, and too little light reached their back to tell "
                              "whether it is lit (they are small or dimly lit): raise Photons, or flip their "
                              "normals if they face away from the light"))


def _dark_line(dark: list[str], why: str) -> tuple[str, ...]:
    if not dark:
        return ()
    names = _listed([f"'{name}'" for name in dark])
    return (f"{len(dark)} object(s) get almost no light {why} ({names}).",)
