"""The output folder setting → the absolute folder the EXR lightmaps go to, or None to pack them into an
unsaved .blend; an unusable folder is an ``ExtractError`` before anything is baked.
"""

from __future__ import annotations

import os

import bpy

from ..records import ExtractError


def resolve_output_dir(raw: str):
    """(absolute folder or None for packing, info message or None)."""
    saved = bool(bpy.data.filepath)
    if raw.startswith("//"):
        if not saved:
            return None, "The .blend file is unsaved: the lightmaps are packed into it"
        folder = bpy.path.abspath(raw)
    elif os.path.isabs(raw):
        folder = raw
    elif not raw.strip():
        raise ExtractError("The output folder is empty: set Photon Bake ▸ Output Folder (e.g. //lightmaps/)")
    else:
        if not saved:
            raise ExtractError(f"The output folder '{raw}' is relative but the .blend file is unsaved: "
                               "save the file first, or use an absolute folder, or '//lightmaps/' to pack")
        folder = os.path.join(os.path.dirname(bpy.data.filepath), raw)
    folder = os.path.normpath(folder)
    probe = folder
    while not os.path.exists(probe):  # the nearest existing folder must let the bake create the rest
        parent = os.path.dirname(probe)
        if parent == probe:
            break
        probe = parent
    if not os.path.isdir(probe) or not os.access(probe, os.W_OK | os.X_OK):
        raise ExtractError(f"The output folder '{folder}' cannot be written ('{probe}' is not a writable "
                           "folder): choose another Output Folder (Photon Bake ▸ Lightmaps) or make this one "
                           "writable")
    return folder, None
