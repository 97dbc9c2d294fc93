"""Photon Bake: global-illumination lightmaps by photon tracing, as a Blender extension.

This file imports no ``bpy`` so that the bpy-free engine (``photon_bake.engine``) can be imported by worker
processes and plain pytest. Blender calls ``register``/``unregister``, which load the Blender glue lazily.
"""


def register():
    """Register the add-on's classes, properties and CLI command (called by Blender)."""
    from . import blender

    blender.register()


def unregister():
    """Undo everything ``register`` did (called by Blender)."""
    from . import blender

    blender.unregister()
