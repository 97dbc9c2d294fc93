"""The Blender side of photon_bake: the settings, the extract stage (scene → engine records), the assign stage
(result → scene, and Clear), the operators, the panels and the CLI command.

All ``bpy`` code of the extension lives in this package; ``photon_bake.engine`` stays bpy-free.
"""

from __future__ import annotations

import bpy

from . import cli, operators, panel, properties

_classes = (*operators.classes, *panel.classes)


def register():
    properties.register()
    for cls in _classes:
        bpy.utils.register_class(cls)
    cli.register()


def unregister():
    operators.shutdown()
    cli.unregister()
    for cls in reversed(_classes):
        bpy.utils.unregister_class(cls)
    properties.unregister()
