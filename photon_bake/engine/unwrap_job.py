"""Moving the layout pass (unwrap + rasterize) to worker processes: the files that carry meshes there and
atlases and texel grids back. xatlas holds the GIL for the whole unwrap, so it must not run in Blender's
process, and objects unwrap in parallel this way."""

from __future__ import annotations

import json

import numpy as np

from .rasterize import TexelGrid
from .scene import MeshObject
from .unwrap import Atlas


def save_meshes(path: str, objects: list[MeshObject], options: dict) -> None:
    """Write the geometry the layout pass needs (positions, triangles, existing UVs, resolution, and
    ``unwrap_like`` as an index into ``objects``) to ``path``."""
    arrays = {}
    meta = {"options": options, "objects": []}
    for i, obj in enumerate(objects):
        arrays[f"positions_{i}"] = obj.positions
        arrays[f"triangles_{i}"] = obj.triangles
        if obj.lightmap_uv is not None:
            arrays[f"uv_{i}"] = obj.lightmap_uv
        meta["objects"].append({"name": obj.name, "resolution": obj.resolution, "unwrap_like": obj.unwrap_like})
    np.savez(path, meta=np.array(json.dumps(meta)), **arrays)


def load_meshes(path: str) -> tuple[list[MeshObject], dict]:
    """Read ``save_meshes``'s file: meshes without materials, and the options dict."""
    with np.load(path) as data:
        meta = json.loads(str(data["meta"]))
        meshes = []
        for i, item in enumerate(meta["objects"]):
            triangles = data[f"triangles_{i}"]
            meshes.append(MeshObject(item["name"], data[f"positions_{i}"], triangles, albedo=0.0, emission=0.0,
                                     resolution=item["resolution"], unwrap_like=item["unwrap_like"],
                                     lightmap_uv=data[f"uv_{i}"] if f"uv_{i}" in data else None))
    return meshes, meta["options"]


def save_layout(path: str, atlas: Atlas, grid: TexelGrid) -> None:
    np.savez(path, width=atlas.width, height=atlas.height, uv=atlas.uv, area_m2=grid.area_m2,
             covered=grid.covered, fallback_texel=grid.fallback_texel)


def load_layout(path: str) -> tuple[Atlas, TexelGrid]:
    with np.load(path) as data:
        width, height = int(data["width"]), int(data["height"])
        return (Atlas(width, height, data["uv"]),
                TexelGrid(width, height, data["area_m2"], data["covered"], data["fallback_texel"]))
