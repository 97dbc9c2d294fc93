"""The assign stage: a finished bake → the scene (lightmap UV map, images, material copies), replacing any
previous bake of the same objects; undone by ``assign.clear``.

``assign`` first checks that the whole result can be written and writes every EXR file to a temporary file
in the output folder, renamed into place only when all were written (``AssignError`` otherwise, e.g. a full
disk: the temporary files are removed, the scene and the folder are unchanged). Then it writes object by
object; a failure part-way undoes what this bake wrote. What was changed is recorded on ``Object.photon_bake``
for Clear.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass, field

import bpy
import numpy as np

from ..extract.materials import MaterialReader
from ..extract.meshes import topology_of
from ..records import SOURCE_KEY, AssignError, Extracted, Target
from .clear import clear_object, is_baked, remove_raw_file
from .refine import geometry_key, raw_path
from .images import (folder_entries, make_image, probe_output_dir, save_exr_exact, unique_file, use_file,
                     write_error)
from .materials import shows_albedo_times_map, wire_materials
from .meshes import backup_mesh, split_polygons, use_evaluated_copy
from .uv import LoopUVs, loop_uvs, write_uv_layer


@dataclass(frozen=True)
class Item:
    """One object to write: its target, its lightmap and its per-loop UVs (None: baked into the user's UV map)."""

    ob: object
    target: Target
    lightmap: object
    loop_uv: LoopUVs | None
    raw: object = None  # the engine's RawMap, kept beside the EXR file for Refine


@dataclass
class AssignContext:
    """What writing one bake shares between its objects."""

    output_dir: str | None
    show_in_materials: bool
    multiply_albedo: bool
    reader: MaterialReader = field(default_factory=lambda: MaterialReader([]))
    split_meshes: dict = field(default_factory=dict)  # mesh name -> (pre-split backup or None, new tri_loops)
    written_meshes: dict = field(default_factory=dict)  # mesh name -> whether the bake added its UV map
    warnings: list = field(default_factory=list)


def assign(context, extracted: Extracted, result) -> list[str]:
    """Write a finished bake into the scene. Returns the warnings of this stage."""
    items = check(extracted, result)
    if extracted.output_dir is not None:
        probe_output_dir(extracted.output_dir)
    ctx = AssignContext(output_dir=extracted.output_dir,
                        show_in_materials=bool(context.scene.photon_bake.apply_materials),
                        multiply_albedo=shows_albedo_times_map(extracted.settings.method))
    images, new_files = _write_images(ctx, items)
    for item in items:  # a re-bake: undo the previous one, but keep a split or copied mesh (this result was
        if is_baked(item.ob):  # baked on it) with its records
            clear_object(item.ob, keep_mesh=True)
    done = []
    try:
        for item, (img, path) in zip(items, images):
            done.append(item.ob)
            img.name = f"{item.ob.name}_PhotonBake"  # the previous bake's image of that name is gone now
            _assign_object(ctx, item, img, path)
    except Exception as exc:  # undo what this bake wrote, so the scene is consistent
        for ob in done:
            try:
                clear_object(ob)
            except Exception:
                pass
        for img, _path in images:  # those Clear did not remove (not yet assigned)
            try:
                bpy.data.images.remove(img)
            except ReferenceError:
                pass
        for path in new_files:
            _remove_file(path)
        raise AssignError(f"Writing the lightmaps failed and was undone ({type(exc).__name__}: {exc}); "
                          "earlier lightmaps of these objects were removed") from exc
    return ctx.warnings


def _write_images(ctx: AssignContext, items: list[Item]):
    """Make every object's image and, with an output folder, write all EXR files, each to a temporary file that
    is renamed into place once all were written. Returns ([(image, EXR path or None)], the paths of files that
    did not exist before). On a failure (a full or read-only disk) removes the images and temporary files and
    raises ``AssignError``: the scene and the folder are as before."""
    images, temps, raw_temps = [], [], []
    used, existing = set(), (folder_entries(ctx.output_dir) if ctx.output_dir is not None else set())
    try:
        for item in items:
            ob = item.ob
            img = make_image(f"{ob.name}_PhotonBake", np.asarray(item.lightmap.pixels, dtype=np.float32))
            img[SOURCE_KEY] = ob.name
            path = None
            if ctx.output_dir is not None:
                path = unique_file(ctx.output_dir, f"{ob.name}_PhotonBake", used, existing,
                                   own=ob.photon_bake.lightmap_file)
            images.append((img, path))
            if path is not None:
                try:
                    fd, temp = tempfile.mkstemp(prefix=".photon_bake_", suffix=".exr", dir=ctx.output_dir)
                    os.close(fd)
                    temps.append(temp)
                    save_exr_exact(img, temp)
                    if item.raw is not None:  # the raw bake beside it, for Refine
                        fd, temp = tempfile.mkstemp(prefix=".photon_bake_", suffix=".npz", dir=ctx.output_dir)
                        os.close(fd)
                        raw_temps.append((temp, raw_path(path)))
                        item.raw.save(temp)
                except Exception as exc:
                    raise write_error(exc, ob.name, path) from exc
    except Exception:
        for temp in [*temps, *(temp for temp, _ in raw_temps)]:
            _remove_file(temp)
        for img, _path in images:
            bpy.data.images.remove(img)
        raise
    new_files = [path for _img, path in images if path is not None and not os.path.exists(path)]
    new_files += [path for _temp, path in raw_temps if not os.path.exists(path)]
    for temp, path in zip(temps, [path for _img, path in images if path is not None]):
        os.replace(temp, path)
    for temp, path in raw_temps:
        os.replace(temp, path)
    return images, new_files


def _remove_file(path: str):
    try:
        os.remove(path)
    except OSError:
        pass


def check(extracted: Extracted, result) -> list[Item]:
    """The objects to write, after checking that they are still there, unedited, and that objects sharing a
    mesh got the same UVs. Raises ``AssignError``; changes nothing."""
    lightmaps = list(result.lightmaps)
    raws = list(result.raw) or [None] * len(lightmaps)
    if len(lightmaps) != len(extracted.targets):
        raise AssignError(f"The engine returned {len(lightmaps)} lightmaps for {len(extracted.targets)} objects")
    items, per_mesh = [], {}
    for target, lm, raw in zip(extracted.targets, lightmaps, raws):
        ob = bpy.data.objects.get(target.object_name)
        if ob is None or ob.type != 'MESH' or ob.data.name != target.mesh_name:
            raise AssignError(f"Object '{target.object_name}' was removed or changed during the bake; bake again")
        if topology_of(ob.data) != target.topology:
            raise AssignError(f"Object '{target.object_name}' was edited during the bake; bake again")
        loop_uv = None
        if not target.existing_uv:
            loop_uv = loop_uvs(target.object_name, target.tri_loops, target.tri_poly, lm.uv,
                               target.bake_topology[3])
            if len(loop_uv.split_polygons) and not target.evaluated and ob.data.library is not None:
                raise AssignError(
                    f"Object '{target.object_name}': xatlas split {len(loop_uv.split_polygons)} n-gon(s) along a "
                    "diagonal, and its linked mesh cannot be triangulated here: triangulate it in its library "
                    "file or bake into your own UV map (Unwrap: Existing UV map)")
            if not target.evaluated:
                _check_shared_uvs(per_mesh, target, loop_uv)
        items.append(Item(ob, target, lm, loop_uv, raw))
    return items


def _check_shared_uvs(per_mesh: dict, target: Target, loop_uv: LoopUVs):
    prev = per_mesh.setdefault(target.mesh_name, (target.object_name, loop_uv))
    name, other = prev
    same = (np.array_equal(other.split_polygons, loop_uv.split_polygons)
            and (len(loop_uv.split_polygons) > 0 or np.allclose(other.uv, loop_uv.uv, atol=1e-5)))
    if not same:
        raise AssignError(f"Objects '{name}' and '{target.object_name}' share mesh '{target.mesh_name}' but got "
                          "different lightmap UVs; make them single user (Object ▸ Relations ▸ Make Single User) "
                          "or bake into an existing UV map")


def _assign_object(ctx: AssignContext, item: Item, img, path: str | None):
    ob, target, lm = item.ob, item.target, item.lightmap
    pb = ob.photon_bake
    pb.baked = True  # from here on clear_object can undo whatever part was written
    if target.evaluated:
        use_evaluated_copy(ob, target.modifiers)
        if topology_of(ob.data) != target.bake_topology:
            raise AssignError(f"Object '{ob.name}': its modifiers gave a different mesh than the one baked")
    me = ob.data
    loop_uv = item.loop_uv
    if loop_uv is not None and len(loop_uv.split_polygons):
        tri_loops = _split(ctx, ob, target, loop_uv)
        loop_uv = loop_uvs(ob.name, tri_loops, target.tri_poly, lm.uv, len(me.loops))
    if loop_uv is not None:
        if me.name not in ctx.written_meshes:
            ctx.written_meshes[me.name] = write_uv_layer(me, target.uv_layer, loop_uv.uv)
        if ctx.written_meshes[me.name]:  # every object on this mesh shares the layer the bake added
            pb.uv_layer = target.uv_layer
    pb.image = img
    new_raw = raw_path(path) if path is not None and item.raw is not None else None
    if pb.raw_file and (new_raw is None or bpy.path.abspath(pb.raw_file) != new_raw):
        remove_raw_file(ob)  # the previous bake's, which this one replaces
    if path is not None:
        use_file(img, path)
        pb.lightmap_file = img.filepath  # kept by Clear, like the file: this object's next bake may overwrite it
        if new_raw is not None:
            pb.raw_file = bpy.path.relpath(new_raw) if bpy.data.filepath else new_raw
    else:
        img.pack()
    if ctx.show_in_materials:
        wire_materials(ob, img, target.uv_layer, ctx.multiply_albedo, ctx.reader)
    pb.raw_key = geometry_key(ob)


def _split(ctx: AssignContext, ob, target: Target, loop_uv: LoopUVs) -> np.ndarray:
    """Split the polygons xatlas cut along a diagonal (once per mesh); returns the new (T, 3) corner loops."""
    pb = ob.photon_bake
    me = ob.data
    if me.name not in ctx.split_meshes:
        owned = pb.original_mesh is not None  # the bake's own copy of the evaluated mesh needs no backup
        if pb.mesh_backup is None and not owned:
            pb.mesh_backup = backup_mesh(me)
        tri_loops = split_polygons(me, target.tri_loops, target.tri_poly, loop_uv.split_polygons)
        ctx.split_meshes[me.name] = (pb.mesh_backup, tri_loops)
        ctx.warnings.append(f"Object '{ob.name}': {len(loop_uv.split_polygons)} n-gon(s) that xatlas cut along a "
                            "diagonal were split into triangles so every corner keeps its lightmap UV (Clear "
                            "restores them)")
    backup, tri_loops = ctx.split_meshes[me.name]
    pb.mesh_backup = backup
    return tri_loops
