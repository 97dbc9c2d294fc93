"""Clear: undo what a bake wrote into the scene (material copies and slot links, added slots, the image, the UV
map it added, split or copied meshes and the modifiers it turned off), from the records on ``Object.photon_bake``,
and remove the raw bake kept for Refine (the EXR file itself stays: see ``images.unique_file``).
"""

from __future__ import annotations

import os

import bpy

from ..records import SOURCE_KEY
from .meshes import restore_evaluated_copy, restore_mesh
from .uv import remove_uv_layer


def is_baked(ob) -> bool:
    return ob.type == 'MESH' and getattr(ob, "photon_bake", None) is not None and ob.photon_bake.baked


def _restore_slots(ob):
    pb = ob.photon_bake
    me = ob.data
    for rec in sorted(pb.slots, key=lambda r: -r.index):
        if rec.index < len(ob.material_slots):
            slot = ob.material_slots[rec.index]
            slot.link = 'OBJECT'
            slot.material = rec.object_material
            slot.link = rec.link or 'DATA'
        lm = rec.lightmap_material
        if lm is not None and SOURCE_KEY in lm:
            bpy.data.materials.remove(lm)
    pb.slots.clear()
    if pb.added_slots_from >= 0 and me is not None:
        while len(me.materials) > pb.added_slots_from:
            me.materials.pop()
        for user in [o for o in bpy.data.objects if o.data == me]:
            user.data = me  # popping mesh slots does not shrink the objects' slot lists until data is set
    pb.added_slots_from = -1


def _remove_uv_layer(ob):
    pb = ob.photon_bake
    me = ob.data
    others = [o for o in bpy.data.objects if o is not ob and o.data == me and is_baked(o)
              and o.photon_bake.uv_layer == pb.uv_layer]
    if others:
        others[0].photon_bake.uv_layer = pb.uv_layer  # the survivor now owns the layer
    elif me is not None:
        remove_uv_layer(me, pb.uv_layer)


def _restore_split_mesh(ob):
    pb = ob.photon_bake
    me, backup = ob.data, pb.mesh_backup
    pb.mesh_backup = None
    still = [o for o in bpy.data.objects if o.data == me and is_baked(o)]
    if still:  # other baked objects still show the split mesh: they keep the backup
        for o in still:
            o.photon_bake.mesh_backup = backup
    else:
        restore_mesh(me, backup)


def clear_object(ob, keep_mesh: bool = False):
    """Undo one object's bake. ``keep_mesh`` keeps a split mesh or an evaluated copy (with its records) for a
    re-bake, whose result was baked on it."""
    pb = ob.photon_bake
    _restore_slots(ob)
    img = pb.image
    pb.image = None
    if img is not None and img.get(SOURCE_KEY) is not None:
        bpy.data.images.remove(img)
    if pb.uv_layer:
        _remove_uv_layer(ob)
    pb.uv_layer = ""
    pb.baked = False
    if keep_mesh:  # a re-bake: it has just written this object's new raw bake
        return
    remove_raw_file(ob)
    if pb.mesh_backup is not None:
        _restore_split_mesh(ob)
    if pb.original_mesh is not None or pb.disabled_modifiers:
        restore_evaluated_copy(ob)


def remove_raw_file(ob):
    """Remove the raw bake Refine reads (``Object.photon_bake.raw_file``), which only this add-on reads."""
    pb = ob.photon_bake
    if pb.raw_file:
        try:
            os.remove(bpy.path.abspath(pb.raw_file))
        except OSError:
            pass
    pb.raw_file = pb.raw_key = ""


def clear(objects=None) -> int:
    """Undo the bake on ``objects`` (default: every baked object). Returns how many were cleared."""
    obs = [o for o in (bpy.data.objects if objects is None else objects) if is_baked(o)]
    for ob in obs:
        clear_object(ob)
    return len(obs)
