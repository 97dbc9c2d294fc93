"""Mesh objects → world-space triangles of their evaluated mesh (modifiers, shape keys and armatures applied), with
the loop, polygon and material slot of every triangle, the user's lightmap UVs where they are used, and what the
bake must know about the mesh: mirrored, topology changed by modifiers, zero-area faces.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import compat
from ..records import ExtractError
from .materials import original_material

DEGENERATE_AREA = 1e-14
"""A triangle is degenerate (zero-area) below this area in units of the object's extent squared (at least 1 m):
the unwrap leaves it out of the charts and it gets no texels."""


@dataclass(frozen=True)
class MeshRead:
    """One object's evaluated mesh as the bake needs it.

    ``positions``: (V, 3) float64 world space, metres. ``tri_verts``: (T, 3) int32 vertex of each corner, wound so
    that the rendered front face is counter-clockwise (reversed for mirrored objects). ``tri_loops``: (T, 3) int32
    loop of each corner in the evaluated mesh, in the same order. ``tri_poly``, ``tri_material``: (T,) int32
    polygon and material slot. ``materials``: the user's material per slot. ``lightmap_uv``: (T, 3, 2) float32
    per-corner UVs of the user's UV map, or None. ``corner_normals``: (T, 3, 3) float32 world-space shading normal
    at each corner (smooth shading, sharp edges and custom normals as Blender renders them; not normalised).
    ``topology``: (vertices, edges, polygons, loops) of the
    evaluated mesh. ``changes_topology``: the evaluated mesh is not the object's own mesh corner for corner.
    """

    positions: np.ndarray
    tri_verts: np.ndarray
    tri_loops: np.ndarray
    tri_poly: np.ndarray
    tri_material: np.ndarray
    materials: tuple
    lightmap_uv: np.ndarray | None
    corner_normals: np.ndarray
    topology: tuple[int, int, int, int]
    changes_topology: bool
    mirrored: bool

    def triangle_areas(self) -> np.ndarray:
        """(T,) float64 world areas in m²."""
        c = self.positions[self.tri_verts]
        return 0.5 * np.linalg.norm(np.cross(c[:, 1] - c[:, 0], c[:, 2] - c[:, 0]), axis=1)

    def degenerate(self) -> np.ndarray:
        """(T,) bool: triangles of zero area (see ``DEGENERATE_AREA``); non-finite ones are not degenerate but
        invalid, which the engine's validation reports."""
        finite = self.positions[np.isfinite(self.positions).all(axis=1)]
        extent = max(float(np.abs(finite).max(initial=0.0)), 1.0)
        areas = self.triangle_areas()
        return np.isfinite(areas) & (areas <= DEGENERATE_AREA * extent ** 2)


def topology_of(me) -> tuple[int, int, int, int]:
    return (len(me.vertices), len(me.edges), len(me.polygons), len(me.loops))


def loop_vertex_index(me) -> np.ndarray:
    v = np.empty(len(me.loops), np.int32)
    me.loops.foreach_get("vertex_index", v)
    return v


def _triangle_field(me, name: str, width: int) -> np.ndarray:
    out = np.empty(len(me.loop_triangles) * width, np.int32)
    me.loop_triangles.foreach_get(name, out)
    return out.reshape(-1, width) if width > 1 else out


def normal_matrix(m: np.ndarray) -> np.ndarray:
    """(3, 3) the matrix that takes object-space normals to world space for the linear part ``m`` (3, 3): the
    inverse transpose up to a positive factor (the cofactor matrix, times the sign of the determinant), which
    also exists for a flattening scale of 0. Under a mirroring ``m`` it keeps the rendered side: Blender and
    Cycles flip the geometric normal of a mirrored object, not the shading normals."""
    cofactor = np.stack([np.cross(m[:, 1], m[:, 2]), np.cross(m[:, 2], m[:, 0]), np.cross(m[:, 0], m[:, 1])], axis=1)
    return cofactor if np.linalg.det(m) >= 0 else -cofactor


def read_mesh(ob, depsgraph, uv_name: str | None = None) -> MeshRead:
    """Read ``ob``'s evaluated mesh; ``uv_name``: also read that UV map (an ``ExtractError`` when missing)."""
    ob_eval = ob.evaluated_get(depsgraph)
    me = ob_eval.to_mesh()
    try:
        me.calc_loop_triangles()
        m = np.array(ob_eval.matrix_world, dtype=np.float64)
        positions = compat.mesh_positions(me).astype(np.float64) @ m[:3, :3].T + m[:3, 3]
        tri_verts = _triangle_field(me, "vertices", 3)
        tri_loops = _triangle_field(me, "loops", 3)
        tri_material = _triangle_field(me, "material_index", 1)
        tri_poly = compat.loop_triangle_polygons(me)
        # A negative scale reverses the world-space winding; Blender and Cycles keep the rendered front face, so
        # the corners are reversed to keep it counter-clockwise (loops with them, so UVs stay per corner).
        mirrored = bool(np.linalg.det(m[:3, :3]) < 0)
        if mirrored:
            tri_verts = np.ascontiguousarray(tri_verts[:, ::-1])
            tri_loops = np.ascontiguousarray(tri_loops[:, ::-1])
        loop_normals = np.empty(len(me.loops) * 3, np.float32)
        me.corner_normals.foreach_get("vector", loop_normals)
        world_normals = loop_normals.reshape(-1, 3).astype(np.float64) @ normal_matrix(m[:3, :3]).T
        corner_normals = world_normals.astype(np.float32)[tri_loops]
        uv = None
        if uv_name is not None:
            layer = me.uv_layers.get(uv_name)
            if layer is None:
                raise ExtractError(f"Object '{ob.name}' has no UV map '{uv_name}' to bake into (Unwrap: Existing "
                                   "UV map): add it, or switch Unwrap to xatlas")
            loop_uv = np.empty(len(me.loops) * 2, np.float32)
            layer.uv.foreach_get("vector", loop_uv)
            uv = loop_uv.reshape(-1, 2)[tri_loops]
        topology = topology_of(me)
        changes = topology != topology_of(ob.data) or not np.array_equal(loop_vertex_index(me),
                                                                         loop_vertex_index(ob.data))
        materials = tuple(original_material(ob, i, sl.material) for i, sl in enumerate(ob_eval.material_slots))
    finally:
        ob_eval.to_mesh_clear()
    return MeshRead(positions=positions, tri_verts=tri_verts, tri_loops=tri_loops, tri_poly=tri_poly,
                    tri_material=tri_material, materials=materials, lightmap_uv=uv,
                    corner_normals=corner_normals, topology=topology,
                    changes_topology=changes, mirrored=mirrored)


def render_modifiers(ob) -> tuple[str, ...]:
    """Names of the modifiers that take part in the evaluated mesh."""
    return tuple(md.name for md in ob.modifiers if md.show_viewport)
