"""Refine: the post-passes (denoise → dilate → stitch) again on the last bake's raw maps, kept beside its EXR files,
with the scene's current settings, tracing nothing; the new maps replace the old ones in their files and images.

Like a bake, it writes every file to a temporary one first and renames them into place only when all were
written, so a failure leaves the scene and the folder as they were.
"""

from __future__ import annotations

import hashlib
import os
import tempfile

import bpy
import numpy as np

from ...engine.raw_map import FILE_SUFFIX
from ..records import AssignError
from .clear import is_baked
from .images import save_exr_exact, write_error


def raw_path(exr_path: str) -> str:
    """The raw bake's file beside a lightmap's EXR file."""
    return os.path.splitext(exr_path)[0] + FILE_SUFFIX


def geometry_key(ob) -> str:
    """A hash of what the raw bake depends on in the scene: the object's world transform and its mesh's vertex
    positions and face count (a Refine after they changed would put the old light on new geometry)."""
    me = ob.data
    co = np.empty(len(me.vertices) * 3, np.float32)
    me.vertices.foreach_get("co", co)
    digest = hashlib.sha256(np.asarray(ob.matrix_world, np.float32).tobytes())
    digest.update(co.tobytes())
    digest.update(str((len(me.polygons), len(me.loops))).encode())
    return digest.hexdigest()[:32]


def refinable_objects(scene) -> list:
    """The scene's baked objects, in name order."""
    return sorted((ob for ob in scene.objects if is_baked(ob)), key=lambda ob: ob.name)


def raw_files(objects) -> list[str]:
    """Each object's raw bake file (which the workers read); ``AssignError`` naming the object when it is
    missing, of another format or of other geometry."""
    from ...engine.raw_map import check_file

    paths = []
    for ob in objects:
        pb = ob.photon_bake
        path = bpy.path.abspath(pb.raw_file) if pb.raw_file else ""
        if not path or not os.path.isfile(path):
            raise AssignError(f"Object '{ob.name}' has no raw bake to refine (Refine reads the file the bake keeps "
                              "beside the lightmap's EXR file; a bake into an unsaved .blend packs its lightmaps "
                              "and keeps none): bake again")
        if geometry_key(ob) != pb.raw_key:
            raise AssignError(f"Object '{ob.name}' changed since it was baked (its mesh or its transform): Refine "
                              "would show the old light on it. Bake again")
        try:
            check_file(path)
        except (OSError, ValueError) as exc:
            raise AssignError(f"Object '{ob.name}': its raw bake '{path}' cannot be read ({exc}): bake again") from exc
        paths.append(path)
    return paths


def write_refined(objects, lightmaps) -> None:
    """Write each object's refined ``Lightmap`` into its image and EXR file (all files first, then renamed into
    place)."""
    temps = []
    try:
        for ob, lm in zip(objects, lightmaps):
            img = ob.photon_bake.image
            path = bpy.path.abspath(img.filepath_raw)
            rgba = np.ones((lm.height, lm.width, 4), np.float32)
            rgba[..., :3] = lm.pixels
            img.pixels.foreach_set(rgba.ravel())
            img.update()
            fd, temp = tempfile.mkstemp(prefix=".photon_bake_", suffix=".exr", dir=os.path.dirname(path))
            os.close(fd)
            temps.append((temp, path))
            try:
                save_exr_exact(img, temp)
            except Exception as exc:
                raise write_error(exc, ob.name, path) from exc
    except Exception:
        for temp, _ in temps:
            try:
                os.remove(temp)
            except OSError:
                pass
        for ob in objects:  # back to the files' pixels
            ob.photon_bake.image.reload()
        raise
    for temp, path in temps:
        os.replace(temp, path)
    for ob in objects:
        ob.photon_bake.image.reload()
