"""Materials → diffuse albedo and emitted radiance per triangle, read from the shader nodes; what cannot be read
exactly (textures, unsupported shaders) is approximated with a warning that names the material.
"""

from __future__ import annotations

import bpy
import numpy as np

from .. import compat
from ..records import SOURCE_KEY

DEFAULT_ALBEDO = (0.8, 0.8, 0.8)
"""Blender's grey for a face without a material, and the stand-in for shaders that cannot be read."""


def _srgb_to_linear(c: np.ndarray) -> np.ndarray:
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def image_average(image) -> np.ndarray | None:
    """Mean linear RGB of an image's pixels (None when it has none)."""
    try:
        n = image.size[0] * image.size[1] * image.channels
    except (AttributeError, ReferenceError):
        return None
    if n == 0:
        return None
    px = np.empty(n, np.float32)
    image.pixels.foreach_get(px)
    px = px.reshape(-1, image.channels)
    rgb = px[:, :3] if image.channels >= 3 else np.repeat(px[:, :1], 3, axis=1)
    if not image.is_float and image.colorspace_settings.name == 'sRGB':
        return _srgb_to_linear(rgb.astype(np.float64)).mean(axis=0)
    return rgb.astype(np.float64).mean(axis=0)


def follow(socket):
    """The node and output socket linked into ``socket`` (through reroutes), or (None, None)."""
    seen = 0
    while socket is not None and socket.is_linked and seen < 64:
        link = socket.links[0]
        if not link.is_valid or link.is_muted:
            return None, None
        node = link.from_node
        if node.type == 'REROUTE':
            socket = node.inputs[0]
            seen += 1
            continue
        return node, link.from_socket
    return None, None


def output_surface(node_tree):
    """The shader node linked into the active output's Surface (Cycles' output first), or None."""
    out = node_tree.get_output_node('CYCLES') or node_tree.get_output_node('ALL')
    return None if out is None else follow(out.inputs["Surface"])[0]


class MaterialReader:
    """Reads diffuse albedo and emitted radiance of materials, caching per material, collecting warnings."""

    def __init__(self, warnings: list):
        self.warnings = warnings
        self.cache: dict = {}
        self.two_sided: dict = {}  # material key -> whether its emission leaves both faces (Cycles' default)
        self.one_sided = False

    def warn(self, msg: str):
        if msg not in self.warnings:
            self.warnings.append(msg)

    def color(self, sock, what: str) -> np.ndarray:
        """Constant RGB of a colour socket; an image texture gives its average colour (with a warning)."""
        node, out = follow(sock)
        if node is None:
            v = sock.default_value
            return np.array(v[:3] if hasattr(v, "__len__") else (v, v, v), dtype=np.float64)
        if node.type == 'RGB':
            return np.array(out.default_value[:3], dtype=np.float64)
        if node.type == 'TEX_IMAGE' and node.image is not None:
            avg = image_average(node.image)
            if avg is not None:
                self.warn(f"{what}: image texture '{node.image.name}' is baked with its average colour")
                return avg
        self.warn(f"{what}: '{node.name}' ({node.type}) into a colour is not supported; using 0.8 grey")
        return np.array(DEFAULT_ALBEDO, dtype=np.float64)

    def scalar(self, sock, what: str, default: float) -> float:
        if sock is None:
            return default
        node, out = follow(sock)
        if node is None:
            return float(sock.default_value)
        if node.type == 'VALUE':
            return float(out.default_value)
        self.warn(f"{what}: a linked '{sock.name}' is not supported; using {default}")
        return default

    def shader(self, node, what: str, depth: int = 0):
        """(albedo, emission) of the shader ``node`` produces."""
        zero = np.zeros(3)
        if node is None:
            return zero, zero
        t = node.type
        if t == 'BSDF_PRINCIPLED':
            base = self.color(compat.socket(node, "Base Color"), what)
            metallic = self.scalar(compat.socket(node, "Metallic"), what, 0.0)
            transmission = self.scalar(compat.socket(node, "Transmission Weight", "Transmission"), what, 0.0)
            albedo = base * (1.0 - metallic) * (1.0 - transmission)
            em_sock = compat.socket(node, "Emission Color", "Emission")
            strength = self.scalar(compat.socket(node, "Emission Strength"), what, 1.0)
            emission = self.color(em_sock, what) * strength if em_sock is not None and strength != 0 else zero
            return albedo, emission
        if t == 'BSDF_DIFFUSE':
            return self.color(node.inputs["Color"], what), zero
        if t == 'EMISSION':
            strength = self.scalar(node.inputs["Strength"], what, 1.0)
            return zero, self.color(node.inputs["Color"], what) * strength
        if t in ('ADD_SHADER', 'MIX_SHADER') and depth < 16:
            shaders = [s for s in node.inputs if s.type == 'SHADER']
            parts = [self.shader(follow(s)[0], what, depth + 1) for s in shaders[:2]]
            while len(parts) < 2:
                parts.append((zero, zero))
            if t == 'ADD_SHADER':
                return parts[0][0] + parts[1][0], parts[0][1] + parts[1][1]
            fac_node, fac_out = follow(node.inputs[0])
            if fac_node is not None and fac_node.type == 'NEW_GEOMETRY' and fac_out.name == "Backfacing":
                self.one_sided = True  # the usual one-sided idiom: the front face shows the first shader
                return parts[0]
            f = min(max(self.scalar(node.inputs[0], what, 0.5), 0.0), 1.0)
            return ((1 - f) * parts[0][0] + f * parts[1][0], (1 - f) * parts[0][1] + f * parts[1][1])
        if t in ('BSDF_TRANSPARENT', 'HOLDOUT'):
            self.warn(f"{what}: '{node.name}' ({t}) is treated as black")
            return zero, zero
        self.warn(f"{what}: shader '{node.name}' ({t}) is not supported; using 0.8 grey")
        return np.array(DEFAULT_ALBEDO), zero

    def read(self, mat):
        """(albedo, emission) of a material (None = Blender's default grey surface)."""
        if mat is None:
            return np.array(DEFAULT_ALBEDO), np.zeros(3)
        key = mat.name_full
        if key in self.cache:
            return self.cache[key]
        what = f"Material '{mat.name}'"
        self.one_sided = False
        if compat.uses_nodes(mat):
            nt = mat.node_tree
            if nt.get_output_node('CYCLES') is None and nt.get_output_node('ALL') is None:
                self.warn(f"{what}: no Material Output node; treated as black")
                res = (np.zeros(3), np.zeros(3))
            else:
                res = self.shader(output_surface(nt), what)
        else:
            res = (np.array(mat.diffuse_color[:3], dtype=np.float64), np.zeros(3))
        res = (np.clip(res[0], 0.0, 1.0), np.maximum(res[1], 0.0))
        self.two_sided[key] = bool(np.any(res[1] > 0)) and not self.one_sided
        self.cache[key] = res
        return res

    def emits_both_sides(self, mat) -> bool:
        """Whether ``mat`` (already ``read``) emits from the back face too, as Cycles' Emission does unless the
        material uses the Geometry ▸ Backfacing one-sided idiom."""
        return mat is not None and self.two_sided.get(mat.name_full, False)


def triangle_materials(reader: MaterialReader, materials, tri_material: np.ndarray):
    """Per-triangle (albedo (T, 3), emission (T, 3) W/(m²·sr), two-sided emission (T,) bool) of a mesh whose
    slots hold ``materials`` and whose triangles use slot ``tri_material``."""
    n = len(tri_material)
    if not materials:
        return (np.broadcast_to(np.array(DEFAULT_ALBEDO, np.float32), (n, 3)), np.zeros((n, 3), np.float32),
                np.zeros(n, bool))
    values = [reader.read(m) for m in materials]
    slot = np.clip(tri_material, 0, len(materials) - 1)
    albedo = np.array([v[0] for v in values], dtype=np.float32)[slot]
    emission = np.array([v[1] for v in values], dtype=np.float32)[slot]
    two_sided = np.array([reader.emits_both_sides(m) for m in materials], dtype=bool)[slot]
    return albedo, emission, two_sided


def original_material(ob, slot_index: int, mat):
    """The user's material behind a slot, seeing through the per-object copies a previous bake added."""
    if mat is None:
        return None
    settings = getattr(ob, "photon_bake", None)
    if settings is not None:
        for rec in settings.slots:
            if rec.index == slot_index and rec.lightmap_material is not None and rec.lightmap_material == mat:
                return rec.original
    src = mat.get(SOURCE_KEY)
    if src is not None:
        return bpy.data.materials.get(src)  # a copy we added whose record is gone (duplicated object)
    return mat
