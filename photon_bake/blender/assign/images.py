"""Lightmap pixels → float images in the scene-linear space, saved as exact 32-bit OpenEXR files (one per
object, never overwriting another's nor any file the bake did not write) or packed into an unsaved .blend.
"""

from __future__ import annotations

import os
import shutil

import bpy
import numpy as np

from .. import compat
from ..records import AssignError


def folder_entries(folder: str) -> set:
    """The names in ``folder``, lower case (on case-insensitive disks ``a.exr`` and ``A.exr`` are one file)."""
    try:
        return {name.lower() for name in os.listdir(folder)}
    except OSError:
        return set()


def unique_file(folder: str, stem: str, used: set, existing: set, own: str = "") -> str:
    """A path ``folder/<stem>.exr`` that overwrites nothing the bake did not write: a name already handed out
    in this bake, or of a file in ``existing`` (``folder_entries``) other than ``own`` (the file the bake wrote
    for this object last time, ``//`` = next to the .blend), gets a number instead. Names compare
    case-insensitively."""
    base = bpy.path.clean_name(stem) or "lightmap"
    own = bpy.path.abspath(own) if own else ""
    same_folder = own and os.path.normcase(os.path.dirname(os.path.abspath(own))) == os.path.normcase(folder)
    own_name = os.path.basename(own).lower() if same_folder else None
    name, i = base + ".exr", 1
    while name.lower() in used or (name.lower() in existing and name.lower() != own_name):
        i += 1
        name = f"{base}_{i}.exr"
    used.add(name.lower())
    return os.path.join(folder, name)


def save_exr_exact(img, path: str):
    """Save a float image as 32-bit OpenEXR with its values unchanged (the image itself stays as it is).

    ``Image.save()`` of a float image writes sRGB-encoded values, so this writes through ``save_render`` with a
    temporary scene whose image settings say EXR (no view transform is applied to EXR).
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


def use_file(img, path: str):
    """Point an image at the EXR file it was saved to (relative to a saved .blend)."""
    img.filepath_raw = bpy.path.relpath(path) if bpy.data.filepath else path
    img.source = 'FILE'
    img.reload()


def write_error(exc: BaseException, object_name: str, path: str) -> AssignError:
    """The error for a lightmap file that could not be written: which file, what failed, what to do."""
    reason = (getattr(exc, "strerror", None) or str(exc)).strip().splitlines()[0].removeprefix("Error: ")
    try:
        free = f"; {shutil.disk_usage(os.path.dirname(path)).free / 2**20:,.0f} MiB are free there"
    except OSError:
        free = ""
    return AssignError(f"Writing the lightmap of object '{object_name}' to '{path}' failed ({reason}{free}): the "
                       "disk may be full or read-only. Free some space or choose another Output Folder (Photon "
                       "Bake ▸ Lightmaps), then bake again. Nothing was changed: the scene and the folder are as "
                       "they were before the bake")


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
    """Create ``folder`` and write a probe file there, so a read-only or full disk fails before the scene is
    touched."""
    try:
        os.makedirs(folder, exist_ok=True)
        probe = os.path.join(folder, ".photon_bake_probe")
        with open(probe, "wb") as f:
            f.write(b"ok")
        os.remove(probe)
    except OSError as exc:
        raise AssignError(f"The output folder '{folder}' cannot be written ({exc.strerror or exc}): choose "
                          "another Output Folder (Photon Bake ▸ Lightmaps) or make this one writable, then bake "
                          "again. Nothing was changed: the scene and the folder are as they were before the "
                          "bake") from None
