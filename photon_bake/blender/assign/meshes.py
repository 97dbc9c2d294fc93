"""The mesh changes a bake may need, each restorable: the evaluated mesh baked into a copy that replaces the
object's mesh (modifiers that change the topology, turned off meanwhile), n-gons split into the triangles the
engine baked, and putting the originals back.
"""

from __future__ import annotations

import bpy
import numpy as np

from ..records import SOURCE_KEY, AssignError

_FIELD = "\t"


def use_evaluated_copy(ob, modifiers) -> None:
    """Give ``ob`` a copy of its evaluated mesh with ``modifiers`` applied, and turn those modifiers off for the
    viewport and render; the object's own mesh and the modifiers' switches are recorded on ``ob.photon_bake``."""
    pb = ob.photon_bake
    depsgraph = bpy.context.evaluated_depsgraph_get()
    copy = bpy.data.meshes.new_from_object(ob.evaluated_get(depsgraph), preserve_all_data_layers=True,
                                           depsgraph=depsgraph)
    copy.name = f"{ob.data.name} [PhotonBake {ob.name}]"
    copy[SOURCE_KEY] = ob.data.name
    pb.original_mesh = ob.data
    lines = []
    for name in modifiers:
        md = ob.modifiers[name]
        lines.append(_FIELD.join((name, str(int(md.show_viewport)), str(int(md.show_render)))))
        md.show_viewport = md.show_render = False
    pb.disabled_modifiers = "\n".join(lines)
    ob.data = copy


def restore_evaluated_copy(ob) -> None:
    """Undo ``use_evaluated_copy``: the object's own mesh and its modifiers' switches back, the copy removed."""
    pb = ob.photon_bake
    original = pb.original_mesh
    for line in filter(None, pb.disabled_modifiers.split("\n")):
        name, viewport, render = line.split(_FIELD)
        md = ob.modifiers.get(name)
        if md is not None:
            md.show_viewport, md.show_render = viewport == "1", render == "1"
    pb.disabled_modifiers = ""
    pb.original_mesh = None
    if original is None:
        return
    copy = ob.data
    ob.data = original
    if copy is not None and copy is not original and copy.get(SOURCE_KEY) is not None and copy.users == 0:
        bpy.data.meshes.remove(copy)


def backup_mesh(me):
    """A fake-user copy of ``me`` from before a split, tagged with the mesh's name."""
    backup = me.copy()
    backup.name = f"{me.name} [PhotonBake original]"
    backup.use_fake_user = True
    backup[SOURCE_KEY] = me.name
    return backup


def restore_mesh(me, backup):
    """Put the pre-split copy of a mesh back in place of ``me`` for every object using it, under its name."""
    name = me.name
    for user in [o for o in bpy.data.objects if o.data == me]:
        user.data = backup
    bpy.data.meshes.remove(me)
    backup.name = name
    backup.use_fake_user = False
    if SOURCE_KEY in backup:
        del backup[SOURCE_KEY]


def split_polygons(me, tri_loops: np.ndarray, tri_poly: np.ndarray, bad_polys: np.ndarray) -> np.ndarray:
    """Replace the polygons ``bad_polys`` of ``me`` by exactly the triangles the engine baked (so each corner
    can hold its own UV), keeping face and corner attributes. Returns the new (T, 3) loop index per corner."""
    import bmesh

    loop_vert = np.empty(len(me.loops), np.int32)
    me.loops.foreach_get("vertex_index", loop_vert)
    tri_verts = loop_vert[tri_loops]
    bad_set = set(int(p) for p in bad_polys)
    bm = bmesh.new()
    try:
        bm.from_mesh(me)
        bm.faces.ensure_lookup_table()
        bm.verts.ensure_lookup_table()
        old_faces = list(bm.faces)
        new_face = {}
        for t in np.nonzero(np.isin(tri_poly, bad_polys))[0]:
            f = old_faces[int(tri_poly[t])]
            by_vert = {loop.vert.index: loop for loop in f.loops}
            nf = bm.faces.new([bm.verts[int(v)] for v in tri_verts[t]], f)
            for loop in nf.loops:
                loop.copy_from(by_vert[loop.vert.index])
            new_face[int(t)] = nf
        for p in sorted(bad_set, reverse=True):
            bm.faces.remove(old_faces[p])
        bm.faces.index_update()
        old_to_new = np.full(len(old_faces), -1, np.int64)
        for i, f in enumerate(old_faces):
            if i not in bad_set:
                old_to_new[i] = f.index
        tri_new_poly = old_to_new[tri_poly]
        for t, nf in new_face.items():
            tri_new_poly[t] = nf.index
        bm.to_mesh(me)
    finally:
        bm.free()
    me.update()
    return _corner_loops(me, tri_new_poly, tri_verts)


def _corner_loops(me, tri_poly: np.ndarray, tri_verts: np.ndarray) -> np.ndarray:
    """(T, 3) loop of each (polygon, vertex) corner of ``me``, found by sorting (polygon, vertex) keys."""
    n_poly = len(me.polygons)
    total = np.empty(n_poly, np.int64)
    me.polygons.foreach_get("loop_total", total)  # Blender stores each polygon's loops in one run, in order
    loop_vert = np.empty(len(me.loops), np.int64)
    me.loops.foreach_get("vertex_index", loop_vert)
    loop_poly = np.repeat(np.arange(n_poly, dtype=np.int64), total)
    n_vert = max(len(me.vertices), 1)
    keys = loop_poly * n_vert + loop_vert
    order = np.argsort(keys, kind="stable")
    want = (tri_poly[:, None] * n_vert + tri_verts.astype(np.int64)).ravel()
    pos = np.minimum(np.searchsorted(keys[order], want), len(order) - 1)
    if not (keys[order][pos] == want).all():
        raise AssignError(f"Mesh '{me.name}': could not match the split triangles to its corners")
    return order[pos].reshape(-1, 3).astype(np.int32)
