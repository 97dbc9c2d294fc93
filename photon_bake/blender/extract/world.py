"""The world → a constant background radiance: a Background node's colour × strength (an environment image as
its average), or ``world.color``; anything else is ignored with a warning.
"""

from __future__ import annotations

import numpy as np

from .. import compat
from .materials import MaterialReader, follow, image_average, output_surface


def world_radiance(world, reader: MaterialReader) -> np.ndarray:
    """Constant world background radiance (W/(m²·sr), RGB)."""
    if world is None:
        return np.zeros(3)
    what = f"World '{world.name}'"
    if not compat.uses_nodes(world):
        return np.array(world.color[:3], dtype=np.float64)
    node = output_surface(world.node_tree)
    if node is None:
        return np.zeros(3)
    if node.type != 'BACKGROUND':
        reader.warn(f"{what}: '{node.name}' ({node.type}) is not a Background node; the world is ignored")
        return np.zeros(3)
    col_node, _ = follow(node.inputs["Color"])
    if col_node is not None and col_node.type in ('TEX_ENVIRONMENT', 'TEX_SKY', 'TEX_IMAGE'):
        avg = image_average(col_node.image) if getattr(col_node, "image", None) is not None else None
        if avg is None:
            reader.warn(f"{what}: '{col_node.name}' ({col_node.type}) is not a constant colour; ignored")
            return np.zeros(3)
        reader.warn(f"{what}: environment '{col_node.image.name}' is baked as its average colour")
        color = avg
    else:
        color = reader.color(node.inputs["Color"], what)
    return np.maximum(color * reader.scalar(node.inputs["Strength"], what, 1.0), 0.0)
