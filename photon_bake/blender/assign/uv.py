"""Lightmap UVs → the mesh: the engine's per-corner UVs as per-loop UVs, and the UV map that holds them (the
user's active and render UV maps stay as they were).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..records import AssignError

UV_TOLERANCE = 1e-6
"""How far two corners of one loop may disagree before the polygon must be split (float rounding only)."""

MAX_UV_LAYERS = 8
"""Blender's limit of UV maps per mesh."""


@dataclass(frozen=True)
class LoopUVs:
    """Per-loop UVs (L, 2) float32 of a mesh, and the polygons whose corners got different UVs (xatlas cut them
    along a diagonal, which one UV per loop cannot store): those must be split before the UVs are written."""

    uv: np.ndarray
    split_polygons: np.ndarray


def loop_uvs(object_name: str, tri_loops: np.ndarray, tri_poly: np.ndarray, corner_uv, n_loops: int) -> LoopUVs:
    """Per-loop UVs from the engine's (T, 3, 2) per-corner UVs of triangles with loops ``tri_loops``."""
    uv = np.asarray(corner_uv, dtype=np.float32).reshape(-1, 3, 2)
    if len(uv) != len(tri_loops):
        raise AssignError(f"Object '{object_name}': the engine returned UVs for {len(uv)} triangles, the mesh has "
                          f"{len(tri_loops)}")
    out = np.zeros((n_loops, 2), np.float32)
    out[tri_loops.ravel()] = uv.reshape(-1, 2)
    diff = np.abs(out[tri_loops] - uv).max(axis=2)  # (T, 3)
    bad_tris = np.nonzero(diff.max(axis=1) > UV_TOLERANCE)[0]
    return LoopUVs(out, np.unique(tri_poly[bad_tris]))


def uv_state(me):
    """The names of the active and the render UV maps."""
    active = me.uv_layers.active.name if me.uv_layers.active is not None else None
    render = next((layer.name for layer in me.uv_layers if layer.active_render), None)
    return active, render


def restore_uv_state(me, state):
    active, render = state
    if active is not None and active in me.uv_layers:
        me.uv_layers.active = me.uv_layers[active]
    if render is not None and render in me.uv_layers:
        me.uv_layers[render].active_render = True


def write_uv_layer(me, name: str, loop_uv: np.ndarray) -> bool:
    """Write ``loop_uv`` into ``me``'s UV map ``name`` (created if missing), keeping the active and render UV
    maps. Returns whether the layer was created."""
    state = uv_state(me)
    layer = me.uv_layers.get(name)
    created = layer is None
    if created:
        if len(me.uv_layers) >= MAX_UV_LAYERS:
            raise AssignError(f"Mesh '{me.name}' already has {MAX_UV_LAYERS} UV maps (Blender's limit): remove "
                              f"one to add '{name}'")
        layer = me.uv_layers.new(name=name, do_init=False)
    layer.uv.foreach_set("vector", np.ascontiguousarray(loop_uv, dtype=np.float32).ravel())
    restore_uv_state(me, state)
    me.update()
    return created


def remove_uv_layer(me, name: str):
    """Remove the UV map ``name`` the bake added, keeping the active and render UV maps."""
    layer = me.uv_layers.get(name)
    if layer is not None:
        state = uv_state(me)
        me.uv_layers.remove(layer)
        restore_uv_state(me, state)
