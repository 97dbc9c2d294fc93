"""What the extract stage hands to the assign stage: the frozen ``Extracted`` and ``Target`` records, the errors
of both stages, and the tag that marks data-blocks the bake added.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from ..engine.scene import Scene
    from ..engine.settings import BakeSettings

SOURCE_KEY = "photon_bake_source"
"""Custom property on the data-blocks the bake adds (material copies, images, mesh copies): the name of what it
was made from. Extract reads through it, so a re-bake sees the user's material, never the bake's copy."""


class ExtractError(ValueError):
    """A problem with the Blender scene that stops the bake before it starts; the message names the object and
    says what to do. Nothing in the scene was changed."""


class AssignError(ValueError):
    """The bake finished but its result cannot be written into the scene; nothing of it was kept."""


@dataclass(frozen=True)
class Target:
    """One object that gets a lightmap, and how the engine's triangles map back to its mesh.

    ``index``: the object's position in ``Extracted.scene.objects``. ``tri_loops``: (T, 3) int32 loop of each
    triangle corner in the mesh the map is written to (the evaluated mesh when ``evaluated``), in the engine's
    corner order (reversed for mirrored objects). ``tri_poly``: (T,) int32 polygon of each triangle.
    ``topology``: (vertices, edges, polygons, loops) of the object's own mesh, checked again before assigning.
    ``bake_topology``: the same of the mesh the map is written to. ``evaluated``: the render modifiers change the
    topology, so the evaluated mesh is baked into a copy that replaces the object's mesh until Clear;
    ``modifiers`` names them. ``existing_uv``: the map is baked into the user's own UV map ``uv_layer``.
    ``area_m2``: world surface area.
    """

    object_name: str
    mesh_name: str
    index: int
    tri_loops: np.ndarray
    tri_poly: np.ndarray
    topology: tuple[int, int, int, int]
    bake_topology: tuple[int, int, int, int]
    resolution: int
    uv_layer: str
    existing_uv: bool
    area_m2: float
    evaluated: bool = False
    modifiers: tuple[str, ...] = ()


@dataclass(frozen=True)
class Extracted:
    """The scene as the engine bakes it (``scene``, ``settings``), the objects that get maps (``targets``, in
    the order of the result's lightmaps), what the user should be told (``warnings``) and where the EXR files go
    (``output_dir``: an absolute folder, or None to pack the images into the .blend)."""

    scene: Scene
    settings: BakeSettings
    targets: tuple[Target, ...]
    warnings: tuple[str, ...]
    output_dir: str | None
