"""Blender light objects → the engine's lights, in Cycles' units (power × 2^exposure, colour, size with the
object's scale, cone and blend, sun angle); unsupported light features become warnings naming the light.
"""

from __future__ import annotations

import math

import numpy as np

from .. import compat
from .materials import output_surface


def _world_axes(matrix):
    m = np.array(matrix, dtype=np.float64)
    return m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3]


def _light_nodes_matter(light) -> bool:
    """Whether a light's node tree does more than the default Emission node at strength 1 (whose Cycles result
    equals the plain light's)."""
    nt = light.node_tree
    if nt.get_output_node('CYCLES') is None and nt.get_output_node('ALL') is None:
        return False
    node = output_surface(nt)
    if node is None or node.type != 'EMISSION':
        return True
    col, strength = node.inputs["Color"], node.inputs["Strength"]
    return (col.is_linked or strength.is_linked or abs(strength.default_value - 1.0) > 1e-6
            or any(abs(c - 1.0) > 1e-6 for c in col.default_value[:3]))


def convert_light(ob_eval, warnings: list):
    """One evaluated Blender light object → an engine light, or None when it emits nothing."""
    from ...engine.scene import PointLight, SpotLight, SunLight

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
        return _area_light(light, name, x, y, pos, power, color, warnings)
    if light.type == 'SUN':
        return SunLight(direction=down, irradiance_w_m2=power, color=color, angle_rad=float(light.angle))
    warnings.append(f"{name}: light type {light.type} is not supported")
    return None


def _area_light(light, name, x, y, pos, power, color, warnings):
    from ...engine.scene import AreaLight

    shape = light.shape
    w = float(light.size) * np.linalg.norm(x)
    h = float(light.size if shape in ('SQUARE', 'DISK') else light.size_y) * np.linalg.norm(y)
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
