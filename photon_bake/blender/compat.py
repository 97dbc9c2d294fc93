"""Differences between the Blender versions photon_bake supports (4.2 and later).

Every helper detects the feature it needs (an attribute, a socket name, a node type) instead of comparing version
numbers, so that point releases and later versions behave by what they actually offer.
"""

from __future__ import annotations

import warnings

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


def has_cli_commands(bpy) -> bool:
    """Whether ``bpy.utils.register_cli_command`` exists (``blender --command``)."""
    return hasattr(bpy.utils, "register_cli_command")


def has_layout_progress(bpy) -> bool:
    """Whether ``UILayout.progress`` exists (progress bars drawn by Python panels)."""
    return hasattr(bpy.types.UILayout, "progress")


def blend_relative_path_options() -> dict:
    """``options={'PATH_SUPPORTS_BLEND_RELATIVE'}`` for path properties where Blender knows that flag (4.5+
    warns about a '//' value without it; 4.2 rejects the flag when the class registers). Probed once by
    registering a throwaway PropertyGroup."""
    global _BLEND_RELATIVE
    if _BLEND_RELATIVE is None:
        import bpy

        probe = type("PHOTONBAKE_PG_probe", (bpy.types.PropertyGroup,), {
            "__annotations__": {"p": bpy.props.StringProperty(options={'PATH_SUPPORTS_BLEND_RELATIVE'})}})
        try:
            bpy.utils.register_class(probe)
        except (TypeError, ValueError):
            _BLEND_RELATIVE = False
        else:
            bpy.utils.unregister_class(probe)
            _BLEND_RELATIVE = True
    return {"options": {'PATH_SUPPORTS_BLEND_RELATIVE'}} if _BLEND_RELATIVE else {}


_BLEND_RELATIVE = None


def uses_nodes(idblock) -> bool:
    """Whether a material/world/light renders from its node tree. ``use_nodes`` is deprecated in Blender 5.x
    (node trees are always used there) and is read with its DeprecationWarning silenced."""
    if getattr(idblock, "node_tree", None) is None:
        return False
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        return bool(getattr(idblock, "use_nodes", True))


def ensure_nodes(idblock):
    """Give a material/world a node tree that is used for rendering (``use_nodes = True`` where needed)."""
    if not uses_nodes(idblock):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            idblock.use_nodes = True
    return idblock.node_tree
