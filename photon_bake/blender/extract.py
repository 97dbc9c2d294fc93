"""Blender scene → the engine's ``Scene``: world-space triangles, per-triangle albedo and emission, lights, world.

Everything is read from the evaluated depsgraph with ``foreach_get``. Blender-side problems (nothing to bake, no
light, NaN or zero-area faces, modifiers that change topology, a missing UV map, an unusable output folder, maps
too big for memory) raise ``PrepareError`` naming the object, before anything in the scene is touched.
Unsupported features (textured albedo, non-constant world, square spots, ...) become warnings naming the thing.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field

import bpy
import numpy as np

from . import compat

DEFAULT_ALBEDO = (0.8, 0.8, 0.8)
#: Custom property on the per-object material copies the bake adds: the name of the material it was copied from.
SOURCE_KEY = "photon_bake_source"
#: Bytes of memory a lightmap texel costs (engine accumulators + result + Blender image + EXR writer), estimate.
BYTES_PER_TEXEL = 96
BYTES_PER_TEXEL_PER_WORKER = 32


class PrepareError(ValueError):
    """A problem with the Blender scene that stops the bake before it starts (message names the object)."""


@dataclass
class Target:
    """One object that gets a lightmap, and how its engine triangles map back to its mesh loops."""

    object_name: str
    mesh_name: str
    index: int  # position in engine_scene.objects
    tri_loops: np.ndarray  # (T, 3) int32 loop index of each triangle corner (valid in the original mesh)
    tri_poly: np.ndarray  # (T,) int32 polygon of each triangle
    topology: tuple  # (verts, edges, polys, loops) of the original mesh, checked again after the bake
    resolution: int  # 0 = derived by the engine
    uv_layer: str
    existing_uv: bool
    area_m2: float


@dataclass
class Prepared:
    engine_scene: object
    targets: list
    settings: dict  # keyword arguments for engine.bake.BakeSettings
    warnings: list = field(default_factory=list)
    output_dir: str | None = None  # absolute folder for the EXR files, None = pack into the .blend
    uv_layer: str = "PhotonBake"


# --------------------------------------------------------------------------------------------------- materials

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
    mean = rgb.astype(np.float64).mean(axis=0)
    if not image.is_float and image.colorspace_settings.name == 'sRGB':
        mean = _srgb_to_linear(rgb.astype(np.float64)).mean(axis=0)
    return mean


def _follow(socket):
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

    def colour(self, sock, what: str) -> np.ndarray:
        """Constant RGB of a colour socket; an image texture gives its average colour (with a warning)."""
        node, out = _follow(sock)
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
        node, out = _follow(sock)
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
            base = self.colour(compat.socket(node, "Base Color"), what)
            metallic = self.scalar(compat.socket(node, "Metallic"), what, 0.0)
            transmission = self.scalar(compat.socket(node, "Transmission Weight", "Transmission"), what, 0.0)
            albedo = base * (1.0 - metallic) * (1.0 - transmission)
            em_sock = compat.socket(node, "Emission Color", "Emission")
            strength = self.scalar(compat.socket(node, "Emission Strength"), what, 1.0)
            emission = self.colour(em_sock, what) * strength if em_sock is not None and strength != 0 else zero
            return albedo, emission
        if t == 'BSDF_DIFFUSE':
            return self.colour(node.inputs["Color"], what), zero
        if t == 'EMISSION':
            strength = self.scalar(node.inputs["Strength"], what, 1.0)
            return zero, self.colour(node.inputs["Color"], what) * strength
        if t in ('ADD_SHADER', 'MIX_SHADER') and depth < 16:
            shaders = [s for s in node.inputs if s.type == 'SHADER']
            parts = [self.shader(_follow(s)[0], what, depth + 1) for s in shaders[:2]]
            while len(parts) < 2:
                parts.append((zero, zero))
            if t == 'ADD_SHADER':
                return parts[0][0] + parts[1][0], parts[0][1] + parts[1][1]
            fac_node, fac_out = _follow(node.inputs[0])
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
        key = self.key(mat)
        if key in self.cache:
            return self.cache[key]
        what = f"Material '{mat.name}'"
        self.one_sided = False
        if compat.uses_nodes(mat):
            nt = mat.node_tree
            out = nt.get_output_node('CYCLES') or nt.get_output_node('ALL')
            if out is None:
                self.warn(f"{what}: no Material Output node; treated as black")
                res = (np.zeros(3), np.zeros(3))
            else:
                res = self.shader(_follow(out.inputs["Surface"])[0], what)
        else:
            res = (np.array(mat.diffuse_color[:3], dtype=np.float64), np.zeros(3))
        res = (np.clip(res[0], 0.0, 1.0), np.maximum(res[1], 0.0))
        self.two_sided[key] = bool(np.any(res[1] > 0)) and not self.one_sided
        self.cache[key] = res
        return res

    @staticmethod
    def key(mat):
        return None if mat is None else mat.name_full

    def emits_both_sides(self, mat) -> bool:
        """Whether ``mat`` (already ``read``) emits from the back face too, as Cycles' Emission does unless the
        material uses the Geometry ▸ Backfacing one-sided idiom."""
        return self.two_sided.get(self.key(mat), False)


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


# --------------------------------------------------------------------------------------------------- lights

def _world_axes(matrix):
    m = np.array(matrix, dtype=np.float64)
    return m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3]


def _light_nodes_matter(light) -> bool:
    """Whether a light's node tree does more than the default Emission node at strength 1 (which Cycles'
    light result equals the plain light's)."""
    out = light.node_tree.get_output_node('CYCLES') or light.node_tree.get_output_node('ALL')
    if out is None:
        return False
    node, _ = _follow(out.inputs["Surface"])
    if node is None:
        return True
    if node.type != 'EMISSION':
        return True
    col, strength = node.inputs["Color"], node.inputs["Strength"]
    return (col.is_linked or strength.is_linked or abs(strength.default_value - 1.0) > 1e-6
            or any(abs(c - 1.0) > 1e-6 for c in col.default_value[:3]))


def convert_light(ob_eval, warnings: list):
    """One Blender light object → an engine light (or None when it emits nothing)."""
    from ..engine.scene import AreaLight, PointLight, SpotLight, SunLight

    light = ob_eval.data
    name = f"Light '{ob_eval.name}'"
    power = float(light.energy) * 2.0 ** compat.light_exposure(light)
    color = compat.light_color(light)
    if power <= 0.0 or not np.any(color > 0):
        return None
    if compat.uses_nodes(light) and _light_nodes_matter(light):
        warnings.append(f"{name}: its shader nodes are ignored (only colour and power are used)")
    x, y, z, pos = _world_axes(ob_eval.matrix_world)
    down = -z / (np.linalg.norm(z) or 1.0)
    if light.type == 'POINT':
        return PointLight(position=pos, power_w=power, color=color, radius_m=float(light.shadow_soft_size))
    if light.type == 'SPOT':
        if light.use_square:
            warnings.append(f"{name}: square spots are not supported; baked as a round cone")
        return SpotLight(position=pos, direction=down, power_w=power, cone_angle_rad=float(light.spot_size),
                         blend=float(light.spot_blend), color=color, radius_m=float(light.shadow_soft_size))
    if light.type == 'AREA':
        sx, sy = np.linalg.norm(x), np.linalg.norm(y)
        shape = light.shape
        w = float(light.size) * sx
        h = float(light.size if shape in ('SQUARE', 'DISK') else light.size_y) * sy
        if shape == 'SQUARE' and not math.isclose(w, h, rel_tol=1e-6):
            shape = 'RECTANGLE'
        if shape == 'DISK' and not math.isclose(w, h, rel_tol=1e-6):
            shape = 'ELLIPSE'
        if w <= 0 or h <= 0:
            return None
        spread = float(getattr(light, "spread", math.pi))
        if spread < math.pi - 1e-4:
            warnings.append(f"{name}: spread {math.degrees(spread):.0f}° is not supported; baked as 180°")
        if not compat.light_normalize(light):
            area = w * h * (math.pi / 4.0 if shape in ('DISK', 'ELLIPSE') else 1.0)
            power *= area  # Cycles: L = P/π instead of P/(π·A)
        return AreaLight(position=pos, axis_x=x, axis_y=y, power_w=power, shape=shape, size_x_m=w, size_y_m=h,
                         color=color)
    if light.type == 'SUN':
        return SunLight(direction=down, irradiance_w_m2=power, color=color, angle_rad=float(light.angle))
    warnings.append(f"{name}: light type {light.type} is not supported")
    return None


def world_radiance(world, reader: MaterialReader) -> np.ndarray:
    """Constant world background radiance (W/(m²·sr)) from a Background node or ``world.color``."""
    if world is None:
        return np.zeros(3)
    what = f"World '{world.name}'"
    if compat.uses_nodes(world):
        nt = world.node_tree
        out = nt.get_output_node('CYCLES') or nt.get_output_node('ALL')
        if out is None:
            return np.zeros(3)
        node, _ = _follow(out.inputs["Surface"])
        if node is None:
            return np.zeros(3)
        if node.type != 'BACKGROUND':
            reader.warn(f"{what}: '{node.name}' ({node.type}) is not a Background node; the world is ignored")
            return np.zeros(3)
        col_node, _ = _follow(node.inputs["Color"])
        if col_node is not None and col_node.type in ('TEX_ENVIRONMENT', 'TEX_SKY', 'TEX_IMAGE'):
            avg = image_average(col_node.image) if getattr(col_node, "image", None) is not None else None
            if avg is None:
                reader.warn(f"{what}: '{col_node.name}' ({col_node.type}) is not a constant colour; ignored")
                return np.zeros(3)
            reader.warn(f"{what}: environment '{col_node.image.name}' is baked as its average colour")
            color = avg
        else:
            color = reader.colour(node.inputs["Color"], what)
        return np.maximum(color * reader.scalar(node.inputs["Strength"], what, 1.0), 0.0)
    return np.array(world.color[:3], dtype=np.float64)


# --------------------------------------------------------------------------------------------------- objects

def renders(ob) -> bool:
    """Whether an object shows up in renders (its own and its collections' render visibility)."""
    if ob.hide_render:
        return False
    cols = ob.users_collection
    return not cols or any(not getattr(c, "hide_render", False) for c in cols)


def target_objects(context, settings, depsgraph=None, warnings=None):
    """(baked, occluders, lights) lists of original objects, in view-layer order. Objects the depsgraph did not
    evaluate (disabled in viewports) are left out with a warning: their transform and modifiers are unknown."""
    baked, occluders, lights = [], [], []
    for ob in context.view_layer.objects:
        if not renders(ob):
            continue
        if ob.type in ('MESH', 'LIGHT') and depsgraph is not None and not ob.evaluated_get(depsgraph).is_evaluated:
            if warnings is not None:
                warnings.append(f"Object '{ob.name}' is disabled in viewports (monitor icon) and is ignored by "
                                "the bake; enable it to include it")
            continue
        if ob.instance_type == 'COLLECTION' and ob.instance_collection is not None and warnings is not None:
            warnings.append(f"Object '{ob.name}' instances collection '{ob.instance_collection.name}'; "
                            "collection instances are ignored by the bake (Make Instances Real to include them)")
        if ob.type == 'MESH':
            wanted = ob.photon_bake.include and (settings.selection == 'ALL' or ob.select_get())
            (baked if wanted else occluders).append(ob)
        elif ob.type == 'LIGHT':
            lights.append(ob)
    return baked, occluders, lights


def topology_of(me) -> tuple:
    return (len(me.vertices), len(me.edges), len(me.polygons), len(me.loops))


def loop_vertex_index(me) -> np.ndarray:
    v = np.empty(len(me.loops), np.int32)
    me.loops.foreach_get("vertex_index", v)
    return v


def resolve_output_dir(raw: str):
    """(absolute folder or None for packing, info message or None). Raises PrepareError when unusable."""
    saved = bool(bpy.data.filepath)
    if raw.startswith("//"):
        if not saved:
            return None, "The .blend file is unsaved: the lightmaps are packed into it"
        folder = bpy.path.abspath(raw)
    elif os.path.isabs(raw):
        folder = raw
    elif not raw.strip():
        raise PrepareError("The output folder is empty: set Photon Bake ▸ Output Folder (e.g. //lightmaps/)")
    else:
        if not saved:
            raise PrepareError(f"The output folder '{raw}' is relative but the .blend file is unsaved: "
                               "save the file first, or use an absolute folder, or '//lightmaps/' to pack")
        folder = os.path.join(os.path.dirname(bpy.data.filepath), raw)
    folder = os.path.normpath(folder)
    probe = folder
    while not os.path.exists(probe):
        parent = os.path.dirname(probe)
        if parent == probe:
            break
        probe = parent
    if not os.path.isdir(probe) or not os.access(probe, os.W_OK | os.X_OK):
        raise PrepareError(f"The output folder '{folder}' cannot be written ('{probe}' is not a writable "
                           "folder): choose another Output Folder")
    return folder, None


def available_memory() -> int | None:
    """Bytes of memory the bake may still use (the engine's measure), or None where unknown."""
    from ..engine.bake import available_memory_bytes

    return available_memory_bytes()


def _estimate_side(target: Target, settings) -> int:
    if target.resolution > 0:
        return target.resolution
    side = math.ceil(math.sqrt(max(target.area_m2, 0.0)) * settings.texels_per_unit * 1.25) + 4
    return max(4, min(int(settings.max_resolution), side))


def check_memory(targets, settings, workers: int, limit: int | None = None):
    """Raise PrepareError when the lightmaps clearly won't fit in free memory."""
    limit = available_memory() if limit is None else limit
    if not limit or not targets:
        return
    sides = [_estimate_side(t, settings) for t in targets]
    per_texel = BYTES_PER_TEXEL + BYTES_PER_TEXEL_PER_WORKER * max(1, workers)
    need = sum(s * s for s in sides) * per_texel
    if need > limit:
        i = int(np.argmax(sides))
        t = targets[i]
        raise PrepareError(
            f"The lightmaps need about {need / 2**30:.1f} GiB but only {limit / 2**30:.1f} GiB of memory is "
            f"free; the largest is object '{t.object_name}' at {sides[i]}×{sides[i]} texels. Lower its "
            "resolution (Object ▸ Photon Bake), Texels per Metre or Max Resolution")


def _cpu_count() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1


def share_unwraps(objects, targets):
    """Objects sharing one mesh share its lightmap UV map, so they must share one unwrap: the first object of
    each such group unwraps (in the bake's workers) and the others reuse its layout (``unwrap_like``), each with
    its own map. Instances may be rotated or scaled; xatlas would chart each differently."""
    groups: dict = {}
    for t in targets:
        groups.setdefault(t.mesh_name, []).append(t)
    for ts in groups.values():
        for t in ts[1:]:
            if not np.array_equal(t.tri_loops, ts[0].tri_loops):
                raise PrepareError(f"Objects '{ts[0].object_name}' and '{t.object_name}' share mesh "
                                   f"'{t.mesh_name}' but their modifiers triangulate it differently; make them "
                                   "single user (Object ▸ Relations ▸ Make Single User)")
            objects[t.index].unwrap_like = ts[0].index


def prepare(context) -> Prepared:
    """Read the scene into the engine's description. Changes nothing; raises PrepareError."""
    from ..engine.scene import MeshObject, Scene

    scene = context.scene
    s = scene.photon_bake
    warnings: list = []
    reader = MaterialReader(warnings)
    uv_name = s.uv_layer.strip()
    if not uv_name:
        raise PrepareError("The lightmap UV map name is empty: set Photon Bake ▸ UV Map")
    output_dir, info = resolve_output_dir(s.output_dir)
    if info:
        warnings.append(info)

    depsgraph = context.evaluated_depsgraph_get()  # also brings view_layer.objects up to date
    baked, occluders, light_obs = target_objects(context, s, depsgraph, warnings)
    if not baked:
        what = "selected " if s.selection == 'SELECTED' else ""
        raise PrepareError(f"No {what}mesh objects to bake: add a mesh (visible in renders, with Object ▸ "
                           "Photon Bake ▸ Bake Lightmap on)")
    for ob in context.view_layer.objects:
        if ob.type in ('CURVE', 'SURFACE', 'FONT', 'META', 'CURVES', 'POINTCLOUD', 'VOLUME') and renders(ob):
            warnings.append(f"Object '{ob.name}' ({ob.type}) is not a mesh and is ignored by the bake")

    objects, targets = [], []
    for ob in baked + occluders:
        wants_map = ob in baked
        ob_eval = ob.evaluated_get(depsgraph)
        me = ob_eval.to_mesh()
        try:
            me.calc_loop_triangles()
            co = compat.mesh_positions(me).astype(np.float64)
            m = np.array(ob_eval.matrix_world, dtype=np.float64)
            pos = co @ m[:3, :3].T + m[:3, 3]
            n = len(me.loop_triangles)
            tri_verts = np.empty(n * 3, np.int32)
            me.loop_triangles.foreach_get("vertices", tri_verts)
            tri_verts = tri_verts.reshape(n, 3)
            tri_loops = np.empty(n * 3, np.int32)
            me.loop_triangles.foreach_get("loops", tri_loops)
            tri_loops = tri_loops.reshape(n, 3)
            tri_mat = np.empty(n, np.int32)
            me.loop_triangles.foreach_get("material_index", tri_mat)
            tri_poly = compat.loop_triangle_polygons(me)
            uv_data = None
            if wants_map and s.unwrap == 'EXISTING':
                layer = me.uv_layers.get(uv_name)
                if layer is None:
                    raise PrepareError(f"Object '{ob.name}' has no UV map '{uv_name}' to bake into (Unwrap: "
                                       f"Existing UV map): add it, or switch Unwrap to xatlas")
                uv_data = np.empty(len(me.loops) * 2, np.float32)
                layer.uv.foreach_get("vector", uv_data)
                uv_data = uv_data.reshape(-1, 2)
            if wants_map:
                eval_topo = topology_of(me)
                orig_topo = topology_of(ob.data)
                same = eval_topo == orig_topo and np.array_equal(loop_vertex_index(me), loop_vertex_index(ob.data))
                if not same:
                    mods = ", ".join(md.name for md in ob.modifiers if md.show_render) or "modifiers"
                    raise PrepareError(
                        f"Object '{ob.name}': its modifiers ({mods}) change the mesh topology, so lightmap UVs "
                        "cannot be written to the mesh. Apply the modifiers, disable them for render, or untick "
                        "Object ▸ Photon Bake ▸ Bake Lightmap (it then only casts shadows)")
            slots = ob_eval.material_slots
            mats = [original_material(ob, i, sl.material) for i, sl in enumerate(slots)]
        finally:
            ob_eval.to_mesh_clear()

        if n == 0:
            if wants_map:
                raise PrepareError(f"Object '{ob.name}' has no faces to bake")
            continue
        if not np.all(np.isfinite(pos)):
            bad = int((~np.isfinite(pos).all(axis=1)).sum())
            raise PrepareError(f"Object '{ob.name}' has {bad} vertices with NaN or infinite coordinates: fix "
                               "them (e.g. Mesh ▸ Clean Up) or delete the object")
        c = pos[tri_verts]
        areas = 0.5 * np.linalg.norm(np.cross(c[:, 1] - c[:, 0], c[:, 2] - c[:, 0]), axis=1)
        scale = max(float(np.abs(pos).max()), 1.0)
        degenerate = ~(areas > (1e-7 * scale) ** 2)
        if degenerate.any():
            if wants_map:
                raise PrepareError(
                    f"Object '{ob.name}' has {int(degenerate.sum())} zero-area faces: remove them (Mesh ▸ Clean "
                    "Up ▸ Degenerate Dissolve, or Merge by Distance) or untick Object ▸ Photon Bake ▸ Bake "
                    "Lightmap")
            keep = ~degenerate
            tri_verts, tri_mat = tri_verts[keep], tri_mat[keep]
            if not len(tri_verts):
                continue

        if mats:
            values = [reader.read(mm) for mm in mats]
            alb_table = np.array([v[0] for v in values], dtype=np.float32)
            em_table = np.array([v[1] for v in values], dtype=np.float32)
            idx = np.clip(tri_mat, 0, len(mats) - 1)
            albedo, emission = alb_table[idx], em_table[idx]
            two_sided = np.array([reader.emits_both_sides(mm) for mm in mats], dtype=bool)[idx]
        else:
            albedo = np.broadcast_to(np.array(DEFAULT_ALBEDO, np.float32), (len(tri_verts), 3))
            emission = np.zeros((len(tri_verts), 3), np.float32)
            two_sided = False

        lightmap_uv = None
        if uv_data is not None:
            lightmap_uv = uv_data[tri_loops]
            if not np.all(np.isfinite(lightmap_uv)):
                raise PrepareError(f"Object '{ob.name}': UV map '{uv_name}' has NaN coordinates")
            if lightmap_uv.min() < -1e-4 or lightmap_uv.max() > 1 + 1e-4:
                raise PrepareError(f"Object '{ob.name}': UV map '{uv_name}' leaves the 0–1 square; a lightmap "
                                   "UV map must fit inside it (UV ▸ Pack Islands)")
            lightmap_uv = np.clip(lightmap_uv, 0.0, 1.0)

        res = int(ob.photon_bake.resolution) if wants_map else 0
        mo = MeshObject(name=ob.name, positions=pos.astype(np.float32), triangles=tri_verts, albedo=albedo,
                        emission=emission, bake=wants_map, resolution=res, lightmap_uv=lightmap_uv,
                        emission_two_sided=two_sided)
        if wants_map:
            targets.append(Target(object_name=ob.name, mesh_name=ob.data.name, index=len(objects),
                                  tri_loops=tri_loops, tri_poly=tri_poly, topology=topology_of(ob.data),
                                  resolution=res, uv_layer=uv_name, existing_uv=uv_data is not None,
                                  area_m2=float(areas.sum())))
        objects.append(mo)

    if s.unwrap == 'XATLAS':
        share_unwraps(objects, targets)

    lights = []
    for ob in light_obs:
        converted = convert_light(ob.evaluated_get(depsgraph), warnings)
        if converted is not None:
            lights.append(converted)
    world = world_radiance(scene.world, reader)
    emissive = any(float(o.emission.max(initial=0.0)) > 0 for o in objects)
    if not lights and not emissive and not np.any(world > 0):
        raise PrepareError("The scene has no light: add a light, an emissive material (Emission Strength > 0) "
                           "or a world colour, and make sure they are visible in renders")

    workers = int(s.workers) or _cpu_count()
    check_memory(targets, s, workers)
    settings = dict(photons=int(s.photons), seed=int(s.seed), workers=int(s.workers),
                    texels_per_metre=float(s.texels_per_unit), max_resolution=int(s.max_resolution),
                    method=s.method, max_bounces=int(s.max_bounces), survival=s.survival,
                    padding_texels=int(s.padding))
    engine_scene = Scene(objects=objects, lights=lights, world_radiance=world)
    return Prepared(engine_scene=engine_scene, targets=targets, settings=settings, warnings=warnings,
                    output_dir=output_dir, uv_layer=uv_name)
