"""Bake result → the Blender scene: lightmap UV layer, float images (exact OpenEXR or packed), per-object material
copies that show albedo × lightmap, and ``clear`` which undoes all of it.

Non-destructive by construction: the user's materials are never edited. Each baked object's material slots are
switched to object-linked copies (``<material> [PhotonBake <object>]``) wired to the object's own lightmap, so
objects sharing a mesh or a material still each show their own map. What was changed is recorded on
``Object.photon_bake`` (slot links, object-level materials, added UV map, added slots) and ``clear`` restores it.
"""

from __future__ import annotations

import os

import bpy
import numpy as np

from . import compat
from .extract import SOURCE_KEY, MaterialReader, PrepareError
from .properties import STAGES

NODE_PREFIX = "PhotonBake"
UV_TOLERANCE = 1e-6


class ApplyError(PrepareError):
    """The bake finished but its result cannot be written to the scene (nothing was changed)."""


# --------------------------------------------------------------------------------------------------- UVs

def loop_uvs(target, lightmap, n_loops: int):
    """Per-loop UVs from the engine's per-corner UVs, and the polygons whose corners disagree (xatlas may cut an
    n-gon along a diagonal, which one UV per loop cannot express)."""
    uv = np.asarray(lightmap.uv, dtype=np.float32).reshape(-1, 3, 2)
    tl = target.tri_loops
    if len(uv) != len(tl):
        raise ApplyError(f"Object '{target.object_name}': the engine returned UVs for {len(uv)} triangles, "
                         f"the mesh has {len(tl)}")
    out = np.zeros((n_loops, 2), np.float32)
    out[tl.ravel()] = uv.reshape(-1, 2)
    diff = np.abs(out[tl] - uv).max(axis=2)  # (T, 3)
    bad_tris = np.nonzero(diff.max(axis=1) > UV_TOLERANCE)[0]
    return out, np.unique(target.tri_poly[bad_tris])


def _uv_state(me):
    active = me.uv_layers.active.name if me.uv_layers.active is not None else None
    render = next((l.name for l in me.uv_layers if l.active_render), None)
    return active, render


def _restore_uv_state(me, state):
    active, render = state
    if active is not None and active in me.uv_layers:
        me.uv_layers.active = me.uv_layers[active]
    if render is not None and render in me.uv_layers:
        me.uv_layers[render].active_render = True


def write_uv_layer(me, name: str, loop_uv: np.ndarray) -> bool:
    """Write ``loop_uv`` into ``me``'s UV map ``name`` (created if missing), keeping the active and render UV
    maps. Returns whether the layer was created."""
    state = _uv_state(me)
    layer = me.uv_layers.get(name)
    created = layer is None
    if created:
        if len(me.uv_layers) >= 8:
            raise ApplyError(f"Mesh '{me.name}' already has 8 UV maps (Blender's limit): remove one to add "
                             f"'{name}'")
        layer = me.uv_layers.new(name=name, do_init=False)
    layer.uv.foreach_set("vector", np.ascontiguousarray(loop_uv, dtype=np.float32).ravel())
    _restore_uv_state(me, state)
    me.update()
    return created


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
            by_vert = {l.vert.index: l for l in f.loops}
            nf = bm.faces.new([bm.verts[int(v)] for v in tri_verts[t]], f)
            for l in nf.loops:
                l.copy_from(by_vert[l.vert.index])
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
    # corner (polygon, vertex) → loop, vectorised
    n_poly = len(me.polygons)
    start = np.empty(n_poly, np.int64)
    total = np.empty(n_poly, np.int64)
    me.polygons.foreach_get("loop_start", start)
    me.polygons.foreach_get("loop_total", total)
    loop_vert = np.empty(len(me.loops), np.int64)
    me.loops.foreach_get("vertex_index", loop_vert)
    loop_poly = np.repeat(np.arange(n_poly, dtype=np.int64), total)
    n_vert = max(len(me.vertices), 1)
    keys = loop_poly * n_vert + loop_vert
    order = np.argsort(keys, kind="stable")
    want = (tri_new_poly[:, None] * n_vert + tri_verts.astype(np.int64)).ravel()
    pos = np.searchsorted(keys[order], want)
    pos = np.minimum(pos, len(order) - 1)
    found = keys[order][pos] == want
    if not found.all():
        raise ApplyError(f"Mesh '{me.name}': could not match the split triangles to its corners")
    return order[pos].reshape(-1, 3).astype(np.int32)


# --------------------------------------------------------------------------------------------------- images

def _unique_file(folder: str, stem: str, used: set) -> str:
    base = bpy.path.clean_name(stem) or "lightmap"
    name, i = base, 1
    while name.lower() in used:
        i += 1
        name = f"{base}_{i}"
    used.add(name.lower())
    return os.path.join(folder, name + ".exr")


def save_exr_exact(img, path: str):
    """Save a float image as 32-bit OpenEXR with its values unchanged, then point the image at the file.

    ``Image.save()`` of a float image writes sRGB-encoded values (see the notes), so this writes through
    ``save_render`` with a temporary scene whose image settings say EXR (no view transform is applied to EXR).
    """
    tmp = bpy.data.scenes.new("__photon_bake_save")
    try:
        st = tmp.render.image_settings
        st.file_format = 'OPEN_EXR'
        st.color_depth = '32'
        st.exr_codec = 'ZIP'
        st.color_mode = 'RGBA'
        img.save_render(path, scene=tmp)
    finally:
        bpy.data.scenes.remove(tmp)
    img.filepath_raw = bpy.path.relpath(path) if bpy.data.filepath else path
    img.source = 'FILE'
    img.reload()


def make_image(name: str, pixels_rgb: np.ndarray):
    """A new float image in the scene-linear space (Linear Rec.709; 5.x: the file's working space) holding
    ``pixels_rgb`` (H, W, 3), row 0 = bottom."""
    h, w = pixels_rgb.shape[:2]
    img = bpy.data.images.new(name, w, h, alpha=True, float_buffer=True)
    space = compat.scene_linear_colorspace()
    if img.colorspace_settings.name != space:
        img.colorspace_settings.name = space  # before writing pixels: changing it wipes them
    rgba = np.ones((h, w, 4), np.float32)
    rgba[..., :3] = pixels_rgb
    img.pixels.foreach_set(rgba.ravel())
    img.update()
    return img


def probe_output_dir(folder: str):
    try:
        os.makedirs(folder, exist_ok=True)
        probe = os.path.join(folder, ".photon_bake_probe")
        with open(probe, "wb") as f:
            f.write(b"ok")
        os.remove(probe)
    except OSError as exc:
        raise ApplyError(f"The output folder '{folder}' cannot be written: {exc.strerror or exc}") from None


# --------------------------------------------------------------------------------------------------- materials

def _albedo_source(nt, reader, what):
    """(socket to link the albedo from or None, constant RGB) in a material copy's node tree."""
    out = nt.get_output_node('CYCLES') or nt.get_output_node('ALL')
    if out is None:
        return None, np.array([0.8, 0.8, 0.8])
    from .extract import _follow
    node, _ = _follow(out.inputs["Surface"])
    if node is not None and node.type in ('BSDF_PRINCIPLED', 'BSDF_DIFFUSE'):
        sock = compat.socket(node, "Base Color", "Color")
        src, src_out = _follow(sock)
        if src is not None and node.type == 'BSDF_PRINCIPLED':
            metallic = compat.socket(node, "Metallic")
            if metallic is not None and not metallic.is_linked and metallic.default_value > 0:
                return None, reader.shader(node, what)[0]
        if src is not None:
            return src_out, None
    return None, reader.shader(node, what)[0] if node is not None else np.array([0.8, 0.8, 0.8])


def lightmap_material(source, ob, image, uv_name: str, multiply_albedo: bool, reader):
    """A copy of ``source`` (or a new grey material) whose surface is emission = albedo × lightmap + emission."""
    if source is not None:
        mat = source.copy()
        mat.name = f"{source.name} [PhotonBake {ob.name}]"
        mat[SOURCE_KEY] = source.name
        albedo_c, emission_c = reader.read(source)
    else:
        mat = bpy.data.materials.new(f"Default [PhotonBake {ob.name}]")
        mat[SOURCE_KEY] = ""
        albedo_c, emission_c = np.array([0.8, 0.8, 0.8]), np.zeros(3)
    nt = compat.ensure_nodes(mat)
    nodes, links = nt.nodes, nt.links
    albedo_link, albedo_const = _albedo_source(nt, reader, f"Material '{mat.name}'")
    if albedo_link is None:
        albedo_const = albedo_c if albedo_const is None else albedo_const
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
    colour = tex.outputs["Color"]
    x = 1100
    if multiply_albedo:
        mix, _fac, a, b, res = compat.mix_rgb_node(nodes)
        mix.name = mix.label = f"{NODE_PREFIX} Albedo"
        mix.location = (x, 600)
        links.new(colour, a)
        if albedo_link is not None:
            links.new(albedo_link, b)
        else:
            b.default_value = (*[float(v) for v in albedo_const[:3]], 1.0)
        colour, x = res, x + 250
    if np.any(np.asarray(emission_c) > 0):
        add, _fac, a, b, res = compat.mix_rgb_node(nodes)
        add.blend_type = 'ADD'
        add.name = add.label = f"{NODE_PREFIX} Emission"
        add.location = (x, 600)
        links.new(colour, a)
        b.default_value = (*[float(v) for v in emission_c[:3]], 1.0)
        colour, x = res, x + 250
    em = new("ShaderNodeEmission", "Shader", x, 600)
    em.inputs["Strength"].default_value = 1.0
    links.new(colour, em.inputs["Color"])
    out = new("ShaderNodeOutputMaterial", "Output", x + 250, 600)
    out.target = 'ALL'
    links.new(em.outputs["Emission"], out.inputs["Surface"])
    out.is_active_output = True
    nodes.active = tex
    return mat


# --------------------------------------------------------------------------------------------------- clear

def is_baked(ob) -> bool:
    return ob.type == 'MESH' and getattr(ob, "photon_bake", None) is not None and ob.photon_bake.baked


def restore_mesh(me, backup):
    """Put the pre-bake copy of a mesh back in place of ``me`` for every object using it, under its name."""
    name = me.name
    for user in [o for o in bpy.data.objects if o.data == me]:
        user.data = backup
    bpy.data.meshes.remove(me)
    backup.name = name
    backup.use_fake_user = False
    if SOURCE_KEY in backup:
        del backup[SOURCE_KEY]


def clear_object(ob, remove_uv: bool = True, keep_mesh: bool = False):
    """Undo one object's bake: slot links and materials, added slots, the image, the UV map it added, and a
    mesh whose n-gons it split (once no other baked object uses that mesh; ``keep_mesh`` keeps it split)."""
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
    img = pb.image
    pb.image = None
    if img is not None and img.get(SOURCE_KEY) is not None:
        bpy.data.images.remove(img)
    if pb.uv_layer and remove_uv and me is not None:
        others = [o for o in bpy.data.objects if o is not ob and o.data == me and is_baked(o)
                  and o.photon_bake.uv_layer == pb.uv_layer]
        layer = me.uv_layers.get(pb.uv_layer)
        if layer is not None and not others:
            state = _uv_state(me)
            me.uv_layers.remove(layer)
            _restore_uv_state(me, state)
        elif others:
            others[0].photon_bake.uv_layer = pb.uv_layer  # the survivor now owns the layer
    pb.uv_layer = ""
    pb.baked = False
    backup = pb.mesh_backup
    if backup is not None and not keep_mesh:
        pb.mesh_backup = None
        still = [o for o in bpy.data.objects if o.data == me and is_baked(o)]
        if still:
            for o in still:
                o.photon_bake.mesh_backup = backup
        else:
            restore_mesh(me, backup)


def clear(objects=None) -> int:
    """Undo the bake on ``objects`` (default: every baked object). Returns how many were cleared."""
    obs = [o for o in (bpy.data.objects if objects is None else objects) if is_baked(o)]
    for ob in obs:
        clear_object(ob)
    return len(obs)


# --------------------------------------------------------------------------------------------------- apply

def check(prepared, result):
    """Validate that the result can be written (objects still there, same topology, consistent UVs).

    Returns a list of (object, target, lightmap, loop_uv or None). Raises ApplyError; changes nothing."""
    lms = list(result.lightmaps)
    if len(lms) != len(prepared.targets):
        raise ApplyError(f"The engine returned {len(lms)} lightmaps for {len(prepared.targets)} objects")
    out, per_mesh = [], {}
    from .extract import topology_of
    for target, lm in zip(prepared.targets, lms):
        ob = bpy.data.objects.get(target.object_name)
        if ob is None or ob.type != 'MESH' or ob.data.name != target.mesh_name:
            raise ApplyError(f"Object '{target.object_name}' was removed or changed during the bake; bake again")
        if topology_of(ob.data) != target.topology:
            raise ApplyError(f"Object '{target.object_name}' was edited during the bake; bake again")
        loop_uv = None
        if not target.existing_uv:
            loop_uv, bad = loop_uvs(target, lm, target.topology[3])
            if len(bad):
                if target.mesh_name in bpy.data.meshes and bpy.data.meshes[target.mesh_name].library is not None:
                    raise ApplyError(
                        f"Object '{target.object_name}': xatlas split {len(bad)} n-gon(s) along a diagonal, and "
                        "its linked mesh cannot be triangulated here: triangulate it in its library file or bake "
                        "into your own UV map (Unwrap: Existing UV map)")
                loop_uv = bad  # split these polygons first (apply), then compute the loop UVs
            prev = per_mesh.get(target.mesh_name)
            if prev is not None and (np.shape(prev[1]) != np.shape(loop_uv)
                                     or not np.allclose(prev[1], loop_uv, atol=1e-5)):
                raise ApplyError(
                    f"Objects '{prev[0]}' and '{target.object_name}' share mesh '{target.mesh_name}' but got "
                    "different lightmap UVs; make them single user (Object ▸ Relations ▸ Make Single User) or "
                    "bake into an existing UV map")
            per_mesh[target.mesh_name] = (target.object_name, loop_uv)
        out.append((ob, target, lm, loop_uv))
    return out


def apply(context, prepared, result, file_names=None):
    """Write a finished bake into the scene, replacing any previous bake of the same objects."""
    s = context.scene.photon_bake
    items = check(prepared, result)
    if prepared.output_dir is not None:
        probe_output_dir(prepared.output_dir)

    backups = {}
    for ob, _t, _lm, _uv in items:  # re-bake: undo the previous one first, but keep a triangulated mesh (the
        if is_baked(ob):            # result was baked on it) together with its backup
            backups[ob.name] = ob.photon_bake.mesh_backup
            clear_object(ob, remove_uv=True, keep_mesh=True)

    reader = MaterialReader([])
    used_files: set = set()
    written_meshes: dict = {}
    split_meshes: dict = {}
    # A PHYSICAL map holds incident light (E/π): shown = albedo × map. A PAPER photon deposits light colour ×
    # surface colour, so its map already holds reflected light: shown = map.
    multiply = prepared.settings["method"] != "PAPER"
    warnings = []
    done = []
    try:
        for ob, target, lm, loop_uv in items:
            done.append(ob)
            _apply_one(ob, target, lm, loop_uv, prepared, s.apply_materials, multiply, reader, backups,
                       split_meshes, written_meshes, used_files, warnings)
    except Exception as exc:  # e.g. a full disk: undo what this bake wrote, so the scene is consistent
        for ob in done:
            try:
                clear_object(ob)
            except Exception:
                pass
        raise ApplyError(f"Writing the lightmaps failed and was undone ({type(exc).__name__}: {exc}); "
                         "earlier lightmaps of these objects were removed") from exc
    return warnings


def _apply_one(ob, target, lm, loop_uv, prepared, apply_materials, multiply, reader, backups, split_meshes,
               written_meshes, used_files, warnings):
    pb = ob.photon_bake
    me = ob.data
    pb.baked = True  # from here on clear_object can undo whatever part was written
    if ob.name in backups and backups[ob.name] is not None:
        pb.mesh_backup = backups[ob.name]
    if loop_uv is not None and loop_uv.ndim == 1:  # polygons to split (xatlas cut them along a diagonal)
        if me.name not in split_meshes:
            backup = pb.mesh_backup or me.copy()
            if backup is not pb.mesh_backup:
                backup.name = f"{me.name} [PhotonBake original]"
                backup.use_fake_user = True
                backup[SOURCE_KEY] = me.name
            pb.mesh_backup = backup
            target.tri_loops = split_polygons(me, target.tri_loops, target.tri_poly, loop_uv)
            split_meshes[me.name] = (backup, target.tri_loops)
            warnings.append(f"Object '{ob.name}': {len(loop_uv)} n-gon(s) that xatlas cut along a diagonal "
                            "were split into triangles so every corner keeps its lightmap UV (Clear restores "
                            "them)")
        backup, target.tri_loops = split_meshes[me.name]
        pb.mesh_backup = backup
        loop_uv, _bad = loop_uvs(target, lm, len(me.loops))
    if loop_uv is not None:
        if me.name not in written_meshes:
            written_meshes[me.name] = write_uv_layer(me, target.uv_layer, loop_uv)
        if written_meshes[me.name]:  # every object on this mesh shares the layer the bake added
            pb.uv_layer = target.uv_layer
    img = make_image(f"{ob.name}_PhotonBake", np.asarray(lm.pixels, dtype=np.float32))
    img[SOURCE_KEY] = ob.name
    pb.image = img
    if prepared.output_dir is not None:
        path = _unique_file(prepared.output_dir, f"{ob.name}_PhotonBake", used_files)
        save_exr_exact(img, path)
    else:
        img.pack()
    if apply_materials:
        wire_materials(ob, img, target.uv_layer, multiply, reader)


def wire_materials(ob, img, uv_name: str, multiply: bool, reader):
    """Switch ``ob``'s material slots to object-linked lightmap copies, recording what they were."""
    pb = ob.photon_bake
    me = ob.data
    if len(ob.material_slots) == 0:
        pb.added_slots_from = len(me.materials)
        me.materials.append(None)
    from .extract import original_material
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
        copy = lightmap_material(rec.original, ob, img, uv_name, multiply, reader)
        rec.lightmap_material = copy
        slot.link = 'OBJECT'
        slot.material = copy


def store_stats(scene, result, assign_seconds: float, n_objects: int):
    s = scene.photon_bake
    st = result.stats
    secs = dict(getattr(st, "seconds", {}) or {})
    s.stat_photons = float(getattr(st, "photons", 0))
    s.stat_ray_segments = float(getattr(st, "ray_segments", 0))
    s.stat_photons_per_second = float(getattr(st, "photons_per_second", 0.0))
    s.stat_texels = float(getattr(st, "texels", 0))
    s.stat_workers = int(getattr(st, "workers", 0))
    s.stat_objects = n_objects
    for stage in STAGES:
        setattr(s, f"stat_seconds_{stage}", float(secs.get(stage, 0.0)))
    s.stat_seconds_assign = assign_seconds
    s.stat_seconds_total = float(sum(secs.values())) + assign_seconds
    s.has_stats = True
