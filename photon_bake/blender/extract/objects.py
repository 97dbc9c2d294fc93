"""Which objects the bake reads: the meshes that get a lightmap, the meshes that only occlude, reflect and emit,
and the lights, by render visibility, selection and Object ▸ Photon Bake ▸ Bake Lightmap.
"""

from __future__ import annotations

from dataclasses import dataclass

NON_MESH_TYPES = ('CURVE', 'SURFACE', 'FONT', 'META', 'CURVES', 'POINTCLOUD', 'VOLUME')
"""Geometry object types the bake does not read (it warns about them)."""


@dataclass(frozen=True)
class Chosen:
    """Original (not evaluated) objects in view-layer order."""

    baked: tuple
    occluders: tuple
    lights: tuple


def renders(ob) -> bool:
    """Whether an object shows up in renders (its own and its collections' render visibility)."""
    if ob.hide_render:
        return False
    cols = ob.users_collection
    return not cols or any(not getattr(c, "hide_render", False) for c in cols)


def choose_objects(view_layer, settings, depsgraph, warnings: list) -> Chosen:
    """The objects to read. Objects the depsgraph did not evaluate (disabled in viewports) are left out with a
    warning: their transform and modifiers are unknown."""
    baked, occluders, lights = [], [], []
    for ob in view_layer.objects:
        if not renders(ob):
            continue
        if ob.type in ('MESH', 'LIGHT') and not ob.evaluated_get(depsgraph).is_evaluated:
            warnings.append(f"Object '{ob.name}' is disabled in viewports (monitor icon) and is ignored by "
                            "the bake; enable it to include it")
            continue
        if ob.instance_type == 'COLLECTION' and ob.instance_collection is not None:
            warnings.append(f"Object '{ob.name}' instances collection '{ob.instance_collection.name}'; "
                            "collection instances are ignored by the bake (Make Instances Real to include them)")
        if ob.type == 'MESH':
            wanted = ob.photon_bake.include and (settings.selection == 'ALL' or ob.select_get())
            (baked if wanted else occluders).append(ob)
        elif ob.type == 'LIGHT':
            lights.append(ob)
        elif ob.type in NON_MESH_TYPES:
            warnings.append(f"Object '{ob.name}' ({ob.type}) is not a mesh and is ignored by the bake")
    return Chosen(tuple(baked), tuple(occluders), tuple(lights))
