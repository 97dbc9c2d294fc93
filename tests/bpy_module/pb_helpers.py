"""What several bpy-module test files share: a snapshot of everything a bake may change, results made by hand
(so the glue is tested without the photon engine), a bake through them, and the flux a lightmap holds."""

from __future__ import annotations

import types

import bpy
import numpy as np

from photon_bake.blender.assign import assign
from photon_bake.blender.assign.stats import store_stats
from photon_bake.blender.extract import extract


def snapshot():
    """Everything a bake may change, as plain data."""
    obs = {}
    for ob in bpy.data.objects:
        entry = {"type": ob.type}
        if ob.type == 'MESH':
            me = ob.data
            entry["mesh"] = me.name
            entry["topology"] = (len(me.vertices), len(me.edges), len(me.polygons), len(me.loops))
            entry["modifiers"] = [(md.name, md.type, md.show_viewport, md.show_render) for md in ob.modifiers]
            entry["slots"] = [(sl.link, sl.material.name if sl.material else None) for sl in ob.material_slots]
            entry["mesh_materials"] = [m.name if m else None for m in me.materials]
            entry["uv"] = [(l.name, l.active, l.active_render) for l in me.uv_layers]
            entry["image"] = ob.photon_bake.image.name if ob.photon_bake.image else None
        obs[ob.name] = entry
    mats = {m.name: len(m.node_tree.nodes) if m.node_tree else 0 for m in bpy.data.materials}
    return {"objects": obs, "materials": mats, "images": sorted(i.name for i in bpy.data.images),
            "meshes": sorted(m.name for m in bpy.data.meshes)}


def fake_result(extracted, value=(0.25, 0.5, 1.0), size=8, marker=True):
    """A BakeResult-like object: UVs derived from loop indices (no conflicts), constant pixels (but for one
    marker texel with values > 1 and small values when ``marker``)."""
    lms = []
    for t in extracted.targets:
        n_loops = t.bake_topology[3]
        loop_uv = np.stack([(np.arange(n_loops) % 7) / 7.0, (np.arange(n_loops) // 7 % 7) / 7.0], axis=1)
        uv = loop_uv[t.tri_loops].astype(np.float32)
        px = np.empty((size, size, 3), np.float32)
        px[:] = value
        if marker:
            px[0, 0] = (10.0, 0.1, 3.5)  # > 1 and small values must survive the EXR round trip
        lms.append(types.SimpleNamespace(name=t.object_name, width=size, height=size, uv=uv, pixels=px,
                                         covered=np.ones((size, size), bool)))
    stats = types.SimpleNamespace(photons=1000, ray_segments=2500, seconds={"unwrap": 0.1, "photons": 0.5},
                                  rays={}, photons_per_second=2000.0, texels=size * size * len(lms), workers=1,
                                  post_seconds={}, noise=0.0, flipped_m2=0.0, capped=())
    return types.SimpleNamespace(lightmaps=lms, stats=stats, warnings=(), raw=())


def fake_bake(context, **kw):
    """Extract, assign a ``fake_result`` and store its stats. Returns (extracted, result, assign warnings)."""
    extracted = extract(context)
    result = fake_result(extracted, **kw)
    warnings = assign(context, extracted, result)
    store_stats(context.scene, result.stats, 0.01, len(extracted.targets))
    return extracted, result, warnings


def flux(lightmap) -> np.ndarray:
    """(3,) W: the flux a PHYSICAL map holds, Σ π·(E/π)·texel area over covered texels."""
    px = np.asarray(lightmap.pixels, np.float64)
    area = np.where(lightmap.covered, lightmap.texel_area_m2, 0.0)
    return np.pi * (px * area[..., None]).reshape(-1, 3).sum(axis=0)
