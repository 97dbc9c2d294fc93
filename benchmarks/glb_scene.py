"""A minimal glTF 2.0 binary (.glb) reader for benchmark scenes: triangle meshes with node transforms, base
colours and KHR_lights_punctual lights, converted to Blender's axes (z up) as the engine expects.

Only what the shared test scenes use is supported: flat node lists with TRS or matrix transforms, indexed
triangle primitives, float32 positions, baseColorFactor, directional and point lights.
"""

from __future__ import annotations

import json
import struct

import numpy as np

from photon_bake.engine.scene import MeshObject, PointLight, Scene, SunLight

_COMPONENTS = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}
_DTYPES = {5121: np.uint8, 5123: np.uint16, 5125: np.uint32, 5126: np.float32}
# glTF is y up, Blender z up: (x, y, z) -> (x, -z, y)
_GLTF_TO_BLENDER = np.array([[1, 0, 0, 0], [0, 0, -1, 0], [0, 1, 0, 0], [0, 0, 0, 1]], np.float64)


def _node_matrix(node: dict) -> np.ndarray:
    if "matrix" in node:
        return np.array(node["matrix"], np.float64).reshape(4, 4).T
    x, y, z, w = node.get("rotation", (0.0, 0.0, 0.0, 1.0))
    rotation = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    m = np.eye(4)
    m[:3, :3] = rotation * np.array(node.get("scale", (1.0, 1.0, 1.0)))[None, :]
    m[:3, 3] = node.get("translation", (0.0, 0.0, 0.0))
    return m


def load_glb(path: str, sun_angle_rad: float = 0.0) -> Scene:
    """Read ``path`` into an engine ``Scene`` (positions in metres, Blender axes, base colours as albedo)."""
    with open(path, "rb") as f:
        data = f.read()
    json_length = struct.unpack_from("<I", data, 12)[0]
    gltf = json.loads(data[20:20 + json_length])
    binary = data[20 + json_length + 8:]

    def accessor(index: int) -> np.ndarray:
        acc = gltf["accessors"][index]
        view = gltf["bufferViews"][acc["bufferView"]]
        dtype = np.dtype(_DTYPES[acc["componentType"]])
        width = _COMPONENTS[acc["type"]]
        start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
        stride = view.get("byteStride", dtype.itemsize * width)
        raw = np.frombuffer(binary, np.uint8, count=stride * (acc["count"] - 1) + dtype.itemsize * width,
                            offset=start)
        rows = np.lib.stride_tricks.as_strided(raw, (acc["count"], dtype.itemsize * width), (stride, 1))
        return np.ascontiguousarray(rows).view(dtype).reshape(acc["count"], width)

    objects, lights = [], []
    punctual = gltf.get("extensions", {}).get("KHR_lights_punctual", {}).get("lights", [])
    for node in gltf["nodes"]:
        world = _GLTF_TO_BLENDER @ _node_matrix(node)
        if "mesh" in node:
            positions, triangles, albedo = [], [], []
            offset = 0
            for primitive in gltf["meshes"][node["mesh"]]["primitives"]:
                p = accessor(primitive["attributes"]["POSITION"]).astype(np.float64)
                t = accessor(primitive["indices"]).reshape(-1, 3).astype(np.int64)
                material = gltf["materials"][primitive["material"]] if "material" in primitive else {}
                colour = material.get("pbrMetallicRoughness", {}).get("baseColorFactor", (0.8, 0.8, 0.8, 1))[:3]
                positions.append(p @ world[:3, :3].T + world[:3, 3])
                triangles.append(t + offset)
                albedo.append(np.repeat([colour], len(t), axis=0))
                offset += len(p)
            objects.append(MeshObject(node.get("name", f"mesh{len(objects)}"), np.concatenate(positions),
                                      np.concatenate(triangles), albedo=np.concatenate(albedo), emission=0.0))
        light_ref = node.get("extensions", {}).get("KHR_lights_punctual")
        if light_ref is not None:
            light = punctual[light_ref["light"]]
            colour = light.get("color", (1.0, 1.0, 1.0))
            if light["type"] == "directional":
                # Blender's glTF importer: strength W/m² = lux / 683
                direction = -world[:3, 2] / np.linalg.norm(world[:3, 2])
                lights.append(SunLight(direction, light.get("intensity", 1.0) / 683.0, colour, sun_angle_rad))
            elif light["type"] == "point":
                # candela → W: I [cd] · 4π / 683 (Blender's importer, PBR_WATTS_TO_LUMENS = 683)
                lights.append(PointLight(world[:3, 3], light.get("intensity", 1.0) * 4 * np.pi / 683.0, colour))
    return Scene(objects, lights)


def cut_ground(ground: np.ndarray, others: np.ndarray, margin: float = 1.0) -> np.ndarray:
    """The vertices (V, 3) of a ground quad ``ground`` (world space) cut down to the x, y bounding box of the
    vertices ``others`` (N, 3) grown by ``margin`` (metres): x and y clamped to that box, z put back on the quad's
    plane. The ground must be a flat rectangle aligned with x and y (every vertex at a corner of its x, y extent,
    as the classroom's 221 m ``Floor_035`` is: two triangles); clamping its corners then gives exactly the cut
    rectangle, so its triangles stay as they are. Raises ``ValueError`` for any other ground."""
    ground = np.asarray(ground, np.float64)
    others = np.asarray(others, np.float64)
    low, high = ground[:, :2].min(axis=0), ground[:, :2].max(axis=0)
    size = float(np.max(high - low))
    corner = (np.isclose(ground[:, :2], low, rtol=0, atol=1e-6 * size)
              | np.isclose(ground[:, :2], high, rtol=0, atol=1e-6 * size))
    design = np.column_stack([np.ones(len(ground)), ground[:, :2]])
    plane = np.linalg.lstsq(design, ground[:, 2], rcond=None)[0]
    if not corner.all() or np.max(np.abs(design @ plane - ground[:, 2])) > 1e-6 * size:
        raise ValueError("the ground is not a flat rectangle aligned with x and y")
    box_low, box_high = others[:, :2].min(axis=0) - margin, others[:, :2].max(axis=0) + margin
    out = ground.copy()
    out[:, :2] = np.clip(ground[:, :2], box_low, box_high)
    out[:, 2] = np.column_stack([np.ones(len(out)), out[:, :2]]) @ plane
    return out
