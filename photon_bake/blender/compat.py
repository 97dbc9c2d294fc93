"""Differences between the Blender versions photon_bake supports (4.2 and later).

Every helper detects the feature it needs (an attribute, a socket name, a node type) instead of comparing version
numbers, so that point releases and later versions behave by what they actually offer.
"""

from __future__ import annotations

import numpy as np


def light_exposure(light) -> float:
    """``Light.exposure`` (absent in 4.2): the power is multiplied by 2**exposure."""
    return float(getattr(light, "exposure", 0.0))


def light_normalize(light) -> bool:
    """``AreaLight.normalize`` (absent in 4.2, where area lights are always normalised by their area)."""
    return bool(getattr(light, "normalize", True))


def light_color(light) -> np.ndarray:
    """The light's colour, times its blackbody colour where ``use_temperature`` exists and is on."""
    color = np.array(light.color[:3], dtype=np.float64)
    if getattr(light, "use_temperature", False) and hasattr(light, "temperature_color"):
        color = color * np.array(light.temperature_color[:3], dtype=np.float64)
    return color


def socket(node, *names):
    """The first input socket of ``node`` found under any of ``names`` (socket names change between versions,
    e.g. Principled ``Emission`` → ``Emission Color``), or None."""
    for name in names:
        s = node.inputs.get(name)
        if s is not None:
            return s
    return None


def mesh_positions(mesh) -> np.ndarray:
    """(V, 3) float32 vertex positions in object space, via the ``position`` attribute where it exists."""
    n = len(mesh.vertices)
    co = np.empty(n * 3, np.float32)
    attr = mesh.attributes.get("position") if hasattr(mesh, "attributes") else None
    if attr is not None and attr.data_type == 'FLOAT_VECTOR' and attr.domain == 'POINT':
        attr.data.foreach_get("vector", co)
    else:
        mesh.vertices.foreach_get("co", co)
    return co.reshape(n, 3)


def loop_triangle_polygons(mesh) -> np.ndarray:
    """(T,) int32 polygon index per loop triangle (``Mesh.loop_triangle_polygons`` where it exists)."""
    tris = mesh.loop_triangles
    out = np.empty(len(tris), np.int32)
    ltp = getattr(mesh, "loop_triangle_polygons", None)
    if ltp is not None:
        ltp.foreach_get("value", out)
    else:
        tris.foreach_get("polygon_index", out)
    return out


def mix_rgb_node(nodes):
    """A colour Multiply node and its (factor, a, b, result) sockets: ``ShaderNodeMix`` where it exists,
    else the legacy ``ShaderNodeMixRGB``."""
    try:
        node = nodes.new("ShaderNodeMix")
        node.data_type = 'RGBA'
        node.blend_type = 'MULTIPLY'
        a, b = [s for s in node.inputs if s.type == 'RGBA'][:2]
        out = [s for s in node.outputs if s.type == 'RGBA'][0]
        fac = node.inputs[0]
    except (RuntimeError, TypeError):
        node = nodes.new("ShaderNodeMixRGB")
        node.blend_type = 'MULTIPLY'
        fac, a, b = node.inputs["Fac"], node.inputs["Color1"], node.inputs["Color2"]
        out = node.outputs["Color"]
    fac.default_value = 1.0
    return node, fac, a, b, out


def scene_linear_colorspace() -> str:
    """The colour space that scene-linear values (material and light colours, renders, lightmaps) are in: the
    blend file's working space where Blender has one (5.x ``bpy.data.colorspace.working_space``: Linear Rec.709,
    Linear Rec.2020 or ACEScg), else Linear Rec.709. A lightmap tagged with it is read back unconverted."""
    import bpy

    return getattr(getattr(bpy.data, "colorspace", None), "working_space", None) or 'Linear Rec.709'


def has_cli_commands(bpy) -> bool:
    """Whether ``bpy.utils.register_cli_command`` exists (``blender --command``)."""
    return hasattr(bpy.utils, "register_cli_command")


def has_layout_progress(bpy) -> bool:
    """Whether ``UILayout.progress`` exists (progress bars drawn by Python panels). An RNA function, so it is
    looked up in ``bl_rna.functions``: ``hasattr(bpy.types.UILayout, "progress")`` is False even where it exists."""
    return "progress" in bpy.types.UILayout.bl_rna.functions


def blend_relative_path_options() -> dict:
    """``options={'PATH_SUPPORTS_BLEND_RELATIVE'}`` for path properties where Blender knows that flag (4.5+ warns
    about a '//' value without it; 4.2 rejects the unknown flag when the class registers). The flag came with the
    RNA field ``Property.is_path_supports_blend_relative``, which is what is looked for."""
    import bpy

    if "is_path_supports_blend_relative" in bpy.types.Property.bl_rna.properties:
        return {"options": {'PATH_SUPPORTS_BLEND_RELATIVE'}}
    return {}


def _use_nodes_is_vestigial(idblock) -> bool:
    """Whether ``use_nodes`` of a material/world/light no longer switches anything: deprecated in Blender 5.0
    (node trees are always used, reading it gives True, setting it does nothing, and touching it warns) or gone."""
    prop = idblock.bl_rna.properties.get("use_nodes")
    return prop is None or bool(getattr(prop, "is_deprecated", False))


def uses_nodes(idblock) -> bool:
    """Whether a material/world/light renders from its node tree (``use_nodes`` where that still means
    something; never touches the deprecated property)."""
    if getattr(idblock, "node_tree", None) is None:
        return False
    return _use_nodes_is_vestigial(idblock) or bool(idblock.use_nodes)


def ensure_nodes(idblock):
    """The node tree of a material/world, switched on for rendering where ``use_nodes`` still exists (4.x
    creates the default nodes then); in 5.x every material and world has its node tree from the start."""
    if not _use_nodes_is_vestigial(idblock) and not idblock.use_nodes:
        idblock.use_nodes = True
    if idblock.node_tree is None:
        raise RuntimeError(f"'{idblock.name}' has no shader node tree")
    return idblock.node_tree
