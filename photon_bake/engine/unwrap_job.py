"""The unwrap pass's job files: the meshes a worker process unwraps, and the ``ObjectMap`` it hands back per
object, as .npz files without pickled objects. xatlas holds the GIL for the whole unwrap, so it must not run in
Blender's process, and objects unwrap in parallel this way."""

from __future__ import annotations

import json
from dataclasses import asdict

import numpy as np

from .object_map import Atlas, ObjectMap, TexelGrid
from .scene import MeshObject
from .settings import UnwrapSettings


def save_meshes(path: str, objects: list[MeshObject], settings: UnwrapSettings) -> None:
    """Write the geometry the unwrap pass needs (positions, triangles, existing UVs, resolution, and
    ``unwrap_like`` as an index into ``objects``) and its settings to ``path``."""
    arrays = {}
    meta = {"settings": asdict(settings), "objects": []}
    for i, obj in enumerate(objects):
        arrays[f"positions_{i}"] = obj.positions
        arrays[f"triangles_{i}"] = obj.triangles
        if obj.lightmap_uv is not None:
            arrays[f"uv_{i}"] = obj.lightmap_uv
        meta["objects"].append({"name": obj.name, "resolution": obj.resolution, "unwrap_like": obj.unwrap_like})
    np.savez(path, meta=np.array(json.dumps(meta)), **arrays)


def load_meshes(path: str) -> tuple[list[MeshObject], UnwrapSettings]:
    """Read ``save_meshes``'s file: meshes without materials, and the settings."""
    with np.load(path, allow_pickle=False) as data:
        meta = json.loads(str(data["meta"]))
        meshes = []
        for i, item in enumerate(meta["objects"]):
            meshes.append(MeshObject(item["name"], data[f"positions_{i}"], data[f"triangles_{i}"], albedo=0.0,
                                     emission=0.0, resolution=item["resolution"], unwrap_like=item["unwrap_like"],
                                     lightmap_uv=data[f"uv_{i}"] if f"uv_{i}" in data else None))
    return meshes, UnwrapSettings(**meta["settings"])


def save_object_map(path: str, entry: ObjectMap) -> None:
    atlas, grid = entry.atlas, entry.grid
    np.savez(path, width=atlas.width, height=atlas.height, uv=atlas.uv, area_m2=grid.area_m2,
             covered=grid.covered, fallback_texel=grid.fallback_texel, coverage=grid.coverage)


def load_object_map(path: str) -> ObjectMap:
    with np.load(path, allow_pickle=False) as data:
        width, height = int(data["width"]), int(data["height"])
        return ObjectMap(Atlas(width, height, data["uv"]),
                         TexelGrid(width, height, data["area_m2"], data["covered"], data["fallback_texel"],
                                   data["coverage"]))


def unwrap_owner(meshes: list[MeshObject], settings: UnwrapSettings, i: int):
    """Unwrap and rasterize mesh ``i`` and lay out the meshes that reuse its unwrap (``unwrap_like``): yields
    (index, ``ObjectMap``) for ``i`` first, then for each of them. A mesh xatlas cannot unwrap raises
    ``ValueError`` with a message for the user."""
    from .rasterize import rasterize
    from .unwrap import unwrap

    atlas = unwrap(meshes[i], settings)
    yield i, ObjectMap(atlas, rasterize(meshes[i], atlas))
    for j, mesh in enumerate(meshes):
        if mesh.unwrap_like == i:
            size = (mesh.resolution, mesh.resolution) if mesh.resolution else (atlas.width, atlas.height)
            shared = Atlas(*size, atlas.uv)
            yield j, ObjectMap(shared, rasterize(mesh, shared))
