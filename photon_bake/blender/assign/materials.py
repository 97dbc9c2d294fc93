"""Lightmaps → the materials: object-linked copies of each slot's material whose surface is an emission of
albedo × lightmap (PHYSICAL maps, E/π) or of the lightmap itself (PAPER maps, which hold reflected light), plus
the material's own emission. The user's materials are never edited.
"""

from __future__ import annotations

import bpy
import numpy as np

from .. import compat
from ..extract.materials import DEFAULT_ALBEDO, MaterialReader, follow, original_material, output_surface
from ..records import SOURCE_KEY

NODE_PREFIX = "PhotonBake"
"""Name and label prefix of the nodes the bake adds to a material copy."""


def shows_albedo_times_map(method: str) -> bool:
    """Whether a map of ``method`` is shown as albedo × map: a PHYSICAL map holds incident light (E/π); a PAPER
    photon deposits light colour × surface colour, so a PAPER map already holds reflected light."""
    return method != "PAPER"


def _albedo_source(nt, reader: MaterialReader, what: str):
    """(socket to link the albedo from or None, constant RGB or None) in a material copy's node tree."""
    node = output_surface(nt)
    if node is None:
        return None, np.array(DEFAULT_ALBEDO)
    if node.type in ('BSDF_PRINCIPLED', 'BSDF_DIFFUSE'):
        src, src_out = follow(compat.socket(node, "Base Color", "Color"))
        if src is not None and node.type == 'BSDF_PRINCIPLED':
            metallic = compat.socket(node, "Metallic")
            if metallic is not None and not metallic.is_linked and metallic.default_value > 0:
                return None, reader.shader(node, what)[0]  # a linked colour × (1 − metallic): use the constant
        if src is not None:
            return src_out, None
    return None, reader.shader(node, what)[0]


def lightmap_material(source, ob, image, uv_name: str, multiply_albedo: bool, reader: MaterialReader):
    """A copy of ``source`` (or a new grey material) whose surface shows ``image`` through UV map ``uv_name``."""
    if source is not None:
        mat = source.copy()
        mat.name = f"{source.name} [PhotonBake {ob.name}]"
        mat[SOURCE_KEY] = source.name
        albedo_c, emission_c = reader.read(source)
    else:
        mat = bpy.data.materials.new(f"Default [PhotonBake {ob.name}]")
        mat[SOURCE_KEY] = ""
        albedo_c, emission_c = np.array(DEFAULT_ALBEDO), np.zeros(3)
    nt = compat.ensure_nodes(mat)
    nodes, links = nt.nodes, nt.links
    albedo_link, albedo_const = _albedo_source(nt, reader, f"Material '{mat.name}'")
    if albedo_link is None and albedo_const is None:
        albedo_const = albedo_c
    for n in [n for n in nodes if n.type == 'OUTPUT_MATERIAL']:
        nodes.remove(n)

    def new(kind, label, x, y):
        n = nodes.new(kind)
        n.name = n.label = f"{NODE_PREFIX} {label}"
        n.location = (x, y)
        return n

    uv = new("ShaderNodeUVMap", "UV", 600, 600)
    uv.uv_map = uv_name
    tex = new("ShaderNodeTexImage", "Lightmap", 800, 600)
    tex.image = image
    tex.interpolation = 'Linear'
    tex.extension = 'EXTEND'
    links.new(uv.outputs["UV"], tex.inputs["Vector"])
    color = tex.outputs["Color"]
    x = 1100
    if multiply_albedo:
        mix, _fac, a, b, res = compat.mix_rgb_node(nodes)
        mix.name = mix.label = f"{NODE_PREFIX} Albedo"
        mix.location = (x, 600)
        links.new(color, a)
        if albedo_link is not None:
            links.new(albedo_link, b)
        else:
            b.default_value = (*[float(v) for v in albedo_const[:3]], 1.0)
        color, x = res, x + 250
    if np.any(np.asarray(emission_c) > 0):
        add, _fac, a, b, res = compat.mix_rgb_node(nodes)
        add.blend_type = 'ADD'
        add.name = add.label = f"{NODE_PREFIX} Emission"
        add.location = (x, 600)
        links.new(color, a)
        b.default_value = (*[float(v) for v in emission_c[:3]], 1.0)
        color, x = res, x + 250
    em = new("ShaderNodeEmission", "Shader", x, 600)
    em.inputs["Strength"].default_value = 1.0
    links.new(color, em.inputs["Color"])
    out = new("ShaderNodeOutputMaterial", "Output", x + 250, 600)
    out.target = 'ALL'
    links.new(em.outputs["Emission"], out.inputs["Surface"])
    out.is_active_output = True
    nodes.active = tex
    return mat


def wire_materials(ob, image, uv_name: str, multiply_albedo: bool, reader: MaterialReader):
    """Switch ``ob``'s material slots to object-linked lightmap copies, recording what they were."""
    pb = ob.photon_bake
    me = ob.data
    if len(ob.material_slots) == 0:
        pb.added_slots_from = len(me.materials)
        me.materials.append(None)
    for i, slot in enumerate(ob.material_slots):
        rec = pb.slots.add()
        rec.index = i
        rec.link = slot.link
        shown = slot.material
        if slot.link == 'OBJECT':
            rec.object_material = shown
        else:  # remember the object-level material hidden behind a data link too
            slot.link = 'OBJECT'
            rec.object_material = slot.material
            slot.link = rec.link
        rec.original = original_material(ob, i, shown)
        copy = lightmap_material(rec.original, ob, image, uv_name, multiply_albedo, reader)
        rec.lightmap_material = copy
        slot.link = 'OBJECT'
        slot.material = copy
